"""Greedy non-maximum suppression of rotated boxes ``[cx, cy, length, width, angle_deg]`` (FORMATS.md §1),
optionally with box voting."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from daemon.geometry.iou import iou_exceeds_each, may_overlap
from daemon.geometry.rbox import _as_boxes


def rotated_nms(boxes: ArrayLike, scores: ArrayLike, iou_threshold: float, *, max_output: int | None = None,
                class_ids: ArrayLike | None = None) -> np.ndarray:
    """Indices of the boxes kept by greedy NMS, best first, so that duplicate detections of one object collapse.

    Boxes are visited in descending score (equal scores: lower index first); each kept box suppresses the
    remaining ones of its class (all boxes are one class when ``class_ids`` is None) whose polygon IoU with it
    exceeds ``iou_threshold``: one vectorised ``iou_exceeds_each`` call per kept box, against only the surviving
    candidates whose circumscribed circles meet its own, so clusters of duplicates vanish after a single call.
    ``max_output`` caps the number kept over all classes (the highest scores win).
    """
    return _greedy(boxes, scores, iou_threshold, None, max_output, class_ids)[0]


def nms_with_voting(boxes: ArrayLike, scores: ArrayLike, iou_threshold: float, vote_iou: float, *,
                    max_output: int | None = None, class_ids: ArrayLike | None = None, min_vote_score: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``rotated_nms`` indices, and each kept box replaced by the score-weighted mean of its duplicates.

    Box voting (Gidaris & Komodakis, 2015): the neighbouring priors that fire on one object regress it with
    independent errors, so their mean locates it better than the single best box. A kept box averages itself
    and every candidate of its class whose IoU with it exceeds ``vote_iou`` (decided in the same call as the
    suppression); angles are averaged as doubled angles, so 179° and 1° give 0°. A box scoring above
    ``min_vote_score`` is voted on only by candidates scoring above it too (a detector keeps the scores above
    its threshold), so its sure boxes do not depend on how low the threshold goes; the others by all.
    """
    keep, members = _greedy(boxes, scores, iou_threshold, vote_iou, max_output, class_ids)
    b, s = _as_boxes(boxes), np.asarray(scores, dtype=np.float64)
    members = [m[s[m] > min_vote_score] if s[m[0]] > min_vote_score else m for m in members]
    voted = np.zeros((len(keep), 5))
    for n, m in enumerate(members):
        w = s[m] / s[m].sum()
        doubled = np.deg2rad(2.0 * b[m, 4])
        voted[n, :4] = w @ b[m, :4]
        voted[n, 4] = np.degrees(np.arctan2(w @ np.sin(doubled), w @ np.cos(doubled))) / 2.0 % 180.0
    return keep, voted


def _greedy(boxes: ArrayLike, scores: ArrayLike, iou_threshold: float, vote_iou: float | None,
            max_output: int | None, class_ids: ArrayLike | None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Kept indices (original order numbers) and, with ``vote_iou``, each kept box's voting members."""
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
    thresholds = (iou_threshold,) if vote_iou is None else (iou_threshold, vote_iou)
    order = np.argsort(-s, kind="stable")
    b, cls = b[order], cls[order]
    alive = np.ones(len(b), dtype=bool)
    voting = vote_iou is not None
    index = np.arange(len(b))
    kept: list[int] = []
    members: list[np.ndarray] = []
    for i in range(len(b)):
        if len(kept) >= limit:
            break
        if not alive[i]:
            continue
        kept.append(i)
        # the survivors it may suppress; when voting, every other candidate of its class may vote
        close = (cls == cls[i]) & may_overlap(b[i], b)
        close[i] = False
        if not voting:
            close &= alive & (index > i)
        near = np.flatnonzero(close)
        survivor = (near > i) & alive[near]
        above = iou_exceeds_each(np.broadcast_to(b[i], (len(near), 5)), b[near], thresholds,
                                 [survivor, None] if voting else None)
        alive[near[above[0] & survivor]] = False
        if voting:
            members.append(order[np.concatenate(([i], near[above[1]]))])
    return order[np.asarray(kept, dtype=np.int64)].astype(np.int64), members
