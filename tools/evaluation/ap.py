"""PASCAL VOC 11-point AP of rotated boxes with one-to-one greedy matching, as FORMATS.md §3 defines it.

Rules (the contract; outside tools compare against these numbers):

- Within a frame and a class, detections are taken in descending score order; each takes the *still
  unmatched* ground truth of highest overlap, and matches when that overlap is ``>= threshold``. Ground
  truth already taken by a higher-scored detection is not a candidate at all: a detection whose best box
  is taken falls back to the next unmatched one, and is a false positive when none reaches the threshold
  (so a duplicate of an object is a false positive, also when the object is difficult — the devkit's
  "ignore everything near a difficult object" is not what FORMATS.md says).
- A detection matched to a difficult ground truth is neither a true nor a false positive; difficult
  ground truth is not counted in recall.
- All detections of a class are then ranked by score over the whole data set (stable sort: ties keep the
  frame order, then the detection order) to build the precision/recall curve, and the AP is the mean over
  r in {0, 0.1, ..., 1} of the highest precision at recall >= r (0 where recall never reaches r).
- Several classes: the AP is computed per class and averaged over the classes that have at least one
  non-difficult ground-truth object (recall is undefined for the others, so their detections do not enter
  the mean); with no such class at all the AP is 0.0. The shipped model has one class.

Overlaps are injected (``OverlapFn``: boxes (N, 5), (M, 5) → (N, M)); the defaults are ArIoU180 and exact
polygon IoU from ``daemon.geometry.iou``, imported on first use.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

OverlapFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""Overlap of every box of ``a`` (N, 5) with every box of ``b`` (M, 5), as an (N, M) array."""

RECALL_LEVELS = np.arange(11) / 10.0
"""0, 0.1, ..., 1 as correctly rounded quotients, so a recall k/n equal to i/10 is never just below its level."""


