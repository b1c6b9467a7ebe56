"""Evaluation core: greedy one-to-one matching, VOC 11-point AP, pose errors, the §3 JSON and the PR plot.

Overlaps are mostly injected: shapely (an independent polygon IoU), or a fixed matrix where a matching rule
needs a particular overlap pattern; one test checks the defaults from ``daemon.geometry.iou`` against them.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon

import tools.evaluation.report as report_mod
from daemon.geometry.rbox import rbox_to_corners
from tools.evaluation.ap import (
    EvalFrame,
    ariou180,
    average_precision,
    match_frame,
    polygon_iou,
    voc_ap11,
    voc_ap_all_point,
)
from tools.evaluation.pose_errors import orientation_error_deg, pose_block, tilt_error_deg
from tools.evaluation.report import build_report, evaluate, hard_cases, plot_pr_curves, pr_curves, write_report


def shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Polygon IoU matrix of rboxes with shapely, the reference overlap of these tests."""
    pa = [Polygon(c) for c in rbox_to_corners(a)]
    pb = [Polygon(c) for c in rbox_to_corners(b)]
    return np.array([[p.intersection(q).area / p.union(q).area for q in pb] for p in pa]).reshape(len(pa), len(pb))


def fixed(matrix: list[list[float]]):
    """An overlap function that ignores the boxes and returns ``matrix`` (to pin down a matching rule)."""
    return lambda a, b: np.asarray(matrix, dtype=np.float64)


def box(cx: float, cy: float = 50.0, length: float = 40.0, width: float = 10.0, angle: float = 0.0) -> list[float]:
    return [cx, cy, length, width, angle]


FAR = box(250.0, 250.0)
"""A box overlapping none of the ground truth below: always a false positive."""
GT4 = [box(50.0), box(100.0), box(150.0), box(200.0)]


def frame(dets: list[list[float]], scores: list[float], gts: list[list[float]], difficult: list[bool] | None = None,
          **kw: object) -> EvalFrame:
    return EvalFrame(np.array(dets).reshape(-1, 5), np.array(scores), np.array(gts).reshape(-1, 5),
                     None if difficult is None else np.array(difficult), **kw)


# --- 11-point AP -------------------------------------------------------------------------------------------


def test_voc_ap11_hand_worked_example() -> None:
    """5 detections, 4 ground-truth objects, outcomes by descending score: TP, FP, TP, FP, TP.

    | rank | outcome | TP | FP | precision | recall |
    |------|---------|----|----|-----------|--------|
    | 1    | TP      | 1  | 0  | 1/1 = 1.0 | 0.25   |
    | 2    | FP      | 1  | 1  | 1/2 = 0.5 | 0.25   |
    | 3    | TP      | 2  | 1  | 2/3       | 0.50   |
    | 4    | FP      | 2  | 2  | 2/4 = 0.5 | 0.50   |
    | 5    | TP      | 3  | 2  | 3/5 = 0.6 | 0.75   |

    Max precision at recall >= r: r = 0, 0.1, 0.2 → 1.0 (rank 1); r = 0.3, 0.4, 0.5 → 2/3 (rank 3);
    r = 0.6, 0.7 → 0.6 (rank 5); r = 0.8, 0.9, 1.0 → 0 (never reached).
    AP = (3·1 + 3·2/3 + 2·0.6 + 3·0) / 11 = 6.2 / 11 ≈ 0.5636.
    The detections: rank 1 on object 0, rank 2 far from everything, rank 3 on object 1, rank 4 a duplicate of
    object 0 (already taken → FP), rank 5 on object 2; object 3 is never found.
    """
    expected = 6.2 / 11
    recall, precision = [0.25, 0.25, 0.5, 0.5, 0.75], [1.0, 0.5, 2 / 3, 0.5, 0.6]
    assert voc_ap11(np.array(recall), np.array(precision)) == pytest.approx(expected)

    dets = [GT4[0], FAR, GT4[1], GT4[0], GT4[2]]
    scores = [0.9, 0.8, 0.7, 0.6, 0.5]
    order = [4, 2, 0, 3, 1]  # the input order must not matter: matching and ranking go by score
    result = average_precision([frame([dets[i] for i in order], [scores[i] for i in order], GT4)], 0.5, shapely_iou)
    assert result.ap == pytest.approx(expected)
    curve = result.per_class[0].curve
    np.testing.assert_allclose(curve.recall, recall)
    np.testing.assert_allclose(curve.precision, precision)
    np.testing.assert_array_equal(result.matches[0].gt_index, [2, 1, 0, -1, -1])


