"""Pick poses from boxes + depth: the metric method against generated ground truth, the paper method, fallbacks."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from daemon.board import Board
from daemon.markers import BoardPose, MarkerDetector, locate_roi, roi_homography
from daemon.picking import Candidate, PickRules, select_picks
from daemon.pose import Pose
from daemon.pose.ends import find_end, middle_offset, pick_point_shift, reach
from daemon.pose.metric import boxes_in_roi, metric_poses
from daemon.pose.paper import paper_pose
from daemon.pose.top_line import LineSupport, fit_height_along_axis, line_support
from daemon.pose.tuning import DEFAULT_TUNING
from daemon.projection import camera_height_mm, outlines_px
from daemon.reasons import Reason
from daemon.recording import Recording
from tools.synth.generate import generate
from tools.synth.groundtruth import ground_truth
from tools.synth.presets import PRESETS
from tools.synth.render import render
from tools.synth.scene import sample_scene
from tools.synth.sensor import color_image, depth_image

K = np.array([[380.0, 0, 320.0], [0, 380.0, 240.0], [0, 0, 1]])


def _straight_down(height: float = 800.0) -> BoardPose:
    """Camera looking straight down at the board centre (275, 275) mm from ``height``."""
    return BoardPose(np.eye(3), np.array([-275.0, -275.0, height]), 0.0)


def _roi_homography(pose: BoardPose) -> np.ndarray:
    centres = np.array([[0, 0, 0], [550, 0, 0], [0, 550, 0], [550, 550, 0.0]])
    pc = centres @ pose.R.T + pose.t
    px = (pc @ K.T)[:, :2] / pc[:, 2:3]
    return roi_homography(px, 300)


def _seen_at(table_xy: tuple[float, float], h: float, height: float = 800.0) -> tuple[float, float]:
    """Board x, y of a point at height h whose ray meets the table at ``table_xy`` (camera above (275, 275))."""
    return tuple(275.0 + (v - 275.0) * (height - h) / height for v in table_xy)


def _flat_depth(pose: BoardPose, h: float) -> np.ndarray:
    return np.full((480, 640), pose.t[2] - h, np.uint16)


def test_metric_pose_of_a_flat_object_is_exact() -> None:
    pose = _straight_down()
    H = _roi_homography(pose)
    rbox = np.array([150.0, 120.0, 70.0, 18.0, 30.0])  # ROI px: 1.833 mm/px
    p, = metric_poses(rbox[None], np.linalg.inv(H), _flat_depth(pose, 20.0), K, pose, fallback_height_mm=0.0,
                      part_thickness_mm=0.0)
    assert p.position_mm == pytest.approx((*_seen_at((150 * 550 / 300, 120 * 550 / 300), 20.0), 20.0), abs=0.6)
    assert p.yaw_deg == pytest.approx(150.0, abs=0.2)  # CCW on screen 30° = board yaw −30° (y points down)
    assert p.valid_depth_share == 1.0 and not p.low_confidence


def test_pen_across_another_keeps_each_its_own_height() -> None:
    """A pen lying along another: the lower one (20 mm), mostly covered by the upper (35 mm), keeps its height."""
    pose = _straight_down()
    H = _roi_homography(pose)
    H_inv = np.linalg.inv(H)
    boxes = np.array([[150.0, 150.0, 70.0, 18.0, 0.0], [165.0, 151.0, 70.0, 22.0, 6.0]])  # lower, upper
    depth = _flat_depth(pose, 0.0)
    for b, h in zip(boxes, (20.0, 35.0), strict=True):  # paint the lower pen first, the upper one over it
        mask = np.zeros(depth.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.rint(outlines_px(H_inv, b[None])[0]).astype(np.int32), 1)
        depth[mask > 0] = pose.t[2] - h
    lower, upper = metric_poses(boxes, H_inv, depth, K, pose, fallback_height_mm=0.0, part_thickness_mm=0.0)
    assert lower.position_mm[2] == pytest.approx(20.0, abs=0.6)
    assert upper.position_mm[2] == pytest.approx(35.0, abs=0.6)
    # without knowing which one lies on top, the shared pixels would be the upper pen's: its height
    alone, = metric_poses(boxes[:1], H_inv, depth, K, pose, fallback_height_mm=0.0, part_thickness_mm=0.0)
    assert alone.position_mm[2] > 25.0
    # an upper box that may not cover others (an unsure detection) leaves the lower pen all its pixels
    lower, upper = metric_poses(boxes, H_inv, depth, K, pose, fallback_height_mm=0.0, part_thickness_mm=0.0,
                                occluders=np.array([True, False]))
    assert lower.position_mm[2] > 25.0 and upper.position_mm[2] == pytest.approx(35.0, abs=0.6)


def test_the_depth_of_a_pen_on_top_is_hidden_where_the_pen_lies_not_where_its_box_was() -> None:
    """The upper pen's box is 18 px off along it: over the stretch it leaves out, the lower pen takes the upper
    one's height; hidden where the upper pen lies (its box centred by a first pass), the lower pen keeps its own."""
    pose = _straight_down()
    H_inv = np.linalg.inv(_roi_homography(pose))
    pens = np.array([[150.0, 150.0, 70.0, 18.0, 0.0], [165.0, 151.0, 70.0, 22.0, 6.0]])  # lower, upper
    depth = _flat_depth(pose, 0.0)
    for b, h in zip(pens, (20.0, 35.0), strict=True):
        mask = np.zeros(depth.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.rint(outlines_px(H_inv, b[None])[0]).astype(np.int32), 1)
        depth[mask > 0] = pose.t[2] - h
    boxes = pens.copy()
    boxes[1, 0] += 18.0  # the upper pen's box
    lower, upper = metric_poses(boxes, H_inv, depth, K, pose, fallback_height_mm=0.0, part_thickness_mm=0.0)
    assert lower.position_mm[2] > 25.0 and upper.position_mm[2] == pytest.approx(35.0, abs=0.6)
    lower, upper = metric_poses(boxes, H_inv, depth, K, pose, fallback_height_mm=0.0, part_thickness_mm=0.0,
                                occluder_boxes=pens)
    assert lower.position_mm[2] == pytest.approx(20.0, abs=0.6) and upper.position_mm[2] == pytest.approx(35.0, abs=0.6)


