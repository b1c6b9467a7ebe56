"""Pick selection: outcomes, filters, ordering, avoid list, gripper clearance from the depth image."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from daemon.calibration import RobotTransform
from daemon.detect.postprocess import Detections
from daemon.markers import BoardPose
from daemon.picking import (
    AvoidList,
    Candidate,
    Gripper,
    Outcome,
    PickRules,
    candidates,
    finger_footprints_mm,
    inside_distance_mm,
    select_picks,
)
from daemon.pose import Pose
from daemon.pose.sizes import ClassSizes, PartSizes, class_sizes
from daemon.publish.robot_frame import base_point_mm
from daemon.reasons import Reason, summarize

K = np.array([[380.0, 0, 320.0], [0, 380.0, 240.0], [0, 0, 1]])
BOARD = BoardPose(np.eye(3), np.array([-275.0, -275.0, 800.0]), 0.0)  # straight down from 800 mm
FLOOR = np.full((480, 640), 790, np.uint16)  # a floor 10 mm above the table


SQUARE = ((100.0, 100.0), (450.0, 100.0), (450.0, 450.0), (100.0, 450.0))


def cand(i: int, x: float, y: float, h: float, score: float = 0.9, yaw: float = 0.0, low: bool = False,
         tilt: float = 0.0, grasp_depth: float = 7.5) -> Candidate:
    return Candidate(i, score, 1, Pose((x, y, h), yaw, 0.0 if low else 1.0, low, tilt_deg=tilt), grasp_depth)


def select(cands: list[Candidate], depth: np.ndarray = FLOOR, to_base: object = None, **rules: object) -> object:
    return select_picks(cands, PickRules(**rules), depth_mm=depth, K=K, board_pose=BOARD,  # type: ignore[arg-type]
                        to_base=to_base)  # type: ignore[arg-type]


def test_outcomes_distinguish_empty_from_nothing_pickable() -> None:
    assert select([]).outcome is Outcome.BIN_EMPTY
    s = select([cand(0, 275, 275, 25, score=0.3)])
    assert s.outcome is Outcome.NONE_PICKABLE and s.rejected == {0: Reason.SCORE}
    assert select([cand(0, 275, 275, 25)]).outcome is Outcome.PICKS_AVAILABLE


def test_default_rules_leave_boxes_just_above_the_detection_threshold_unpicked() -> None:
    """The shipped card keeps detections from 0.5; picks need 0.6 by default (few, and often far off, below)."""
    s = select([cand(0, 275, 275, 25, score=0.55), cand(1, 300, 300, 25, score=0.65)], check_clearance=False)
    assert s.order == [1] and s.rejected == {0: Reason.SCORE}


def test_ordering_strategies() -> None:
    cands = [cand(0, 200, 200, 20, 0.95), cand(1, 300, 300, 40, 0.7), cand(2, 350, 260, 30, 0.8)]
    assert select(cands, check_clearance=False).order == [1, 2, 0]
    assert select(cands, order="score", check_clearance=False).order == [0, 2, 1]
    assert select(cands, order="nearest", nearest_to_mm=(360.0, 250.0), check_clearance=False).order == [2, 1, 0]


def test_bin_polygon_and_low_confidence_filters() -> None:
    s = select([cand(0, 50, 275, 20), cand(1, 275, 275, 20, low=True)], bin_polygon_mm=SQUARE)
    assert s.rejected == {0: Reason.OUTSIDE_BIN} and s.order == [1]
    assert select([cand(1, 275, 275, 20, low=True)], allow_low_confidence=False).rejected == {1: Reason.DEPTH}


def test_one_part_detected_twice_is_one_pick() -> None:
    """Two boxes on one pen (pick points 3 mm apart, yaws 4° apart): the surer one is the pick. A pen crossing
    it at the same point, or one lying under it, is another part."""
    s = select([cand(0, 275, 275, 40, 0.7, yaw=30.0), cand(1, 277, 273, 41, 0.9, yaw=34.0)], check_clearance=False)
    assert s.order == [1] and s.rejected == {0: Reason.SAME_PART}
    s = select([cand(0, 275, 275, 40, 0.7, yaw=30.0), cand(1, 275, 275, 40, 0.9, yaw=100.0),
                cand(2, 275, 275, 20, 0.8, yaw=30.0)], check_clearance=False)
    assert s.order == [1, 0, 2] and s.rejected == {}
    assert select([cand(0, 275, 275, 40, yaw=179.0), cand(1, 276, 275, 40, 0.8, yaw=2.0)],
                  check_clearance=False).rejected == {1: Reason.SAME_PART}  # 3° apart across 0°/180°


def test_avoid_list_blocks_nearby_picks_for_a_few_cycles() -> None:
    avoid = AvoidList(cycles=2)
    avoid.add((275.0, 275.0, 20.0))
    rules = PickRules(check_clearance=False, avoid_radius_mm=20.0)
    pick = [cand(0, 285, 280, 20)]
    for expected in (Reason.AVOID_LIST, Reason.AVOID_LIST, None):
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
    gripper = Gripper(finger_length_mm=20, finger_width_mm=10, opening_mm=45)
    part = cand(0, 275, 275, 26.0, yaw=0.0, grasp_depth=10)
    fingers = finger_footprints_mm(part.pose, gripper)
    assert fingers.shape == (2, 4, 2)
    np.testing.assert_allclose(fingers[1].mean(axis=0), (275, 275 + 22.5 + 5))
    assert select([part], gripper=gripper).order == [0]
    # a neighbour as high as the part, right where the +y finger must go down
    blocked = _raise_block(FLOOR, fingers[1], top_mm=26.0)
    s = select([part], depth=blocked, gripper=gripper)
    assert s.outcome is Outcome.NONE_PICKABLE and s.rejected == {0: Reason.CLEARANCE}
    # the same neighbour lower than the fingertips (26 − 10 = 16 mm) leaves room
    assert select([part], depth=_raise_block(FLOOR, fingers[1], top_mm=14.0), gripper=gripper).order == [0]


def test_a_clearance_tolerance_lets_depth_just_above_the_fingertips_pass() -> None:
    """Depth 2 mm above the fingertips (26 − 10 = 16 mm) blocks a finger without tolerance, not with 3 mm; 5 mm
    above still does."""
    gripper = Gripper(finger_length_mm=20, finger_width_mm=10, opening_mm=45)
    part = cand(0, 275, 275, 26.0, grasp_depth=10)
    finger = finger_footprints_mm(part.pose, gripper)[1]
    near = _raise_block(FLOOR, finger, top_mm=18.0)
    assert select([part], depth=near, gripper=gripper).rejected == {0: Reason.CLEARANCE}
    assert select([part], depth=near, gripper=gripper, clearance_tolerance_mm=3.0).order == [0]
    above = _raise_block(FLOOR, finger, top_mm=21.0)
    assert select([part], depth=above, gripper=gripper, clearance_tolerance_mm=3.0).rejected == {0: Reason.CLEARANCE}


def test_default_fingertips_stay_above_the_floor_a_thin_part_lies_on() -> None:
    """The default gripper grips at the part's middle: a pen whose top is 8.5 mm above the bin floor (a real
    D455 frame's smoothed pens rise 8-13 mm) leaves its fingertips above the floor, so a clear floor is no
    obstacle; a neighbour as high as the part still is."""
    part = cand(0, 275, 275, 18.5)
    assert select([part]).order == [0]
    fingers = finger_footprints_mm(part.pose, Gripper())
    assert select([part], depth=_raise_block(FLOOR, fingers[0], top_mm=18.5)).rejected == {0: Reason.CLEARANCE}


def _frame(*poses: Pose) -> Detections:
    """A frame's detections of classes 1, 2, … (the boxes play no part in pick selection)."""
    return Detections(np.zeros((len(poses), 5)), np.full(len(poses), 0.9), np.arange(1, len(poses) + 1))