def test_voc_ap11_levels_are_exact() -> None:
    """A recall of exactly 0.3 (3/10) reaches the 0.3 level (np.arange(0, 1.1, 0.1) gives 0.30000000000000004)."""
    assert voc_ap11(np.array([0.3]), np.array([1.0])) == pytest.approx(4 / 11)
    assert voc_ap11(np.array([]), np.array([])) == 0.0


def _devkit_all_point_ap(recall: list[float], precision: list[float]) -> float:
    """The VOC 2010+ devkit's ``voc_ap`` (use_07_metric=False), loop for loop, as the reference."""
    mrec, mpre = [0.0, *recall, 1.0], [0.0, *precision, 0.0]
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    return sum((mrec[i] - mrec[i - 1]) * mpre[i] for i in range(1, len(mrec)) if mrec[i] != mrec[i - 1])


def test_all_point_ap_matches_the_devkit_and_charges_a_never_found_part_only_its_recall() -> None:
    """The hand-worked example above: envelope 1.0 to recall 0.25, 2/3 to 0.5, 0.6 to 0.75 → 0.25 · (1 + 2/3 +
    0.6) = 0.5667. And 1900 parts found at precision 1 but one: 11-point AP 10/11, all-point 1899/1900."""
    recall, precision = [0.25, 0.25, 0.5, 0.5, 0.75], [1.0, 0.5, 2 / 3, 0.5, 0.6]
    assert voc_ap_all_point(np.array(recall), np.array(precision)) == pytest.approx(0.25 * (1 + 2 / 3 + 0.6))
    rng = np.random.default_rng(3)
    for _ in range(20):
        hits = rng.random(40) < 0.7
        r = list(np.cumsum(hits) / 35.0)
        p = list(np.cumsum(hits) / np.arange(1, 41))
        assert voc_ap_all_point(np.array(r), np.array(p)) == pytest.approx(_devkit_all_point_ap(r, p))
    r = np.arange(1, 1900) / 1900
    assert voc_ap11(r, np.ones_like(r)) == pytest.approx(10 / 11)
    assert voc_ap_all_point(r, np.ones_like(r)) == pytest.approx(1899 / 1900)


def test_perfect_detections_give_ap_1() -> None:
    frames = [frame(GT4, [0.9, 0.8, 0.7, 0.6], GT4), frame([box(60.0)], [0.3], [box(60.0)])]
    assert average_precision(frames, 0.9, shapely_iou).ap == pytest.approx(1.0)


def test_no_detections_give_ap_0() -> None:
    result = average_precision([frame([], [], GT4)], 0.5, shapely_iou)
    assert result.ap == 0.0
    assert result.per_class[0].positives == 4
    assert len(result.per_class[0].curve.recall) == 0


def test_unresolved_frame_counts_its_objects_as_missed() -> None:
    """A frame whose markers were not found is passed with no detections: its objects lower the recall."""
    found = frame(GT4[:2], [0.9, 0.8], GT4[:2])
    unresolved = frame([], [], GT4[2:])
    result = average_precision([found, unresolved], 0.5, shapely_iou)
    assert result.per_class[0].curve.recall.max() == pytest.approx(0.5)
    assert result.ap == pytest.approx(6 / 11)  # precision 1 at r = 0 ... 0.5, nothing beyond


def test_all_false_positives_give_ap_0() -> None:
    result = average_precision([frame([FAR, box(250.0, 150.0)], [0.9, 0.8], GT4)], 0.1, shapely_iou)
    assert result.ap == 0.0
    np.testing.assert_array_equal(result.matches[0].fp, [True, True])


def test_no_ground_truth_at_all_gives_ap_0() -> None:
    assert average_precision([frame([FAR], [0.9], [])], 0.5, shapely_iou).ap == 0.0
    assert average_precision([], 0.5, shapely_iou).ap == 0.0