def test_a_pen_covered_by_a_higher_and_over_a_lower_neighbour_keeps_its_height() -> None:
    """A pen (20 mm) lies over a crossing pen (10 mm) at one end and under a pen along it (35 mm) elsewhere: no
    pixel of it lies outside both neighbours' boxes, but leaving out the higher one first keeps its own surface."""
    pose = _straight_down()
    H_inv = np.linalg.inv(_roi_homography(pose))
    boxes = np.array([[150.0, 150.0, 70.0, 18.0, 0.0],    # the pen
                      [170.0, 151.0, 70.0, 22.0, 3.0],    # the pen along it, on top
                      [128.0, 150.0, 70.0, 18.0, 90.0]])  # the pen across its end, under it
    depth = _flat_depth(pose, 0.0)
    for k, h in ((2, 10.0), (0, 20.0), (1, 35.0)):  # painted from the bottom up
        mask = np.zeros(depth.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.rint(outlines_px(H_inv, boxes[k][None])[0]).astype(np.int32), 1)
        depth[mask > 0] = pose.t[2] - h
    heights = [p.position_mm[2] for p in metric_poses(boxes, H_inv, depth, K, pose, fallback_height_mm=0.0,
                                                      part_thickness_mm=0.0)]
    assert heights == pytest.approx([20.0, 35.0, 10.0], abs=0.6)


def _paint_bar(depth: np.ndarray, centre: tuple[float, float], yaw_deg: float, h_mid: float, tilt_deg: float,
               length: float = 130.0, width: float = 18.0, height: float = 800.0) -> np.ndarray:
    """Paint the flat top of a bar (board mm) rising by ``tilt_deg`` along (cos yaw, sin yaw), seen by
    :func:`_straight_down` where it lies higher than what is painted already; returns its box in the ROI."""
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    table = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], axis=-1) * height + 275.0  # ray at h = 0
    d = np.array([math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))])
    n, k, c = np.array([-d[1], d[0]]), math.tan(math.radians(tilt_deg)), np.asarray(centre, float)
    a = (table - 275.0) @ d
    h = (h_mid + k * ((275.0 - c) @ d + a)) / (1.0 + k * a / height)  # the ray meets the top's plane
    p = 275.0 + (table - 275.0) * (1.0 - h / height)[..., None]
    on = (np.abs((p - c) @ d) <= length / 2 * math.cos(math.radians(tilt_deg))) & (np.abs((p - c) @ n) <= width / 2)
    depth[on] = np.minimum(depth[on], np.rint(height - h[on]))
    scale = 300.0 / 550.0 * height / (height - h_mid)  # ROI px per mm at the bar's middle
    seen = 275.0 + (c - 275.0) * height / (height - h_mid)
    return np.array([*(seen * 300.0 / 550.0), length * math.cos(math.radians(tilt_deg)) * scale, width * scale,
                     -yaw_deg % 180.0])


def _along_yaw(p: Pose, yaw_deg: float) -> float:
    """The pose's tilt expressed along ``yaw_deg``'s direction (its own yaw may point the other way)."""
    return p.tilt_deg if math.cos(math.radians(p.yaw_deg - yaw_deg)) > 0 else -p.tilt_deg


@pytest.mark.parametrize(("yaw_deg", "tilt_deg"), [(30.0, 12.0), (100.0, -18.0), (0.0, 6.0)])
def test_a_leaning_part_gets_its_tilt_within_half_a_degree(yaw_deg: float, tilt_deg: float) -> None:
    pose = _straight_down()
    depth = _flat_depth(pose, 0.0)
    box = _paint_bar(depth, (260.0, 280.0), yaw_deg, 40.0, tilt_deg)
    p, = metric_poses(box[None], np.linalg.inv(_roi_homography(pose)), depth, K, pose, fallback_height_mm=0.0,
                      part_thickness_mm=0.0)
    assert _along_yaw(p, yaw_deg) == pytest.approx(tilt_deg, abs=0.5)
    assert not p.tilt_low_confidence and not p.low_confidence


