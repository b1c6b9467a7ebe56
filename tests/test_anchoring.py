"""The depth decides which of two boxes on one part the sure score stands for (daemon/anchoring.py)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from daemon.anchoring import MIN_SCORE, SAME_PART_ANGLE_DEG, depth_anchored_order
from daemon.board import Board
from daemon.markers import MarkerDetector, locate_roi
from daemon.pose import Pose, metric_poses
from tools.synth.groundtruth import ground_truth
from tools.synth.presets import PRESETS
from tools.synth.render import render
from tools.synth.scene import sample_scene
from tools.synth.sensor import color_image, depth_image


def test_a_sure_box_off_along_its_pen_trades_places_with_the_less_sure_box_on_it() -> None:
    """A generated pen in the open, boxed twice: by its label (score 0.4) and by the label moved 25 mm along it
    (score 0.8). The moved box's depth shows neither end where its box has them, so its pose is 10 mm off; the
    label's shows both. After the trade the sure score stands for the label's box and pose."""
    scene = sample_scene(np.random.default_rng([31, 0]), PRESETS["paper"], Board())
    along, up = scene.bin.frame[:, 0], scene.bin.frame[:, 2]
    pen = replace(scene.pens[0], R=np.column_stack([along, np.cross(up, along), up]),
                  centre=scene.bin.floor_origin + 60.0 * up)
    scene = replace(scene, pens=[pen])
    r = render(scene)
    rng = np.random.default_rng(5)
    color, depth = color_image(rng, scene, r), depth_image(rng, scene, r)
    label = ground_truth(scene, r, 300)[0]
    view = locate_roi(MarkerDetector(scene.board), color, scene.camera.K, None, 300)
    a, px_per_mm = np.radians(label.rbox[4]), label.rbox[2] / (2 * pen.half_length)
    moved = np.array(label.rbox) + np.r_[25.0 * px_per_mm * np.array([np.cos(a), -np.sin(a)]), 0, 0, 0]
    boxes, scores = np.array([moved, label.rbox]), np.array([0.8, 0.4])
    poses = metric_poses(boxes, np.linalg.inv(view.H), depth, scene.camera.K, view.pose, fallback_height_mm=20.0,
                         part_thickness_mm=15.0, part_length_mm=130.0, occluders=scores > 0.5)
    error = [np.linalg.norm(np.subtract(p.position_mm, label.position_mm)) for p in poses]
    assert [p.ends_seen for p in poses] == [0, 2] and error[0] > 5.0 and error[1] < 1.0
    assert list(depth_anchored_order(boxes, scores, np.zeros(2, int), poses, 15.0)) == [1, 0]


def _pose(h: float, ends: int, low: bool = False) -> Pose:
    return Pose((0.0, 0.0, h), 0.0, 1.0, low, ends_seen=ends)


BOX = np.array([150.0, 150.0, 70.0, 10.0, 30.0])


def _moved(dx: float, dy: float, turn_deg: float) -> np.ndarray:
    return BOX + np.array([dx, dy, 0.0, 0.0, turn_deg])


@pytest.mark.parametrize(("other", "score", "pose", "cls", "trades"), [
    (_moved(8, 0, 4), 0.3, _pose(60.0, 1), 0, True),  # overlapping, a bit turned, its depth sees an end
    (_moved(8, 0, 4), 0.3, _pose(60.0, 0), 0, False),  # its depth sees no end either
    (_moved(8, 0, 4), 0.3, _pose(70.0, 2), 0, False),  # a part lying on it, not the same part
    (_moved(8, 0, SAME_PART_ANGLE_DEG + 3), 0.3, _pose(60.0, 2), 0, False),  # a part across it
    (_moved(0, 40, 0), 0.3, _pose(60.0, 2), 0, False),  # a part beside it
    (_moved(8, 0, 4), MIN_SCORE - 0.05, _pose(60.0, 2), 0, False),  # too unsure
    (_moved(8, 0, 4), 0.3, _pose(60.0, 2), 1, False),  # a part of another class
])
def test_only_a_less_sure_box_on_the_same_part_whose_depth_sees_an_end_trades(
        other: np.ndarray, score: float, pose: Pose, cls: int, trades: bool) -> None:
    """A sure box at 60 mm whose depth saw no end of its part, and one other box."""
    order = depth_anchored_order(np.array([BOX, other]), np.array([0.9, score]), np.array([0, cls]),
                                 [_pose(60.0, 0), pose], 15.0)
    assert list(order) == ([1, 0] if trades else [0, 1])


def test_a_sure_box_whose_depth_saw_an_end_or_none_keeps_its_place() -> None:
    """Measured with an end seen, or not measured at all (no depth): nothing to trade for."""
    boxes, scores, classes = np.array([BOX, _moved(8, 0, 4)]), np.array([0.9, 0.3]), np.zeros(2, int)
    for sure in (_pose(60.0, 1), _pose(60.0, 0, low=True)):
        assert list(depth_anchored_order(boxes, scores, classes, [sure, _pose(60.0, 2)], 15.0)) == [0, 1]