def test_recall_below_1_caps_ap_at_10_of_11() -> None:
    """20 objects, 19 found with precision 1: recall tops at 0.95 < 1, so the r = 1 level scores 0 → AP = 10/11."""
    gts = [box(15.0 * i, 50.0, 12.0, 6.0) for i in range(20)]
    result = average_precision([frame(gts[:19], list(np.linspace(0.99, 0.5, 19)), gts)], 0.5, shapely_iou)
    assert result.per_class[0].curve.recall.max() == pytest.approx(0.95)
    assert result.ap == pytest.approx(10 / 11)
    assert result.ap == pytest.approx(0.909, abs=5e-4)


# --- matching rules ---------------------------------------------------------------------------------------


def test_duplicate_detection_is_one_tp_one_fp() -> None:
    m = match_frame(np.array([GT4[0], GT4[0]]), np.array([0.6, 0.9]), np.array([GT4[0]]), np.array([False]),
                    shapely_iou, 0.5)
    np.testing.assert_array_equal(m.tp, [False, True])  # the higher score takes the object
    np.testing.assert_array_equal(m.fp, [True, False])
    result = average_precision([frame([GT4[0], GT4[0]], [0.6, 0.9], [GT4[0]])], 0.5, shapely_iou)
    np.testing.assert_allclose(result.per_class[0].curve.precision, [1.0, 0.5])


def test_detection_matched_to_difficult_object_is_ignored() -> None:
    f = frame([GT4[0], GT4[1]], [0.9, 0.8], GT4[:2], difficult=[True, False])
    m = match_frame(f.det_boxes, f.det_scores, f.gt_boxes, f.gt_difficult, shapely_iou, 0.5)
    np.testing.assert_array_equal(m.gt_index, [0, 1])
    np.testing.assert_array_equal(m.tp, [False, True])
    np.testing.assert_array_equal(m.fp, [False, False])  # neither TP nor FP
    result = average_precision([f], 0.5, shapely_iou)
    assert result.ap == pytest.approx(1.0)
    assert len(result.per_class[0].curve.recall) == 1  # the ignored detection is not a point of the curve


def test_difficult_object_is_not_counted_in_recall() -> None:
    """One normal object found, one difficult object missed: recall is 1/1, not 1/2."""
    result = average_precision([frame([GT4[0]], [0.9], GT4[:2], difficult=[False, True])], 0.5, shapely_iou)
    assert result.per_class[0].positives == 1
    assert result.ap == pytest.approx(1.0)


def test_taken_best_object_falls_back_to_next_unmatched() -> None:
    """Detection 1 overlaps object 0 best (0.8) but detection 0 took it: it takes object 1 (0.6 >= 0.5)."""
    overlaps = [[0.9, 0.1], [0.8, 0.6]]
    m = match_frame(np.zeros((2, 5)), np.array([0.9, 0.8]), np.zeros((2, 5)), np.zeros(2, bool), fixed(overlaps), 0.5)
    np.testing.assert_array_equal(m.gt_index, [0, 1])
    np.testing.assert_array_equal(m.tp, [True, True])
    m = match_frame(np.zeros((2, 5)), np.array([0.9, 0.8]), np.zeros((2, 5)), np.zeros(2, bool), fixed(overlaps), 0.7)
    np.testing.assert_array_equal(m.gt_index, [0, -1])  # the other object is below the threshold → FP
    np.testing.assert_array_equal(m.fp, [False, True])


def test_overlap_equal_to_threshold_matches() -> None:
    m = match_frame(np.zeros((1, 5)), np.array([0.9]), np.zeros((1, 5)), np.zeros(1, bool), fixed([[0.5]]), 0.5)
    assert m.tp[0]


def test_classes_match_separately_and_ap_is_their_mean() -> None:
    """Both detections lie on object 0 (class 0); the class-1 one must not take it, and misses object 1 (class 1).

    Class 0 scores AP 1, class 1 AP 0 → mean 0.5.
    """
    f = EvalFrame(np.array([GT4[0], GT4[0]]), np.array([0.9, 0.8]), np.array(GT4[:2]),
                  det_classes=np.array([0, 1]), gt_classes=np.array([0, 1]))
    result = average_precision([f], 0.5, shapely_iou)
    np.testing.assert_array_equal(result.matches[0].gt_index, [0, -1])
    assert result.per_class[0].ap == pytest.approx(1.0)
    assert result.per_class[1].ap == 0.0
    assert result.ap == pytest.approx(0.5)