def test_a_pen_leaning_under_another_across_it_keeps_its_own_slope() -> None:
    """A pen leaning 10° along board +y with a flat pen lying across its middle, 12 mm above it: each keeps its
    own slope, also where the upper pen's box may not hide its depth (an unsure detection)."""
    pose = _straight_down()
    H_inv = np.linalg.inv(_roi_homography(pose))
    depth = _flat_depth(pose, 0.0)
    boxes = np.array([_paint_bar(depth, (275.0, 260.0), 90.0, 30.0, 10.0),
                      _paint_bar(depth, (270.0, 262.0), 5.0, 42.0, 0.0)])
    for occluders in (None, np.array([True, False])):
        leaning, across = metric_poses(boxes, H_inv, depth, K, pose, fallback_height_mm=0.0, part_thickness_mm=0.0,
                                       occluders=occluders)
        assert _along_yaw(leaning, 90.0) == pytest.approx(10.0, abs=0.5) and not leaning.tilt_low_confidence
        assert across.tilt_deg == pytest.approx(0.0, abs=0.5) and not across.tilt_low_confidence


def _only_middle(depth: np.ndarray, half_mm: float, height: float = 800.0) -> np.ndarray:
    """``depth`` without depth where the pixels' rays meet the table farther than ``half_mm`` from board x = 275."""
    table_x = (np.arange(depth.shape[1]) - K[0, 2]) / K[0, 0] * height + 275.0
    out = depth.copy()
    out[:, np.abs(table_x - 275.0) > half_mm] = 0
    return out


def test_a_tilt_the_depth_cannot_bear_out_is_zero_and_flagged() -> None:
    """A leaning part seen over 25 mm of its axis only (the rest without depth: fewer than ``min_tilt_span_mm``),
    and one whose depth scatters ±8 mm about its top (samples in the line's band spread as wide as it): tilt 0
    and flagged, the height still measured."""
    pose = _straight_down()
    H_inv = np.linalg.inv(_roi_homography(pose))
    depth = _flat_depth(pose, 0.0)
    box = _paint_bar(depth, (275.0, 275.0), 0.0, 40.0, 12.0)
    scattered = depth.copy()
    part = scattered < 790
    noise = np.random.default_rng(8).uniform(-8.0, 8.0, np.count_nonzero(part))
    scattered[part] = np.rint(scattered[part] + noise).astype(np.uint16)
    for seen in (_only_middle(depth, 12.5), scattered):
        p, = metric_poses(box[None], H_inv, seen, K, pose, fallback_height_mm=0.0, part_thickness_mm=0.0)
        assert p.tilt_deg == 0.0 and p.tilt_low_confidence
        assert not p.low_confidence and p.position_mm[2] == pytest.approx(40.0, abs=2.0)


def test_a_part_measured_steeper_than_max_tilt_deg_is_never_offered_unless_its_tilt_is_unsure() -> None:
    """A part leaning 18° beside a flat one, with ``[picking] max_tilt_deg = 15``: the leaning one is left out as
    too steep. Seen over 25 mm only, its tilt is unsure, published as 0: the rule does not exclude it."""
    pose = _straight_down()
    H_inv = np.linalg.inv(_roi_homography(pose))
    depth = _flat_depth(pose, 0.0)
    boxes = np.array([_paint_bar(depth, (275.0, 275.0), 0.0, 40.0, 18.0),
                      _paint_bar(depth, (275.0, 330.0), 0.0, 20.0, 0.0)])
    rules = PickRules(max_tilt_deg=15.0, check_clearance=False)
    for seen, offered, rejected in ((depth, [1], {0: Reason.TOO_STEEP}), (_only_middle(depth, 12.5), [0, 1], {})):
        poses = metric_poses(boxes, H_inv, seen, K, pose, fallback_height_mm=0.0, part_thickness_mm=0.0)
        picks = select_picks([Candidate(k, 0.9, 1, p, 7.5) for k, p in enumerate(poses)], rules, depth_mm=seen, K=K,
                             board_pose=pose)
        assert (picks.order, picks.rejected) == (offered, rejected)
    assert _along_yaw(poses[0], 0.0) == 0.0 and poses[0].tilt_low_confidence


def test_line_support_counts_the_samples_near_the_line_their_span_and_residual() -> None:
    """Samples 0, 1, −1 mm off the line h = 10 + 0.1 s at s = 0, 20, 40, and one 9 mm off (out of the band)."""
    s = np.array([0.0, 20.0, 40.0, 60.0])
    h = 10.0 + 0.1 * s + np.array([0.0, 1.0, -1.0, 9.0])
    support = line_support(s, h, 10.0, 0.1)
    assert (support.samples, support.span_mm) == (3, 40.0)
    assert support.residual_mm == pytest.approx(math.sqrt(2 / 3))
    t = DEFAULT_TUNING
    assert LineSupport(t.min_tilt_samples, t.min_tilt_span_mm, t.max_tilt_residual_mm).tilt_trusted(t)
    for fewer in (LineSupport(t.min_tilt_samples - 1, 100.0, 0.5), LineSupport(500, t.min_tilt_span_mm - 1, 0.5),
                  LineSupport(500, 100.0, t.max_tilt_residual_mm + 0.1)):
        assert not fewer.tilt_trusted(t)
    assert line_support(s, h, 100.0, 0.0) == LineSupport(0, 0.0, 0.0)


def test_a_frame_without_boxes_has_no_poses() -> None:
    pose = _straight_down()
    assert metric_poses(np.zeros((0, 5)), np.linalg.inv(_roi_homography(pose)), _flat_depth(pose, 0.0), K, pose,
                        fallback_height_mm=0.0, part_thickness_mm=15.0) == []


