"""The `binpick eval` result (FORMATS.md §3): evaluation of per-frame results, its exact JSON, and a PR plot.

``objects`` counts every ground-truth object of the evaluated frames, difficult ones included, and
``difficult`` how many of them are difficult. The ``pose`` block is computed over the detections matched
as true positives at ArIoU180 >= 0.5 (the matches of ``ap11["0.5"]``); a detection matched to a difficult
object is ignored there too, as it is in the AP.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from daemon.atomic import write_json_atomic
from tools.evaluation.ap import (
    APResult,
    EvalFrame,
    FrameMatch,
    OverlapFn,
    PRCurve,
    ariou180,
    average_precision,
    polygon_iou,
)
from tools.evaluation.pose_errors import pose_block
from tools.plots import line_plot

ARIOU_THRESHOLDS: tuple[float, ...] = tuple(round(0.1 * i, 1) for i in range(1, 10))
"""The ArIoU180 thresholds of ``ap11`` (the paper's Table 2)."""
POSE_THRESHOLD = 0.5
"""ArIoU180 threshold of the matches the pose errors are computed over."""
PLOT_THRESHOLDS: tuple[float, ...] = (0.1, 0.5, 0.7)
"""The thresholds the paper reports, drawn by ``plot_pr_curves``."""


@dataclass(frozen=True)
class Evaluation:
    """Everything the §3 JSON reports, with the full AP results (curves, matches) behind its numbers."""

    frames: int
    objects: int
    difficult: int
    detections: int
    ap11: dict[float, APResult]
    """Keyed by the ArIoU180 thresholds of ``ARIOU_THRESHOLDS``."""
    ap11_polygon_iou50: APResult
    pose: dict[str, Any]
    """The ``pose`` block of ``pose_errors.pose_block``."""
    never_found: dict[float, int]
    """Per ArIoU180 threshold, the non-difficult objects no detection matched at any score: while any is left,
    AP11 cannot exceed 10/11 (an optional field of the report, beside the §3 keys)."""


def _pose(frames: Sequence[EvalFrame], matches: Sequence[FrameMatch]) -> dict[str, Any]:
    """Pose block over the true-positive pairs of ``matches``; frames with such pairs must carry poses. The tilt
    errors are in it where some frame's truth carries a tilt; a frame without predicted tilts counts its as 0."""
    tilted = any(f.gt_tilt_deg is not None and np.isfinite(f.gt_tilt_deg).any() for f in frames)
    pairs = []
    for k, (f, m) in enumerate(zip(frames, matches, strict=True)):
        if not m.tp.any():
            continue
        poses = (f.det_position_mm, f.det_yaw_deg, f.gt_position_mm, f.gt_yaw_deg)
        if any(p is None for p in poses):
            raise ValueError(f"frame {k}: matched detections but no det/gt position_mm and yaw_deg arrays")
        g = m.gt_index[m.tp]
        det_tilt = np.zeros(len(m.tp)) if f.det_tilt_deg is None else f.det_tilt_deg
        gt_tilt = np.full(len(f.gt_boxes), np.nan) if f.gt_tilt_deg is None else f.gt_tilt_deg
        pairs.append((f.det_position_mm[m.tp], f.det_yaw_deg[m.tp], f.gt_position_mm[g], f.gt_yaw_deg[g],
                      det_tilt[m.tp], gt_tilt[g]))
    columns = [np.concatenate(c) for c in zip(*pairs, strict=True)] if pairs else [[]] * 6
    return pose_block(*columns[:4], *(columns[4:] if tilted else (None, None)))


def _unmatched(frame: EvalFrame, match: FrameMatch) -> np.ndarray:
    """Indices of the frame's non-difficult ground-truth objects that no detection of ``match`` took."""
    found = np.zeros(len(frame.gt_boxes), bool)
    found[match.gt_index[match.tp]] = True
    return np.flatnonzero(~found & ~frame.gt_difficult)


def never_found(frames: Sequence[EvalFrame], result: APResult) -> int:
    """How many non-difficult ground-truth objects of ``frames`` no detection of ``result`` matched."""
    return sum(len(_unmatched(f, m)) for f, m in zip(frames, result.matches, strict=True))


@dataclass(frozen=True)
class HardCase:
    """An object to look at when improving a model: never matched, or matched with a large position error."""

    frame: int
    """Position of its frame in the evaluated sequence."""
    object: int
    position_error_mm: float = float("nan")
    """Of its matched detection (NaN: never matched)."""
    score: float = float("nan")


def hard_cases(frames: Sequence[EvalFrame], evaluation: Evaluation, worst: int = 10
               ) -> tuple[list[HardCase], list[HardCase]]:
    """The non-difficult objects never matched at the pose threshold (ArIoU180 0.5), and the ``worst`` matched
    ones with the largest position errors, largest first (none for frames without poses)."""
    missed, matched = [], []
    for n, (f, m) in enumerate(zip(frames, evaluation.ap11[POSE_THRESHOLD].matches, strict=True)):
        missed += [HardCase(n, int(g)) for g in _unmatched(f, m)]
        if f.det_position_mm is None or f.gt_position_mm is None:
            continue
        for d in np.flatnonzero(m.tp):
            g = int(m.gt_index[d])
            error = float(np.linalg.norm(f.det_position_mm[d] - f.gt_position_mm[g]))
            matched.append(HardCase(n, g, error, float(f.det_scores[d])))
    matched.sort(key=lambda c: -c.position_error_mm)
    return missed, matched[:worst]


def evaluate(frames: Sequence[EvalFrame], ariou: OverlapFn = ariou180, iou: OverlapFn = polygon_iou) -> Evaluation:
    """AP at every ArIoU180 threshold, AP at polygon IoU 0.5 and the pose errors of a data set's frames."""
    ap11 = {t: average_precision(frames, t, ariou) for t in ARIOU_THRESHOLDS}
    return Evaluation(
        frames=len(frames),
        objects=sum(len(f.gt_boxes) for f in frames),
        difficult=sum(int(f.gt_difficult.sum()) for f in frames),
        detections=sum(len(f.det_scores) for f in frames),
        ap11=ap11,
        ap11_polygon_iou50=average_precision(frames, 0.5, iou),
        pose=_pose(frames, ap11[POSE_THRESHOLD].matches),
        never_found={t: never_found(frames, r) for t, r in ap11.items()},
    )


def build_report(evaluation: Evaluation, *, model: str, pose_method: str) -> dict[str, Any]:
    """The exact FORMATS.md §3 JSON object (plain Python types) of an evaluation."""
    return {
        "frames": evaluation.frames,
        "objects": evaluation.objects,
        "difficult": evaluation.difficult,
        "detections": evaluation.detections,
        "ap11": {f"{t:.1f}": r.ap for t, r in evaluation.ap11.items()},
        "ap11_polygon_iou50": evaluation.ap11_polygon_iou50.ap,
        "pose": evaluation.pose,
        "model": model,
        "pose_method": pose_method,
    }


def per_class(frames: Sequence[EvalFrame], names: Mapping[int, str]) -> dict[str, Evaluation]:
    """Class name → the evaluation of that class's detections and objects alone, for every class of ``names``
    (class id → name)."""
    return {name: evaluate([f.of_class(c) for f in frames]) for c, name in names.items()}


def class_block(evaluation: Evaluation) -> dict[str, Any]:
    """One class's figures in the report's ``per_class``: the §3 keys that are not about the whole run."""
    report = build_report(evaluation, model="", pose_method="")
    return {k: report[k] for k in ("objects", "difficult", "detections", "ap11", "ap11_polygon_iou50", "pose")} | {
        "never_found": {f"{t:.1f}": n for t, n in evaluation.never_found.items()}}


def write_report(path: str | os.PathLike[str], report: Mapping[str, Any]) -> None:
    """Write the report JSON atomically, so an outside tool never reads half a file."""
    write_json_atomic(path, dict(report))


def pr_curves(evaluation: Evaluation, thresholds: Sequence[float] = PLOT_THRESHOLDS) -> dict[str, PRCurve]:
    """Legend label → PR curve at the given ArIoU180 thresholds (one per class when there are several)."""
    curves = {}
    for t in thresholds:
        result = evaluation.ap11[t]
        for c, class_ap in result.per_class.items():
            suffix = f" class {c}" if len(result.per_class) > 1 else ""
            curves[f"ArIoU180 >= {t:.1f}{suffix}: AP {class_ap.ap:.3f}"] = class_ap.curve
    return curves


def plot_pr_curves(curves: Mapping[str, PRCurve], out_png: str | os.PathLike[str],
                   title: str = "Precision-recall (PASCAL VOC, one-to-one matching)") -> None:
    """Draw labelled PR curves into an 800x600 PNG (OpenCV only: the runtime has no matplotlib)."""
    line_plot({label: (c.recall, c.precision) for label, c in curves.items()}, out_png, title=title,
              xlabel="recall", ylabel="precision", xlim=(0.0, 1.0), ylim=(0.0, 1.0))