def test_default_overlaps_come_from_daemon_geometry() -> None:
    """The defaults are daemon.geometry.iou's; for boxes of equal angle ArIoU180 equals plain polygon IoU."""
    a = np.array([box(50.0), box(60.0, 55.0, angle=30.0)])
    b = np.array([box(58.0, 52.0), box(60.0, 50.0, 30.0, 12.0, 30.0), FAR])
    np.testing.assert_allclose(polygon_iou(a, b), shapely_iou(a, b), atol=1e-12)
    same_angle = np.array([[True, False, True], [False, True, False]])
    np.testing.assert_allclose(ariou180(a, b)[same_angle], shapely_iou(a, b)[same_angle], atol=1e-12)
    assert build_report(evaluate(pose_frames()), model="m", pose_method="metric") == build_report(
        evaluate(pose_frames(), shapely_iou, shapely_iou), model="m", pose_method="metric")


def test_eval_frame_checks_shapes() -> None:
    with pytest.raises(ValueError, match="det_boxes"):
        EvalFrame(np.zeros((2, 4)), np.zeros(2), np.zeros((0, 5)))
    with pytest.raises(ValueError, match="gt_difficult"):
        EvalFrame(np.zeros((0, 5)), [], np.zeros((2, 5)), gt_difficult=[True])
    f = EvalFrame([], [], [])
    assert f.det_boxes.shape == (0, 5) and f.gt_difficult.shape == (0,)


def test_overlap_function_of_wrong_shape_is_an_error() -> None:
    with pytest.raises(ValueError, match="overlap function"):
        match_frame(np.zeros((2, 5)), np.zeros(2), np.zeros((1, 5)), np.zeros(1, bool), fixed([[0.5, 0.5]]), 0.5)


# --- pose errors ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("a", "b", "expected"), [(0, 179, 1), (179, 0, 1), (10, 100, 90), (0, 180, 0),
                                                   (170, 10, 20), (30, 30, 0), (0, 91, 89)])
def test_orientation_error(a: float, b: float, expected: float) -> None:
    assert float(orientation_error_deg(a, b)) == pytest.approx(expected)


def test_pose_block_values() -> None:
    """Position errors 5 (3-4-5 triangle in x, y) and 2 (h only); orientation errors 1° and 80° (a swap)."""
    block = pose_block([[3.0, 4.0, 0.0], [0.0, 0.0, 12.0]], [0.0, 10.0],
                       [[0.0, 0.0, 0.0], [0.0, 0.0, 10.0]], [179.0, 90.0])
    assert block["matched"] == 2
    pe = block["position_error_mm"]
    assert (pe["mean"], pe["median"], pe["max"]) == pytest.approx((3.5, 3.5, 5.0))
    assert pe["p95"] == pytest.approx(2.0 + 0.95 * 3.0)  # linear interpolation between 2 and 5
    assert block["axis_abs_error_mm"] == pytest.approx({"x": 1.5, "y": 2.0, "h": 1.0})
    oe = block["orientation_error_deg"]
    assert (oe["mean"], oe["max"]) == pytest.approx((40.5, 80.0))
    assert block["swapped_90"] == 1


def test_swapped_90_counts_errors_above_45() -> None:
    block = pose_block(np.zeros((4, 3)), [0.0, 0.0, 0.0, 0.0], np.zeros((4, 3)), [45.0, 46.0, 90.0, 135.5])
    assert block["swapped_90"] == 2  # 45 is not above 45; 135.5 is a 44.5° error


def test_pose_block_over_no_match_has_null_statistics() -> None:
    """FORMATS.md §3: a statistic over nothing is null, never a perfect-looking 0."""
    block = pose_block([], [], [], [])
    assert block["matched"] == 0 and block["swapped_90"] == 0
    for stats in (block["position_error_mm"], block["axis_abs_error_mm"], block["orientation_error_deg"]):
        assert stats and all(v is None for v in stats.values()), stats
    text = json.dumps(block, allow_nan=False)
    assert '"mean": null' in text and json.loads(text) == block