def test_box_centre_is_the_middle_of_a_thick_part_seen_obliquely() -> None:
    """The ray through the box centre meets the part's middle, half its thickness below the pick point."""
    pose = _straight_down()
    H_inv = np.linalg.inv(_roi_homography(pose))
    rbox = np.array([60.0, 60.0, 70.0, 18.0, 0.0])  # far off-centre: an oblique view
    depth = _flat_depth(pose, 30.0)
    p, = metric_poses(rbox[None], H_inv, depth, K, pose, fallback_height_mm=0.0, part_thickness_mm=20.0)
    assert p.position_mm == pytest.approx((*_seen_at((60 * 550 / 300, 60 * 550 / 300), 20.0), 30.0), abs=0.6)


def test_a_poses_middle_is_seen_at_its_box_centre_in_the_roi() -> None:
    """``boxes_in_roi`` inverts the centre ray: an oblique, thick part with no end in the depth to move it."""
    pose = _straight_down()
    H = _roi_homography(pose)
    rbox = np.array([60.0, 70.0, 70.0, 18.0, 20.0])
    p, = metric_poses(rbox[None], np.linalg.inv(H), _flat_depth(pose, 30.0), K, pose, fallback_height_mm=0.0,
                      part_thickness_mm=20.0)
    assert boxes_in_roi([p], H, K, pose, 20.0)[0, :2] == pytest.approx(rbox[:2], abs=1e-6)
    # a middle half a thickness lower would be seen nearer the camera's nadir (ROI centre 150, 150)
    nearer = boxes_in_roi([p], H, K, pose, 0.0)[0, :2]
    assert np.linalg.norm(nearer - 150.0) > np.linalg.norm(rbox[:2] - 150.0)


@pytest.mark.parametrize("tilt_deg", [-18.0, 18.0])
def test_a_tilted_pen_is_picked_at_the_middle_of_its_top_and_boxed_where_its_label_lies(tilt_deg: float) -> None:
    """A generated pen tilted 18° in the open, 60 mm above the bin floor (both ends in the depth), boxed by its
    label: its pose is the middle of its top, which lies a thickness's sin 18° share from the axis's middle
    towards the lower end (the axis's middle is 1.0 mm off), and its box centred on the pose is back on the
    label (the axis middle's image: 1.4–2.2 px off), though the raised end looks longer; its length, measured
    between its ends, gives the box the label's length too."""
    scene = sample_scene(np.random.default_rng([31, 0]), PRESETS["paper"], Board())
    along, up = scene.bin.frame[:, 0], scene.bin.frame[:, 2]
    turn = cv2.Rodrigues(np.cross(up, along) * np.radians(-tilt_deg))[0]
    pen = replace(scene.pens[0], R=turn @ np.column_stack([along, np.cross(up, along), up]),
                  centre=scene.bin.floor_origin + 60.0 * up)
    scene = replace(scene, pens=[pen])
    r = render(scene)
    rng = np.random.default_rng(5)
    color, depth = color_image(rng, scene, r), depth_image(rng, scene, r)
    label = ground_truth(scene, r, 300)[0]
    view = locate_roi(MarkerDetector(scene.board), color, scene.camera.K, None, 300)
    p = metric_poses(np.array([label.rbox]), np.linalg.inv(view.H), depth, scene.camera.K, view.pose,
                     fallback_height_mm=20.0, part_thickness_mm=15.0, part_length_mm=130.0)[0]
    assert np.linalg.norm(np.subtract(p.position_mm, label.position_mm)) < 0.6
    assert abs(abs(p.tilt_deg) - 18.0) < 3.0
    assert abs(p.length_mm - 2 * pen.half_length) < 2.5  # from its two ends in the depth
    box = boxes_in_roi([p], view.H, scene.camera.K, view.pose, 15.0, 130.0)[0]
    assert np.linalg.norm(box[:2] - label.rbox[:2]) < 0.5 and abs(box[2] - label.rbox[2]) < 1.5
    # published as unsure (tilt 0), the box is still placed by the slope the depth fit found, as its pose was
    unsure = replace(p, tilt_deg=0.0, tilt_low_confidence=True)
    np.testing.assert_array_equal(boxes_in_roi([unsure], view.H, scene.camera.K, view.pose, 15.0, 130.0)[0], box)
    assert p.fitted_tilt_deg == p.tilt_deg


def test_the_pick_point_of_a_tilted_part_lies_towards_its_lower_end() -> None:
    """Rising 1 in 2 along s (sin t = 0.447), 15 mm thick: 3.35 mm towards s < 0 from the axis's middle (placed by
    the box, or the raised end at s > 0), none from the top's (placed by the lower end), half from both ends."""
    assert pick_point_shift(0.5, (), 15.0) == pytest.approx(-7.5 * 0.5 / np.hypot(1.0, 0.5))
    assert pick_point_shift(0.5, (1,), 15.0) == pick_point_shift(0.5, (), 15.0)
    assert pick_point_shift(0.5, (-1,), 15.0) == 0.0
    assert pick_point_shift(0.5, (1, -1), 15.0) == pytest.approx(0.5 * pick_point_shift(0.5, (), 15.0))
    assert pick_point_shift(-0.5, (1,), 15.0) == 0.0  # falling along s: the end at s > 0 is the lower one
    assert pick_point_shift(0.0, (), 15.0) == 0.0


