"""Pick selection: outcomes, filters, ordering, avoid list, gripper clearance from the depth image."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.markers import BoardPose
from daemon.picking import AvoidList, Candidate, Gripper, Outcome, PickRules, finger_footprints_mm, select_picks
from daemon.pose import Pose

K = np.array([[380.0, 0, 320.0], [0, 380.0, 240.0], [0, 0, 1]])
BOARD = BoardPose(np.eye(3), np.array([-275.0, -275.0, 800.0]), 0.0)  # straight down from 800 mm
FLOOR = np.full((480, 640), 790, np.uint16)  # a floor 10 mm above the table


def cand(i: int, x: float, y: float, h: float, score: float = 0.9, yaw: float = 0.0, low: bool = False) -> Candidate:
    return Candidate(i, score, 1, Pose((x, y, h), yaw, 0.0 if low else 1.0, low))


def select(cands: list[Candidate], depth: np.ndarray = FLOOR, **rules: object) -> object:
    return select_picks(cands, PickRules(**rules), depth_mm=depth, K=K, board_pose=BOARD)  # type: ignore[arg-type]


def test_outcomes_distinguish_empty_from_nothing_pickable() -> None:
    assert select([]).outcome is Outcome.BIN_EMPTY
    s = select([cand(0, 275, 275, 25, score=0.3)])
    assert s.outcome is Outcome.NONE_PICKABLE and s.rejected == {0: "score"}
    assert select([cand(0, 275, 275, 25)]).outcome is Outcome.PICKS_AVAILABLE


def test_default_rules_leave_boxes_just_above_the_detection_threshold_unpicked() -> None:
    """The shipped card keeps detections from 0.5; picks need 0.6 by default (few, and often far off, below)."""
    s = select([cand(0, 275, 275, 25, score=0.55), cand(1, 300, 300, 25, score=0.65)], check_clearance=False)
    assert s.order == [1] and s.rejected == {0: "score"}


def test_ordering_strategies() -> None:
    cands = [cand(0, 200, 200, 20, 0.95), cand(1, 300, 300, 40, 0.7), cand(2, 350, 260, 30, 0.8)]
    assert select(cands, check_clearance=False).order == [1, 2, 0]
    assert select(cands, order="score", check_clearance=False).order == [0, 2, 1]
    assert select(cands, order="nearest", nearest_to_mm=(360.0, 250.0), check_clearance=False).order == [2, 1, 0]


def test_bin_polygon_and_low_confidence_filters() -> None:
    square = ((100.0, 100.0), (450.0, 100.0), (450.0, 450.0), (100.0, 450.0))
    s = select([cand(0, 50, 275, 20), cand(1, 275, 275, 20, low=True)], bin_polygon_mm=square)
    assert s.rejected == {0: "outside_bin"} and s.order == [1]
    assert select([cand(1, 275, 275, 20, low=True)], allow_low_confidence=False).rejected == {1: "depth"}


def test_one_part_detected_twice_is_one_pick() -> None:
    """Two boxes on one pen (pick points 3 mm apart, yaws 4° apart): the surer one is the pick. A pen crossing
    it at the same point, or one lying under it, is another part."""
    s = select([cand(0, 275, 275, 40, 0.7, yaw=30.0), cand(1, 277, 273, 41, 0.9, yaw=34.0)], check_clearance=False)
    assert s.order == [1] and s.rejected == {0: "same_part"}
    s = select([cand(0, 275, 275, 40, 0.7, yaw=30.0), cand(1, 275, 275, 40, 0.9, yaw=100.0),
                cand(2, 275, 275, 20, 0.8, yaw=30.0)], check_clearance=False)
    assert s.order == [1, 0, 2] and s.rejected == {}
    assert select([cand(0, 275, 275, 40, yaw=179.0), cand(1, 276, 275, 40, 0.8, yaw=2.0)],
                  check_clearance=False).rejected == {1: "same_part"}  # 3° apart across 0°/180°


def test_avoid_list_blocks_nearby_picks_for_a_few_cycles() -> None:
    avoid = AvoidList(cycles=2)
    avoid.add((275.0, 275.0, 20.0))
    rules = PickRules(check_clearance=False, avoid_radius_mm=20.0)
    pick = [cand(0, 285, 280, 20)]
    for expected in ("avoid_list", "avoid_list", None):
        s = select_picks(pick, rules, depth_mm=FLOOR, K=K, board_pose=BOARD, avoid=avoid)
        assert s.rejected.get(0) == expected
        avoid.tick()


def _raise_block(depth: np.ndarray, quad_mm: np.ndarray, top_mm: float) -> np.ndarray:
    """Depth of a box whose top is at ``top_mm`` over the board-plane rectangle spanned by ``quad_mm``."""
    out = depth.copy()
    z = 800.0 - top_mm  # straight-down camera: board (x, y) at height h is at pixel c + f·(x − 275)/(800 − h)
    (u0, v0), (u1, v1) = (np.array([320.0, 240.0]) + 380.0 * (q - 275.0) / z for q in (quad_mm.min(0), quad_mm.max(0)))
    out[int(np.floor(v0)):int(np.ceil(v1)) + 1, int(np.floor(u0)):int(np.ceil(u1)) + 1] = round(z)
    return out


def test_gripper_clearance_reads_the_neighbours_from_depth() -> None:
    gripper = Gripper(finger_length_mm=20, finger_width_mm=10, opening_mm=45, grasp_depth_mm=10)
    part = cand(0, 275, 275, 26.0, yaw=0.0)
    fingers = finger_footprints_mm(part.pose, gripper)
    assert fingers.shape == (2, 4, 2)
    np.testing.assert_allclose(fingers[1].mean(axis=0), (275, 275 + 22.5 + 5))
    assert select([part], gripper=gripper).order == [0]
    # a neighbour as high as the part, right where the +y finger must go down
    blocked = _raise_block(FLOOR, fingers[1], top_mm=26.0)
    s = select([part], depth=blocked, gripper=gripper)
    assert s.outcome is Outcome.NONE_PICKABLE and s.rejected == {0: "clearance"}
    # the same neighbour lower than the fingertips (26 − 10 = 16 mm) leaves room
    assert select([part], depth=_raise_block(FLOOR, fingers[1], top_mm=14.0), gripper=gripper).order == [0]


@pytest.mark.parametrize("yaw", [0.0, 37.0, 90.0, 151.0])
def test_finger_footprints_lie_across_the_part(yaw: float) -> None:
    f = finger_footprints_mm(Pose((100.0, 50.0, 20.0), yaw, 1.0, False), Gripper(opening_mm=40, finger_width_mm=8))
    centres = f.mean(axis=1)
    axis = np.array([np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))])
    np.testing.assert_allclose((centres - (100, 50)) @ axis, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(centres - (100, 50), axis=1), 24.0)