@pytest.mark.parametrize(("pred_tilt", "pred_yaw", "true_tilt", "true_yaw", "expected"), [
    (10.0, 30.0, 12.0, 30.0, 2.0),  # same direction
    (-10.0, 179.0, 10.0, 1.0, 0.0),  # the same axis seen from its other end: rising the other way is right
    (10.0, 179.0, 10.0, 1.0, 20.0),  # ... and rising the same way is wrong by twice the tilt
    (4.0, 60.0, -3.0, 0.0, 7.0),  # 60° apart: same direction, no flip
    (4.0, 0.0, -3.0, 100.0, 1.0),  # 100° apart: opposite directions, flipped
])
def test_tilt_error_compares_along_the_truths_yaw(pred_tilt: float, pred_yaw: float, true_tilt: float,
                                                   true_yaw: float, expected: float) -> None:
    assert float(tilt_error_deg(pred_tilt, pred_yaw, true_tilt, true_yaw)) == pytest.approx(expected)


def test_pose_block_tilt_errors_over_the_truths_with_a_tilt_and_over_the_leaning_ones() -> None:
    """Errors 2 (leaning, 10° true), none (no true tilt), 1 (flat, 2° true), 0 (leaning, −8° true, the other end)."""
    block = pose_block(np.zeros((4, 3)), [0.0, 0.0, 0.0, 170.0], np.zeros((4, 3)), [0.0, 0.0, 0.0, 0.0],
                       [12.0, 5.0, 3.0, 8.0], [10.0, np.nan, 2.0, -8.0])
    assert block["tilt_error_deg"] == pytest.approx({"mean": 1.0, "p95": 1.9, "max": 2.0, "matched": 3})
    assert block["tilt_error_deg_leaning"] == pytest.approx({"mean": 1.0, "p95": 1.9, "max": 2.0, "matched": 2})
    none = pose_block([[0.0, 0.0, 0.0]], [0.0], [[0.0, 0.0, 0.0]], [0.0], [3.0], [np.nan])
    assert none["tilt_error_deg"] == {"mean": None, "p95": None, "max": None, "matched": 0}
    assert "tilt_error_deg" not in pose_block([[0.0, 0.0, 0.0]], [0.0], [[0.0, 0.0, 0.0]], [0.0])


# --- report -----------------------------------------------------------------------------------------------

FORMATS_EXAMPLE = json.loads("""
{
  "frames": 100, "objects": 734, "difficult": 12, "detections": 741,
  "ap11": {"0.1": 0.0, "0.2": 0.0, "0.3": 0.0, "0.4": 0.0, "0.5": 0.0, "0.6": 0.0, "0.7": 0.0, "0.8": 0.0, "0.9": 0.0},
  "ap11_polygon_iou50": 0.0,
  "pose": {
    "matched": 700,
    "position_error_mm": {"mean": 0.0, "median": 0.0, "p95": 0.0, "max": 0.0},
    "axis_abs_error_mm": {"x": 0.0, "y": 0.0, "h": 0.0},
    "orientation_error_deg": {"mean": 0.0, "p95": 0.0, "max": 0.0},
    "swapped_90": 0,
    "tilt_error_deg": {"mean": 0.0, "p95": 0.0, "max": 0.0, "matched": 0}
  },
  "model": "models/<file>.onnx",
  "pose_method": "metric"
}
""")
"""Literal copy of the FORMATS.md §3 example."""
UNTILTED_EXAMPLE = {**FORMATS_EXAMPLE, "pose": {k: v for k, v in FORMATS_EXAMPLE["pose"].items()
                                                if k != "tilt_error_deg"}}
"""The example for ground truth without ``tilt_deg``: ``tilt_error_deg`` is present only where it has it."""