def test_each_class_is_judged_at_its_own_grasp_depth() -> None:
    """A pen (15 mm thick: fingertips 7.5 mm below its top) and an M8 bolt (8 mm, from the card: 4 mm), both with
    their tops 26 mm up and a neighbour 20 mm high where the +y finger must come down. In the one depth image the
    pen's fingertips (18.5 mm) would hit their neighbour, the bolt's (22 mm) pass over theirs."""
    poses = (Pose((200.0, 275.0, 26.0), 0.0, 1.0, False), Pose((350.0, 275.0, 26.0), 0.0, 1.0, False))
    sizes = class_sizes(["pen", "bolt"], {"bolt": PartSizes(part_thickness_mm=8.0)}, {}, ClassSizes(130.0, 15.0, 20.0))
    cands = candidates(_frame(*poses), poses, [sizes[1], sizes[2]])
    assert [c.grasp_depth_mm for c in cands] == [7.5, 4.0]
    depth = FLOOR
    for p in poses:
        depth = _raise_block(depth, finger_footprints_mm(p, Gripper())[1], top_mm=20.0)
    s = select(cands, depth=depth)
    assert s.order == [1] and s.rejected == {0: Reason.CLEARANCE}


@pytest.mark.parametrize("yaw", [0.0, 37.0, 90.0, 151.0])
def test_finger_footprints_lie_across_the_part(yaw: float) -> None:
    f = finger_footprints_mm(Pose((100.0, 50.0, 20.0), yaw, 1.0, False), Gripper(opening_mm=40, finger_width_mm=8))
    centres = f.mean(axis=1)
    axis = np.array([np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))])
    np.testing.assert_allclose((centres - (100, 50)) @ axis, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(centres - (100, 50), axis=1), 24.0)