def test_missing_depth_falls_back_to_the_part_height_and_says_so() -> None:
    pose = _straight_down()
    H = _roi_homography(pose)
    rbox = np.array([150.0, 120.0, 70.0, 18.0, 0.0])
    p, = metric_poses(rbox[None], np.linalg.inv(H), np.zeros((480, 640), np.uint16), K, pose,
                      fallback_height_mm=35.0, part_thickness_mm=0.0)
    assert p.low_confidence and p.valid_depth_share == 0.0
    assert p.tilt_deg == 0.0 and p.tilt_low_confidence
    assert p.position_mm[2] == 35.0
    assert p.position_mm[:2] == pytest.approx(_seen_at((275.0, 220.0), 35.0), abs=0.1)  # on the ray, at h = 35


def test_paper_method_uses_the_planar_scale_and_the_centre_pixel() -> None:
    pose = _straight_down()
    H = _roi_homography(pose)
    assert camera_height_mm(pose) == pytest.approx(800.0)
    rbox = np.array([150.0, 120.0, 70.0, 18.0, 30.0])
    p = paper_pose(rbox, np.linalg.inv(H), _flat_depth(pose, 20.0), 2.0, camera_height_mm(pose))
    assert p.position_mm == pytest.approx((300.0, 240.0, 20.0))  # the paper's 2 mm/px
    assert p.yaw_deg == pytest.approx(150.0)
    assert p.tilt_deg == 0.0 and p.tilt_low_confidence  # one depth pixel says nothing of how the part leans


def test_height_fit_follows_a_tilted_part_with_one_end_hidden() -> None:
    rng = np.random.default_rng(0)
    s = rng.uniform(10, 60, 400)  # only one side of the centre visible
    h = 30.0 + 0.2 * s + rng.normal(0, 0.8, 400)
    h[:40] += 25.0  # an occluder's pixels
    assert fit_height_along_axis(s, h)[0] == pytest.approx(30.0, abs=1.0)


def test_height_fit_keeps_to_a_steep_part_under_a_flat_one_across_it() -> None:
    """A part tilted 23° with a flatter one lying across it 20–30 mm higher over a quarter of its strip (not
    covered by a sure box): the line follows the tilted part, not a compromise between the two."""
    rng = np.random.default_rng(1)
    s = rng.uniform(-55.0, 40.0, 500)
    h = 184.0 - 0.42 * s + rng.normal(0.0, 0.8, len(s))
    across = (s > 10.0) & (s < 36.0)
    h[across] = 204.0 + 0.1 * s[across] + rng.normal(0.0, 0.8, np.count_nonzero(across))
    h0, slope = fit_height_along_axis(s, h)
    assert h0 == pytest.approx(184.0, abs=1.0) and slope == pytest.approx(-0.42, abs=0.03)


def test_height_fit_keeps_to_a_part_that_another_lying_on_it_covers_mostly() -> None:
    """A part with 60 % of its strip under a part lying on it (15 mm higher, no sure box over it): its own top is
    the lower surface, although the upper one has more samples."""
    rng = np.random.default_rng(2)
    s = rng.uniform(-50.0, 50.0, 500)
    h = 40.0 + rng.normal(0.0, 0.8, len(s))
    h[s > -10.0] += 15.0
    h0, slope = fit_height_along_axis(s, h)
    assert h0 == pytest.approx(40.0, abs=1.0) and slope == pytest.approx(0.0, abs=0.03)


def test_height_fit_keeps_a_tilted_part_against_a_flatter_line_a_little_below_it() -> None:
    """A part tilted 11° whose strip past 10 mm sees a flat surface 3 mm below the part's line there: the flat line
    through it and across the part has over a third of the samples and lies lower, but so little lower is no part
    under a cover: the tilted part's line stays."""
    rng = np.random.default_rng(4)
    s = rng.uniform(-60.0, 60.0, 600)
    h = 150.0 - 0.2 * s + rng.normal(0.0, 0.6, len(s))
    past = s > 10.0
    h[past] = 145.0 + rng.normal(0.0, 0.6, np.count_nonzero(past))
    h0, slope = fit_height_along_axis(s, h)
    assert h0 == pytest.approx(150.0, abs=1.0) and slope == pytest.approx(-0.2, abs=0.03)


def test_height_fit_keeps_a_tilted_part_whose_middle_another_covers() -> None:
    """A part tilted 15° seen only at its two ends, its middle under a sure box: the flat line through its lower
    end's samples has over a third of them and lies 12 mm lower, but the tilted line explains them all."""
    rng = np.random.default_rng(6)
    s = np.r_[rng.uniform(-60.0, -45.0, 50), rng.uniform(40.0, 55.0, 45)]
    h = 100.0 + 0.27 * s + rng.normal(0.0, 0.5, len(s))
    h0, slope = fit_height_along_axis(s, h)
    assert h0 == pytest.approx(100.0, abs=1.0) and slope == pytest.approx(0.27, abs=0.03)


def test_height_fit_takes_no_line_that_bridges_a_part_and_a_higher_one() -> None:
    """A flat part seen from −25 to 33 mm, a part 18 mm higher lying across its strip from 41 mm on: a steep line
    through the flat part's samples near 20 mm and the higher part's has over a third of them and lies lower at
    the box's middle, but it climbs above the flat line there: the part is the flat line."""
    rng = np.random.default_rng(2)
    s = np.r_[rng.uniform(-25.0, 33.0, 190), rng.uniform(41.0, 55.0, 53)]
    h = np.where(s < 35.0, 52.5, 70.5) + rng.normal(0.0, 0.5, len(s))
    h0, slope = fit_height_along_axis(s, h)
    assert h0 == pytest.approx(52.5, abs=0.5) and slope == pytest.approx(0.0, abs=0.02)