def same_shape(a: object, b: object) -> bool:
    """Same keys at every level of nested dicts, and the same JSON kind (int / float / str) at the leaves; a
    statistic over nothing (``null``) stands where the example has a float."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_shape(a[k], b[k]) for k in a)
    return type(a) is type(b) or (a is None and type(b) is float)


def pose_frames() -> list[EvalFrame]:
    """Two frames with poses: frame 0 has a TP, a detection on a difficult object and a FP; frame 1 is unresolved."""
    gt_pos = np.array([[10.0, 20.0, 5.0], [100.0, 20.0, 5.0]])
    f0 = EvalFrame(np.array([GT4[0], GT4[1], FAR]), np.array([0.9, 0.8, 0.7]), np.array(GT4[:2]),
                   gt_difficult=np.array([False, True]),
                   det_position_mm=gt_pos[[0, 1, 0]] + [[3.0, 4.0, 1.0], [50.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                   det_yaw_deg=np.array([179.0, 90.0, 0.0]), gt_position_mm=gt_pos, gt_yaw_deg=np.array([1.0, 0.0]))
    f1 = EvalFrame(np.zeros((0, 5)), np.zeros(0), np.array(GT4[2:]), gt_position_mm=np.zeros((2, 3)),
                   gt_yaw_deg=np.zeros(2))
    return [f0, f1]


def test_report_has_exactly_the_formats_keys() -> None:
    report = build_report(evaluate(pose_frames(), shapely_iou, shapely_iou), model="models/x.onnx",
                          pose_method="metric")
    assert same_shape(report, UNTILTED_EXAMPLE)
    assert (report["frames"], report["objects"], report["difficult"], report["detections"]) == (2, 4, 1, 3)
    # 3 positives, one TP then one FP (the difficult detection is ignored): precision 1 up to recall 1/3
    assert report["ap11"]["0.5"] == pytest.approx(4 / 11)
    assert report["ap11_polygon_iou50"] == pytest.approx(4 / 11)
    pose = report["pose"]
    assert pose["matched"] == 1  # only the true positive; the difficult match does not enter the pose errors
    assert pose["position_error_mm"]["max"] == pytest.approx(np.sqrt(26.0))
    assert pose["axis_abs_error_mm"] == pytest.approx({"x": 3.0, "y": 4.0, "h": 1.0})
    assert pose["orientation_error_deg"]["mean"] == pytest.approx(2.0)


def test_report_with_true_tilts_has_the_formats_tilt_error() -> None:
    """Frame 0's true positive leans 10° and is predicted at 7°, from its other end (yaw 179° against 1°: −7°);
    the report is the §3 example's shape, with the optional leaning statistic beside it."""
    f0, f1 = pose_frames()
    tilted = [dataclasses.replace(f0, det_tilt_deg=np.array([-7.0, 0.0, 0.0]), gt_tilt_deg=np.array([10.0, 0.0])),
              dataclasses.replace(f1, gt_tilt_deg=np.array([np.nan, 3.0]))]
    report = build_report(evaluate(tilted, shapely_iou, shapely_iou), model="m", pose_method="metric")
    leaning = report["pose"].pop("tilt_error_deg_leaning")
    assert same_shape(report, FORMATS_EXAMPLE)
    assert report["pose"]["tilt_error_deg"] == pytest.approx({"mean": 3.0, "p95": 3.0, "max": 3.0, "matched": 1})
    assert leaning == report["pose"]["tilt_error_deg"]


def test_objects_never_found_leave_out_the_difficult_and_count_unresolved_frames() -> None:
    """Frame 0: one object found, one difficult; frame 1 unresolved (two objects): two never found, at any
    threshold the one true positive clears."""
    evaluation = evaluate(pose_frames(), shapely_iou, shapely_iou)
    assert evaluation.never_found[0.5] == 2 and evaluation.never_found[0.9] == 2


def test_hard_cases_are_the_objects_never_found_and_the_worst_matches() -> None:
    """Frame 0: its one true positive (5.10 mm off; the difficult object is no hard case); frame 1 unresolved."""
    frames = pose_frames()
    missed, worst = hard_cases(frames, evaluate(frames, shapely_iou, shapely_iou), worst=5)
    assert [(c.frame, c.object) for c in missed] == [(1, 0), (1, 1)]
    assert all(np.isnan(c.position_error_mm) for c in missed)
    assert [(c.frame, c.object, c.score) for c in worst] == [(0, 0, 0.9)]
    assert worst[0].position_error_mm == pytest.approx(np.sqrt(26.0))
    assert hard_cases(frames, evaluate(frames, shapely_iou, shapely_iou), worst=0)[1] == []


def test_report_without_any_match_keeps_the_shape() -> None:
    report = build_report(evaluate([frame([], [], GT4)], shapely_iou, shapely_iou), model="m", pose_method="paper")
    assert same_shape(report, UNTILTED_EXAMPLE)
    assert report["pose"]["matched"] == 0 and report["pose"]["position_error_mm"]["max"] is None