def test_pick_points_near_the_bin_wall_are_left_out() -> None:
    """The wall margin is measured from the bin polygon's nearest edge, inside it; 0 (default) leaves all in."""
    assert inside_distance_mm((110.0, 275.0), np.array(SQUARE)) == pytest.approx(10.0)
    assert inside_distance_mm((90.0, 275.0), np.array(SQUARE)) == pytest.approx(-10.0)
    near, middle, out = cand(0, 275, 110, 20), cand(1, 275, 275, 20), cand(2, 275, 90, 20)
    s = select([near, middle, out], bin_polygon_mm=SQUARE, wall_margin_mm=15.0, check_clearance=False)
    assert s.order == [1] and s.rejected == {0: Reason.NEAR_WALL, 2: Reason.OUTSIDE_BIN}
    assert select([near, middle], bin_polygon_mm=SQUARE, check_clearance=False).rejected == {}
    assert select([near], wall_margin_mm=15.0, check_clearance=False).order == [0]  # no polygon: no wall


def test_reach_is_measured_from_the_robot_base_when_the_calibration_is_known() -> None:
    """Robot base at board (0, 0), 200 mm below the table: a pick at (400, 0, 20) is 439 mm away, at (0, 480, 20)
    513 mm; a UR3 reaches 500."""
    robot = RobotTransform(R=((1, 0, 0), (0, -1, 0), (0, 0, -1)), t=(0.0, 0.0, -200.0))
    to_base = partial(base_point_mm, robot)
    np.testing.assert_allclose(to_base((400.0, 0.0, 20.0)), (400.0, 0.0, -180.0))
    within, beyond = cand(0, 400, 0, 20), cand(1, 0, 480, 20)
    s = select([within, beyond], to_base=to_base, reach_mm=500.0, check_clearance=False)
    assert s.order == [0] and s.rejected == {1: Reason.OUT_OF_REACH}
    assert select([within, beyond], reach_mm=500.0, check_clearance=False).rejected == {}  # no calibration
    assert select([within, beyond], to_base=to_base, check_clearance=False).rejected == {}  # reach_mm 0: off


def test_steeply_tilted_parts_are_left_out() -> None:
    flat, steep, down = cand(0, 200, 200, 20, tilt=5.0), cand(1, 300, 300, 30, tilt=25.0), cand(2, 350, 250, 30,
                                                                                                tilt=-25.0)
    s = select([flat, steep, down], max_tilt_deg=20.0, check_clearance=False)
    assert s.order == [0] and s.rejected == {1: Reason.TOO_STEEP, 2: Reason.TOO_STEEP}
    assert select([flat, steep, down], check_clearance=False).rejected == {}  # default 90°: none


def test_an_object_gets_the_first_rule_it_fails() -> None:
    """Low score, near the wall and tilted: the reason is the score, the first rule checked."""
    part = cand(0, 275, 105, 20, score=0.3, tilt=40.0)
    rules = {"bin_polygon_mm": SQUARE, "wall_margin_mm": 10.0, "max_tilt_deg": 20.0}
    assert select([part], **rules).rejected == {0: Reason.SCORE}
    assert select([cand(0, 275, 105, 20, tilt=40.0)], **rules).rejected == {0: Reason.NEAR_WALL}
    assert select([cand(0, 275, 275, 20, tilt=40.0)], **rules).rejected == {0: Reason.TOO_STEEP}


def test_reason_codes_are_the_published_contract() -> None:
    """The codes go out on Modbus (not_pickable_reason): they never change."""
    assert {r.label: int(r) for r in Reason} == {
        "score": 1, "depth": 2, "outside_bin": 3, "near_wall": 4, "out_of_reach": 5, "too_steep": 6,
        "avoid_list": 7, "clearance": 8, "same_part": 9}


def test_summary_counts_and_names_the_most_common_reason() -> None:
    assert summarize([]) == (0, 0)
    assert summarize([Reason.CLEARANCE, Reason.SCORE, Reason.CLEARANCE]) == (3, 8)
    assert summarize([Reason.CLEARANCE, Reason.NEAR_WALL]) == (2, 4)  # a tie: the lowest code