def ariou180(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """ArIoU180 matrix of rboxes (the paper's Table 2 overlap), from ``daemon.geometry.iou`` imported lazily."""
    from daemon.geometry.iou import ariou180_matrix

    return ariou180_matrix(a, b)


def polygon_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact polygon IoU matrix of rboxes (DOTA task-1 overlap), from ``daemon.geometry.iou`` imported lazily."""
    from daemon.geometry.iou import rbox_iou_matrix

    return rbox_iou_matrix(a, b)


def _rows(value: object, dtype: type, width: int | None, name: str) -> np.ndarray:
    """``value`` as an (n,) array (``width`` None) or (n, width) array; any empty input gives n = 0."""
    tail = () if width is None else (width,)
    a = np.asarray(value, dtype=dtype)
    if a.size == 0:
        return a.reshape((0, *tail))
    if a.shape[1:] != tail or a.ndim != 1 + len(tail):
        raise ValueError(f"{name}: expected shape (n,{'' if width is None else f' {width}'}), got {a.shape}")
    return a


_FIELDS: tuple[tuple[str, type, int | None, str], ...] = (
    ("det_boxes", np.float64, 5, "det"), ("det_scores", np.float64, None, "det"),
    ("det_classes", np.int64, None, "det"), ("det_position_mm", np.float64, 3, "det"),
    ("det_yaw_deg", np.float64, None, "det"), ("gt_boxes", np.float64, 5, "gt"),
    ("gt_difficult", np.bool_, None, "gt"), ("gt_classes", np.int64, None, "gt"),
    ("gt_position_mm", np.float64, 3, "gt"), ("gt_yaw_deg", np.float64, None, "gt"),
    ("det_tilt_deg", np.float64, None, "det"), ("gt_tilt_deg", np.float64, None, "gt"),
)
"""EvalFrame fields: name, dtype, row width (None: scalars), and whose count of rows they must have."""


@dataclass(frozen=True)
class EvalFrame:
    """One frame's detections and ground truth as per-frame arrays (N detections, M objects).

    Arrays are converted and shape-checked on construction; empty lists are fine (a frame whose markers
    could not be resolved is passed with no detections, so its objects count as missed). Class ids default
    to 0. The pose arrays are needed only by the pose statistics of ``report.evaluate``.
    """

    det_boxes: np.ndarray
    """(N, 5) rboxes ``[cx, cy, length, width, angle_deg]`` in ROI pixels."""
    det_scores: np.ndarray
    """(N,) confidence."""
    gt_boxes: np.ndarray
    """(M, 5) rboxes."""
    gt_difficult: np.ndarray | None = None
    """(M,) bool, FORMATS.md 'difficult' (``visible_fraction < 0.5``); default all False."""
    det_classes: np.ndarray | None = None
    """(N,) int class ids; default all 0."""
    gt_classes: np.ndarray | None = None
    """(M,) int class ids; default all 0."""
    det_position_mm: np.ndarray | None = None
    """(N, 3) predicted ``position_mm`` [x, y, h]."""
    det_yaw_deg: np.ndarray | None = None
    """(N,) predicted yaw."""
    gt_position_mm: np.ndarray | None = None
    """(M, 3) true ``position_mm``."""
    gt_yaw_deg: np.ndarray | None = None
    """(M,) true yaw."""
    det_tilt_deg: np.ndarray | None = None
    """(N,) predicted tilt (FORMATS.md §2's convention, along the predicted yaw)."""
    gt_tilt_deg: np.ndarray | None = None
    """(M,) true tilt, NaN for an object labelled without one (None: no object has one)."""

    def __post_init__(self) -> None:
        """Coerce every field to a checked NumPy array so that matching never meets a ragged input."""
        rows = {"det": len(_rows(self.det_scores, np.float64, None, "det_scores")),
                "gt": len(_rows(self.gt_boxes, np.float64, 5, "gt_boxes"))}
        defaults = {"gt_difficult": np.zeros(rows["gt"], bool), "det_classes": np.zeros(rows["det"], np.int64),
                    "gt_classes": np.zeros(rows["gt"], np.int64)}
        for name, dtype, width, owner in _FIELDS:
            value = getattr(self, name)
            if value is None:
                value = defaults.get(name)
            if value is None:
                continue
            a = _rows(value, dtype, width, name)
            if len(a) != rows[owner]:
                raise ValueError(f"{name}: {len(a)} rows, expected {rows[owner]} (one per {owner} box)")
            object.__setattr__(self, name, a)

    def of_class(self, class_id: int) -> EvalFrame:
        """The frame's detections and ground truth of one class only (the other fields kept row for row): AP and
        pose errors over it are that class's, as matching never crosses classes."""
        keep = {"det": self.det_classes == class_id, "gt": self.gt_classes == class_id}
        values = {name: None if getattr(self, name) is None else getattr(self, name)[keep[owner]]
                  for name, _, _, owner in _FIELDS}
        return EvalFrame(**values)


@dataclass(frozen=True)
class FrameMatch:
    """Outcome of matching one frame's detections (in their original order)."""

    gt_index: np.ndarray
    """(N,) index of the matched ground truth, -1 when unmatched."""
    tp: np.ndarray
    """(N,) bool, matched to non-difficult ground truth."""
    fp: np.ndarray
    """(N,) bool, unmatched; detections that are neither tp nor fp matched difficult ground truth."""


@dataclass(frozen=True)
class PRCurve:
    """Precision/recall after each counted detection in descending score order (for plotting)."""

    recall: np.ndarray
    precision: np.ndarray


@dataclass(frozen=True)
class ClassAP:
    """AP of one class with the curve it came from."""

    ap: float
    positives: int
    """Non-difficult ground-truth objects of the class."""
    curve: PRCurve


@dataclass(frozen=True)
class APResult:
    """Mean AP over classes, the per-class results and every frame's matches (e.g. for pose errors)."""

    ap: float
    per_class: dict[int, ClassAP]
    matches: list[FrameMatch]


def match_frame(det_boxes: np.ndarray, det_scores: np.ndarray, gt_boxes: np.ndarray, gt_difficult: np.ndarray,
                overlap_matrix: OverlapFn, threshold: float) -> FrameMatch:
    """Greedy one-to-one matching of one frame and class by score, against the still-unmatched ground truth."""
    n, m = len(det_scores), len(gt_boxes)
    gt_index = np.full(n, -1, dtype=np.int64)
    if n and m:
        overlaps = np.asarray(overlap_matrix(det_boxes, gt_boxes), dtype=np.float64)
        if overlaps.shape != (n, m):
            raise ValueError(f"overlap function returned shape {overlaps.shape}, expected {(n, m)}")
        taken = np.zeros(m, dtype=bool)
        for i in np.argsort(-np.asarray(det_scores), kind="stable"):
            candidates = np.where(taken, -np.inf, overlaps[i])
            j = int(np.argmax(candidates))
            if candidates[j] >= threshold:
                gt_index[i], taken[j] = j, True
    matched = gt_index >= 0
    difficult = np.zeros(n, dtype=bool)
    difficult[matched] = np.asarray(gt_difficult, dtype=bool)[gt_index[matched]]
    return FrameMatch(gt_index, matched & ~difficult, ~matched)


def match_by_class(frame: EvalFrame, threshold: float, overlap: OverlapFn) -> FrameMatch:
    """``match_frame`` applied to each class of the frame separately; indices refer to the whole frame."""
    n = len(frame.det_scores)
    gt_index, tp, fp = np.full(n, -1, dtype=np.int64), np.zeros(n, bool), np.zeros(n, bool)
    for c in np.unique(frame.det_classes):
        d, g = np.flatnonzero(frame.det_classes == c), np.flatnonzero(frame.gt_classes == c)
        m = match_frame(frame.det_boxes[d], frame.det_scores[d], frame.gt_boxes[g], frame.gt_difficult[g],
                        overlap, threshold)
        hit = m.gt_index >= 0
        gt_index[d[hit]] = g[m.gt_index[hit]]
        tp[d], fp[d] = m.tp, m.fp
    return FrameMatch(gt_index, tp, fp)


def _concat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
    """Concatenation of per-frame arrays that also works for an empty frame list."""
    return np.concatenate(parts) if parts else np.zeros(0, dtype)


def voc_ap11(recall: np.ndarray, precision: np.ndarray) -> float:
    """PASCAL VOC 11-point interpolated AP: mean over r in {0, 0.1, ..., 1} of max precision at recall >= r."""
    r, p = np.asarray(recall, dtype=np.float64), np.asarray(precision, dtype=np.float64)
    reached = r[None, :] >= RECALL_LEVELS[:, None]
    return float(np.max(np.where(reached, p[None, :], 0.0), axis=1, initial=0.0).mean())


def voc_ap_all_point(recall: np.ndarray, precision: np.ndarray) -> float:
    """PASCAL VOC 2010+ all-point AP: the area under the precision envelope (at each recall, the highest precision
    at that recall or beyond). Unlike :func:`voc_ap11`, a part never found costs only its share of recall."""
    r = np.concatenate([[0.0], np.asarray(recall, dtype=np.float64)])
    p = np.concatenate([[0.0], np.asarray(precision, dtype=np.float64)])
    envelope = np.maximum.accumulate(p[::-1])[::-1]
    return float(np.sum(np.diff(r) * envelope[1:]))


def average_precision(frames: Sequence[EvalFrame], threshold: float, overlap: OverlapFn = ariou180) -> APResult:
    """VOC 11-point AP over all frames at one overlap threshold, averaged over classes (module docstring)."""
    matches = [match_by_class(f, threshold, overlap) for f in frames]
    scores = _concat([f.det_scores for f in frames], np.float64)
    classes = _concat([f.det_classes for f in frames], np.int64)
    tp, fp = _concat([m.tp for m in matches], np.bool_), _concat([m.fp for m in matches], np.bool_)
    positives = _concat([f.gt_classes[~f.gt_difficult] for f in frames], np.int64)
    per_class: dict[int, ClassAP] = {}
    for c, npos in zip(*np.unique(positives, return_counts=True), strict=True):
        counted = np.flatnonzero((classes == c) & (tp | fp))
        ranked = counted[np.argsort(-scores[counted], kind="stable")]
        ctp, cfp = np.cumsum(tp[ranked]), np.cumsum(fp[ranked])
        curve = PRCurve(recall=ctp / npos, precision=ctp / np.maximum(ctp + cfp, 1))
        per_class[int(c)] = ClassAP(voc_ap11(curve.recall, curve.precision), int(npos), curve)
    ap = float(np.mean([r.ap for r in per_class.values()])) if per_class else 0.0
    return APResult(ap, per_class, matches)


def all_point_ap(result: APResult) -> float:
    """The all-point AP (:func:`voc_ap_all_point`) of the curves behind an :class:`APResult`, averaged over its
    classes as its 11-point AP is."""
    per_class = [voc_ap_all_point(c.curve.recall, c.curve.precision) for c in result.per_class.values()]
    return float(np.mean(per_class)) if per_class else 0.0