def test_evaluate_needs_poses_of_matched_frames() -> None:
    with pytest.raises(ValueError, match="frame 0"):
        evaluate([frame(GT4, [0.9, 0.8, 0.7, 0.6], GT4)], shapely_iou, shapely_iou)


def test_write_report_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real = report_mod.write_json_atomic
    monkeypatch.setattr(report_mod, "write_json_atomic", lambda p, obj: (calls.append(p), real(p, obj)))
    report = build_report(evaluate(pose_frames(), shapely_iou, shapely_iou), model="m", pose_method="metric")
    out = tmp_path / "eval.json"
    out.write_text("old")
    write_report(out, report)
    assert calls == [out]
    assert json.loads(out.read_text()) == report
    assert [p.name for p in tmp_path.iterdir()] == ["eval.json"]  # no temporary file left behind


def test_pr_plot_is_written(tmp_path: Path) -> None:
    ev = evaluate(pose_frames(), shapely_iou, shapely_iou)
    curves = pr_curves(ev)
    assert len(curves) == 3 and all(label.startswith("ArIoU180 >= ") for label in curves)
    out = tmp_path / "pr.png"
    plot_pr_curves(curves, out)
    img = cv2.imread(str(out))
    assert img.shape == (600, 800, 3)
    assert (img != 255).any(axis=2).mean() > 0.01  # axes, text and curves were drawn


def test_picks_are_measured_against_the_nearest_labelled_part() -> None:
    """A pick between two parts counts as far off from both; the first pick of each frame is the robot's."""
    from daemon.picking import PickRules
    from tools.evaluation.picks import frame_picks, picks_block

    parts, yaws = [[100.0, 100.0, 20.0], [200.0, 100.0, 20.0]], [0.0, 90.0]
    on_second = frame_picks([[203.0, 104.0, 20.0], [100.0, 100.0, 20.0]], [80.0, 175.0], parts, yaws)
    assert on_second.position_error_mm == pytest.approx([5.0, 0.0])
    assert on_second.orientation_error_deg == pytest.approx([10.0, 5.0])
    between = frame_picks([[150.0, 100.0, 20.0]], [0.0], parts, yaws)  # 50 mm from either
    nothing_labelled = frame_picks([[1.0, 2.0, 3.0]], [0.0], np.zeros((0, 3)), np.zeros(0))
    no_pick = frame_picks(np.zeros((0, 3)), np.zeros(0), parts, yaws)
    block = picks_block([on_second, between, nothing_labelled, no_pick], PickRules(min_score=0.7))
    assert block["rules"]["min_score"] == 0.7 and block["frames"] == 4 and block["frames_with_pick"] == 3
    assert block["first"]["position_error_mm"] == pytest.approx({"mean": 27.5, "median": 27.5, "max": 50.0})
    assert block["first"]["over_15_mm"] == 2  # the pick between the parts, the pick of nothing
    assert block["all"]["picks"] == 4 and block["all"]["over_15_mm"] == 2
    assert block["all"]["position_error_mm"]["mean"] == pytest.approx(55.0 / 3)
    json.dumps(block, allow_nan=False)  # no infinity reaches the JSON


def test_picks_statistics_over_no_pick_are_null() -> None:
    """No frame offers a pick, or the only picks lie in frames without labelled parts: the errors are null (not
    0.0 mm, which would read as perfect), the counts 0 or what they are."""
    from daemon.picking import PickRules
    from tools.evaluation.picks import frame_picks, picks_block

    no_pick = frame_picks(np.zeros((0, 3)), np.zeros(0), [[100.0, 100.0, 20.0]], [0.0])
    nothing_labelled = frame_picks([[1.0, 2.0, 3.0]], [0.0], np.zeros((0, 3)), np.zeros(0))
    for frames, offering, picks in (([no_pick, no_pick], 0, 0), ([], 0, 0), ([no_pick, nothing_labelled], 1, 1)):
        block = picks_block(frames, PickRules())
        assert (block["frames_with_pick"], block["all"]["picks"]) == (offering, picks)
        for part in ("first", "all"):
            assert block[part]["position_error_mm"] == {"mean": None, "median": None, "max": None}
            assert block[part]["orientation_error_deg"] == {"mean": None, "max": None}
            assert block[part]["over_15_mm"] == (picks if part == "all" else offering)
        assert '"mean": null' in json.dumps(block, allow_nan=False)
