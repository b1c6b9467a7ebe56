"""Greedy non-maximum suppression of rotated boxes ``[cx, cy, length, width, angle_deg]`` (FORMATS.md §1)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from daemon.geometry.iou import iou_exceeds, may_overlap
from daemon.geometry.rbox import _as_boxes


def rotated_nms(boxes: ArrayLike, scores: ArrayLike, iou_threshold: float, *, max_output: int | None = None,
                class_ids: ArrayLike | None = None) -> np.ndarray:
    """Indices of the boxes kept by greedy NMS, best first, so that duplicate detections of one object collapse.

    Boxes are visited in descending score (equal scores: lower index first); each kept box suppresses the
    remaining ones of its class (all boxes are one class when ``class_ids`` is None) whose polygon IoU with it
    exceeds ``iou_threshold``: one vectorised ``iou_exceeds`` call per kept box, against only the surviving
    candidates whose circumscribed circles meet its own, so clusters of duplicates vanish after a single call.
    ``max_output`` caps the number kept over all classes (the highest scores win).
    """
    b = _as_boxes(boxes)
    if b.ndim != 2:
        raise ValueError(f"boxes must have shape (N, 5), got {b.shape}")
    s = np.asarray(scores, dtype=np.float64)
    cls = np.zeros(len(b), dtype=np.int64) if class_ids is None else np.asarray(class_ids)
    if s.shape != (len(b),) or cls.shape != (len(b),):
        raise ValueError(f"scores {s.shape} and class_ids {cls.shape} must have shape ({len(b)},)")
    if max_output is not None and max_output < 0:
        raise ValueError(f"max_output must be >= 0, got {max_output}")
    limit = len(b) if max_output is None else max_output
    order = np.argsort(-s, kind="stable")
    b, cls = b[order], cls[order]
    alive = np.ones(len(b), dtype=bool)
    kept: list[int] = []
    for i in range(len(b)):
        if len(kept) >= limit:
            break
        if not alive[i]:
            continue
        kept.append(i)
        rest = np.flatnonzero(alive[i + 1:]) + i + 1
        near = rest[(cls[rest] == cls[i]) & may_overlap(b[i], b[rest])]
        if len(near):
            alive[near[iou_exceeds(b[i], b[near], iou_threshold)]] = False
    return order[np.asarray(kept, dtype=np.int64)].astype(np.int64)


def vote_boxes(boxes: ArrayLike, scores: ArrayLike, keep: ArrayLike, iou_threshold: float, *,
               class_ids: ArrayLike | None = None) -> np.ndarray:
    """The kept boxes ``(K, 5)``, each replaced by the score-weighted mean of the candidates overlapping it.

    Box voting (Gidaris & Komodakis, 2015): the neighbouring priors that fire on one object regress it with
    independent errors, so their mean locates it better than the single best box. A kept box averages the
    candidates of its class whose IoU with it exceeds ``iou_threshold`` (itself included); angles are averaged
    as doubled angles, so 179° and 1° give 0°.
    """
    b = _as_boxes(boxes)
    s = np.asarray(scores, dtype=np.float64)
    cls = np.zeros(len(b), dtype=np.int64) if class_ids is None else np.asarray(class_ids)
    k = np.asarray(keep, dtype=np.int64)
    rows, cols = np.nonzero((cls[k, None] == cls[None]) & may_overlap(b[k, None], b[None]))
    hit = iou_exceeds(b[k[rows]], b[cols], iou_threshold) | (cols == k[rows])  # one call for all kept boxes
    rows, cols = rows[hit], cols[hit]
    weight = np.zeros((len(k), len(b)))
    weight[rows, cols] = s[cols]
    weight /= weight.sum(axis=1, keepdims=True)
    doubled = np.deg2rad(2.0 * b[:, 4])
    angle = np.degrees(np.arctan2(weight @ np.sin(doubled), weight @ np.cos(doubled))) / 2.0 % 180.0
    return np.column_stack([weight @ b[:, :4], angle])