def test_height_fit_ignores_a_little_lower_depth_in_the_strip() -> None:
    """15 % of the strip seeing the floor past a part's end (a box a little long): the part's top stays."""
    rng = np.random.default_rng(3)
    s = rng.uniform(-50.0, 50.0, 500)
    h = 40.0 + rng.normal(0.0, 0.8, len(s))
    h[s > 35.0] = rng.normal(0.0, 0.8, np.count_nonzero(s > 35.0))
    assert fit_height_along_axis(s, h)[0] == pytest.approx(40.0, abs=1.0)


def _profile(ends: tuple[float, float], beyond: tuple[float, float], seed: int = 0,
             over: tuple[tuple[float, float], ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Depth samples along an axis: heights 0 (± noise) on a part between ``ends``, ``beyond`` past each end,
    20 mm higher where a part lies ``over`` it (intervals)."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-100.0, 100.0, 1500)
    dh = rng.normal(0.0, 1.0, len(s))
    dh[s < ends[0]] += beyond[0]
    dh[s > ends[1]] += beyond[1]
    for lo, hi in over:
        dh[(s > lo) & (s < hi)] = 20.0 + rng.normal(0.0, 1.0, np.count_nonzero((s > lo) & (s < hi)))
    return s, dh


def test_both_ends_in_the_depth_place_the_middle_between_them() -> None:
    s, dh = _profile((-63.0, 71.0), (-15.0, -15.0))  # lying on the table: 15 mm steps at both ends
    assert middle_offset(s, dh, 15.0, 140.0) == (pytest.approx(4.0, abs=0.5), (1, -1), pytest.approx(134.0, abs=1.0))
    s, dh = _profile((-63.0, 71.0), (-15.0, -10.0))  # one end over a lower pen
    assert middle_offset(s, dh, 15.0, 134.0, 130.0)[:2] == (pytest.approx(4.0, abs=0.5), (1, -1))


def test_an_end_under_a_higher_part_is_half_the_part_length_from_the_end_seen() -> None:
    """A 130 mm part from −55 to 75 mm, a higher one over it from 45 mm on; the box (124 mm, as a network guesses
    a hidden end) sits at 0. The middle is 65 mm from the end seen, or half the box's length without a part
    length."""
    s, dh = _profile((-55.0, 75.0), (-15.0, -15.0), over=((45.0, 100.0),))
    assert middle_offset(s, dh, 15.0, 124.0, 130.0) == (pytest.approx(10.0, abs=0.5), (-1,), 0.0)
    assert middle_offset(s, dh, 15.0, 124.0) == (pytest.approx(7.0, abs=0.5), (-1,), 0.0)
    gap = (s > -10.0) & (s < 10.0)
    dh[gap] -= 15.0  # lower depth inside: the "top" was another part's, lying across this one
    assert middle_offset(s, dh, 15.0, 124.0, 130.0) is None


def test_the_other_end_is_looked_for_a_part_length_from_the_end_seen() -> None:
    """A 130 mm part from −80 to 50 mm, its box (134 mm) 15 mm off along it: the usual strip (±80 mm) sees the end
    at 50 mm but stops at the other; past the strip the depth shows it, a part's length away. Without the samples
    past the strip the box's middle stays."""
    s, dh = _profile((-80.0, 50.0), (-15.0, -15.0))
    near = np.abs(s) <= 0.6 * 134.0
    past = (s[~near], dh[~near])
    assert middle_offset(s[near], dh[near], 15.0, 134.0, 130.0, lambda: past) == (pytest.approx(-15.0, abs=0.5),
                                                                                 (1, -1), pytest.approx(130.0, abs=1.0))
    assert middle_offset(s[near], dh[near], 15.0, 134.0, 130.0) is None


def test_a_part_hidden_at_both_ends_covers_all_of_its_own_depth() -> None:
    """Seen only from −35 to 75 mm, a 130 mm part cannot have its middle at the box's 0: it must lie within
    65 mm of both, so it moves to 10 mm (its true middle, 20 mm, cannot be told); a box whose middle fits the
    depth stays."""
    s, dh = _profile((-45.0, 85.0), (-15.0, -15.0), over=((-100.0, -35.0), (75.0, 100.0)))
    assert middle_offset(s, dh, 15.0, 130.0, 130.0) == (pytest.approx(10.0, abs=0.5), (), 0.0)
    assert middle_offset(s - 15.0, dh, 15.0, 130.0, 130.0) == (0.0, (), 0.0)


def test_an_end_next_to_a_depth_shadow_is_at_the_last_sample_on_the_part() -> None:
    """No depth from 60 to 68 mm past the part's last sample (the camera's shadow): the end is within a
    millimetre of that sample, not halfway across the gap; without the gap the end is halfway between samples."""
    s = np.r_[np.arange(40.0, 60.1, 1.5), np.arange(68.0, 80.0, 1.5)]
    dh = np.where(s < 64.0, 0.0, -15.0)
    end = find_end(s, dh, 15.0, 62.0)
    assert end is not None and 59.5 < end <= 59.5 + 1.0
    s = np.arange(40.0, 80.0, 1.5)
    dh = np.where(s < 64.0, 0.0, -15.0)
    assert find_end(s, dh, 15.0, 62.0) == pytest.approx(0.5 * (s[s < 64].max() + s[s >= 64].min()))


def test_an_end_before_a_gap_is_not_beyond_the_part_lying_end_to_end_with_it() -> None:
    """The part ends at 63 mm; after a gap of lower samples another part lies end to end with it at the same
    height, to 79 mm. The end is at the gap (63.5 mm), not past the other part, where without the gap rule the
    split that classifies the most samples lay (79.5 mm)."""
    s = np.arange(43.0, 83.0, 1.0)
    dh = np.select([s < 64.0, s < 67.0, s < 80.0], [0.0, -12.0, 0.0], -12.0)
    assert find_end(s, dh, 15.0, 63.0) == pytest.approx(63.5)
    no_gap = np.where((s >= 64.0) & (s < 67.0), 0.0, dh)  # one part to 79 mm
    assert find_end(s, no_gap, 15.0, 63.0) == pytest.approx(79.5)


def test_a_lower_part_beneath_does_not_extend_the_reach() -> None:
    """Past a higher part lying across it (30–60 mm), samples 6.5 mm below the part's top: the pen it lies on,
    not its own top, so the part reaches 30 mm; the same samples at its top reach 70 mm."""
    s = np.arange(1.0, 71.0, 1.0)
    dh = np.select([s < 30.0, s < 60.0], [0.0, 20.0], -6.5)
    assert reach(s, dh, 15.0) == (pytest.approx(29.0), math.inf)
    assert reach(s, np.where(s >= 60.0, 0.0, dh), 15.0) == (pytest.approx(70.0), math.inf)


def test_a_part_ends_before_a_gap_even_far_from_its_box_end() -> None:
    """A box 133 mm long, 26 mm off along a 128 mm part: the depth drops 15 mm at −38 mm (the part's end, past
    the end search's window) and a higher part lies over it from 30 mm on. The part reaches from −38 mm to at
    least 30 mm and cannot go on past the drop, so its middle is 25.5–26 mm ahead, not the box's."""
    s = np.arange(-80.0, 80.0, 0.5)
    dh = np.select([s < -38.0, s <= 30.0], [-15.0, 0.0], 20.0)
    assert reach(-s, dh, 15.0) == (pytest.approx(38.0), pytest.approx(38.5))
    assert middle_offset(s, dh, 15.0, 133.0, 128.0) == (pytest.approx(25.5), (), 0.0)
    no_drop = np.where(s < -38.0, 20.0, dh)  # a higher part over both ends: the box's middle fits
    assert middle_offset(s, no_drop, 15.0, 133.0, 128.0) == (0.0, (), 0.0)


def test_depth_on_one_side_of_the_box_middle_only_is_no_error() -> None:
    """A box whose strip has depth behind its middle only (the rest off the image or under other boxes): the
    part reaches nowhere ahead, and the pose goes on (this once raised mid-cycle)."""
    s, dh = _profile((-63.0, 71.0), (-15.0, -15.0))
    behind = s < 0
    assert reach(s[behind], dh[behind], 15.0) == (0.0, math.inf)
    placed = middle_offset(s[behind], dh[behind], 15.0, 134.0, 130.0)
    assert placed is None or abs(placed.offset) < 70.0


def test_an_end_whose_shadow_outlasts_the_search_window_is_still_seen() -> None:
    """The part's depth stops at 75 mm and comes back, lower, only at 92 mm — past the 48–88 mm window around the
    box's end at 68 mm: the end is at the last sample on the part. Where the strip simply stops after the part's
    last sample, nothing says the part ends there."""
    s = np.r_[np.arange(50.0, 75.1, 1.0), np.arange(92.0, 98.0, 1.0)]
    dh = np.where(s < 80.0, 0.0, -40.0)
    end = find_end(s, dh, 15.0, 68.0)
    assert end is not None and 75.0 < end <= 75.0 + 1.0
    assert find_end(s[s < 80.0], dh[s < 80.0], 15.0, 68.0) is None


@pytest.mark.parametrize(("ends", "beyond", "length", "why"), [
    ((-63.0, 71.0), (-15.0, 0.0), 134.0, "one end against a part of the same height"),
    ((-63.0, 71.0), (0.0, 0.0), 134.0, "the depth runs on at the part's height past both ends"),
    ((-45.0, 45.0), (-15.0, -15.0), 134.0, "ends much nearer than the box is long"),
    ((-63.0, 71.0), (-15.0, -15.0), 0.0, "no thickness known"),
    ((-63.0, 71.0), (-15.0, -15.0), 400.0, "no samples where the ends should be"),
])
def test_the_box_middle_stays_where_the_depth_cannot_place_the_part(ends: tuple[float, float],
                                                                     beyond: tuple[float, float], length: float,
                                                                     why: str) -> None:
    s, dh = _profile(ends, beyond)
    placed = middle_offset(s, dh, 0.0 if why == "no thickness known" else 15.0, length)
    assert placed is None or placed.offset == 0.0, why


def test_a_box_off_along_the_part_is_moved_to_the_part_ends_seen_in_depth() -> None:
    """A pen of 20 mm at the board centre; the box is 3 px (5.5 mm) off along it. The depth puts it back, from both
    ends, or from one end and the part's length where a higher part covers the other."""
    pose = _straight_down()
    H_inv = np.linalg.inv(_roi_homography(pose))
    pen = np.array([150.0, 150.0, 70.0, 18.0, 0.0])
    depth = _flat_depth(pose, 0.0)
    mask = np.zeros(depth.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.rint(outlines_px(H_inv, pen[None] * [1, 1, 780 / 800, 780 / 800, 1])[0] * 16
                                     ).astype(np.int32), 1, cv2.LINE_8, shift=4)  # its top, seen from 780 mm
    depth[mask > 0] = pose.t[2] - 20.0
    box = pen + np.array([3.0, 0, 0, 0, 0])
    p, = metric_poses(box[None], H_inv, depth, K, pose, fallback_height_mm=0.0, part_thickness_mm=15.0)
    assert p.position_mm == pytest.approx((275.0, 275.0, 20.0), abs=0.6)
    covered = depth.copy()
    cv2.fillConvexPoly(mask, np.rint(outlines_px(H_inv, np.array([[185.0, 150.0, 40.0, 40.0, 0.0]]))[0]
                                     ).astype(np.int32), 2)
    covered[mask == 2] = pose.t[2] - 40.0
    p, = metric_poses(box[None], H_inv, covered, K, pose, fallback_height_mm=0.0, part_thickness_mm=15.0,
                      part_length_mm=70 * 780 / 800 * 550 / 300)  # its top: 70 px seen from 780 mm
    assert p.position_mm == pytest.approx((275.0, 275.0, 20.0), abs=0.6)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pose") / "paper"
    generate(out, 10, seed=21, preset="paper", progress=False)
    return out


def test_metric_pose_on_generated_scenes_meets_the_accuracy_budget(scenes: Path) -> None:
    """With ground-truth boxes, markers found in the image and the measured depth: DESIGN.md's pose targets."""
    rec = Recording(scenes)
    errors, h_errors, yaw_errors = [], [], []
    for f in rec:
        view = locate_roi(MarkerDetector(rec.info.board), f.color, f.K, None, 300)
        H, board_pose = view.H, view.pose
        boxes = np.array([o.rbox for o in f.objects]).reshape(-1, 5)
        poses = metric_poses(boxes, np.linalg.inv(H), f.depth, f.K, board_pose, fallback_height_mm=20.0,
                             part_thickness_mm=15.0)
        for o, p in zip(f.objects, poses, strict=True):
            if o.difficult:
                continue
            e = np.subtract(p.position_mm, o.position_mm)
            errors.append(np.linalg.norm(e))
            h_errors.append(abs(e[2]))
            d = abs(p.yaw_deg - o.yaw_deg) % 180
            yaw_errors.append(min(d, 180 - d))
    assert len(errors) >= 20
    assert np.mean(errors) <= 3.0 and np.max(errors) <= 15.0
    assert np.mean(h_errors) <= 2.0
    assert np.mean(yaw_errors) <= 0.3 and np.max(yaw_errors) < 3.0  # tilted pens: each end at its own height


def test_windowed_marker_search_finds_what_the_full_search_finds(scenes: Path) -> None:
    """Searching near the last corners is ~10× cheaper; the corners agree to a fraction of a pixel."""
    rec = Recording(scenes)
    detector = MarkerDetector(rec.info.board)
    for f in rec:
        full = detector.detect(f.color)
        windowed = detector.detect(f.color, near=full)
        assert set(windowed) == set(full)
        assert max(float(np.abs(full[k] - windowed[k]).max()) for k in full) < 0.6
        moved = {k: v + 200.0 for k, v in full.items()}  # stale hints: falls back to the whole image
        assert set(detector.detect(f.color, near=moved)) == set(full)


def test_boxes_off_along_the_pens_are_put_back_by_the_depth_on_generated_scenes(scenes: Path) -> None:
    """Ground-truth boxes moved 3 px (5.5 mm) along their pens: where the pens lie in the open, their ends in the
    depth put the pick point back, and the box centred on its pose (as the perception cycle does) is back too."""
    rec = Recording(scenes)
    errors, back = [], []
    for f in rec:
        view = locate_roi(MarkerDetector(rec.info.board), f.color, f.K, None, 300)
        gt = np.array([o.rbox for o in f.objects]).reshape(-1, 5)
        boxes = gt.copy()
        a = np.deg2rad(boxes[:, 4])
        boxes[:, :2] += 3.0 * np.c_[np.cos(a), -np.sin(a)]
        poses = metric_poses(boxes, np.linalg.inv(view.H), f.depth, f.K, view.pose, fallback_height_mm=20.0,
                             part_thickness_mm=15.0)
        open_ = np.array([o.visible_fraction > 0.95 for o in f.objects])
        errors += [np.linalg.norm(np.subtract(p.position_mm, o.position_mm))
                   for o, p, k in zip(f.objects, poses, open_, strict=True) if k]
        back += list(np.linalg.norm(boxes_in_roi(poses, view.H, f.K, view.pose, 15.0)[open_, :2] - gt[open_, :2],
                                    axis=1))
    assert len(errors) >= 15
    assert np.median(errors) <= 2.0  # the boxes alone: 5.5 mm
    assert np.median(back) <= 1.0  # px; the boxes alone: 3
