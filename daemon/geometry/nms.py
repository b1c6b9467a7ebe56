"""Greedy non-maximum suppression of rotated boxes ``[cx, cy, length, width, angle_deg]`` (FORMATS.md §1),
optionally with box voting and a looser overlap for the boxes a detector is unsure of."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from daemon.geometry.iou import iou_exceeds_each, may_overlap
from daemon.geometry.rbox import _as_boxes


def rotated_nms(boxes: ArrayLike, scores: ArrayLike, iou_threshold: float, *, max_output: int | None = None,
                class_ids: ArrayLike | None = None, sure_score: float = 0.0, unsure_iou: float | None = None
                ) -> np.ndarray:
    """Indices of the boxes kept by greedy NMS, best first, so that duplicate detections of one object collapse.

    Boxes are visited in descending score (equal scores: lower index first); each kept box suppresses the
    remaining ones of its class (all boxes are one class when ``class_ids`` is None) whose polygon IoU with it
    exceeds ``iou_threshold``: one vectorised ``iou_exceeds_each`` call per kept box, against only the surviving
    candidates whose circumscribed circles meet its own, so clusters of duplicates vanish after a single call.
    ``max_output`` caps the number kept over all classes (the highest scores win). With ``unsure_iou``, a box
    scoring at most ``sure_score`` is suppressed only by an IoU above ``unsure_iou`` instead: the scores decide
    which rule applies, so a detector cut at any threshold keeps exactly the boxes above it of the uncut one.
    """
    return _greedy(boxes, scores, iou_threshold, None, max_output, class_ids, sure_score, unsure_iou)[0]


def nms_with_voting(boxes: ArrayLike, scores: ArrayLike, iou_threshold: float, vote_iou: float, *,
                    max_output: int | None = None, class_ids: ArrayLike | None = None, sure_score: float = 0.0,
                    unsure_iou: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``rotated_nms`` indices, and each kept box replaced by the score-weighted mean of its duplicates.

    Box voting (Gidaris & Komodakis, 2015): the neighbouring priors that fire on one object regress it with
    independent errors, so their mean locates it better than the single best box. A kept box averages itself
    and every candidate of its class whose IoU with it exceeds ``vote_iou`` (decided in the same call as the
    suppression); angles are averaged as doubled angles, so 179° and 1° give 0°. A box scoring above
    ``sure_score`` is voted on only by candidates scoring above it too (a detector keeps the scores above
    its threshold), so its sure boxes do not depend on how low the threshold goes; the others by all.
    ``unsure_iou`` as in :func:`rotated_nms`.
    """
    keep, members = _greedy(boxes, scores, iou_threshold, vote_iou, max_output, class_ids, sure_score, unsure_iou)
    b, s = _as_boxes(boxes), np.asarray(scores, dtype=np.float64)
    members = [m[s[m] > sure_score] if s[m[0]] > sure_score else m for m in members]
    voted = np.zeros((len(keep), 5))
    for n, m in enumerate(members):
        w = s[m] / s[m].sum()
        doubled = np.deg2rad(2.0 * b[m, 4])
        voted[n, :4] = w @ b[m, :4]
        voted[n, 4] = np.degrees(np.arctan2(w @ np.sin(doubled), w @ np.cos(doubled))) / 2.0 % 180.0
    return keep, voted


def _greedy(boxes: ArrayLike, scores: ArrayLike, iou_threshold: float, vote_iou: float | None,
            max_output: int | None, class_ids: ArrayLike | None, sure_score: float = 0.0,
            unsure_iou: float | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Kept indices (original order numbers) and, with ``vote_iou``, each kept box's voting members; boxes
    scoring at most ``sure_score`` are suppressed above ``unsure_iou`` (None: ``iou_threshold``) instead."""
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
    unsure = s[order] <= sure_score
    thresholds: tuple[float, ...] = (iou_threshold,) if vote_iou is None else (iou_threshold, vote_iou)
    looser = False  # a looser threshold for the unsure boxes (the daemon's are all sure)
    if unsure_iou is not None and unsure_iou != iou_threshold and unsure.any():
        looser = True
        thresholds += (unsure_iou,)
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
        # one call decides all: the strict rule for the sure survivors, voting for all, the looser for the rest
        strict = survivor & ~unsure[near] if looser else survivor
        wanted: list[np.ndarray | None] = [strict] + [None] * voting + [survivor & unsure[near]] * looser
        above = iou_exceeds_each(np.broadcast_to(b[i], (len(near), 5)), b[near], thresholds, wanted)
        suppressed = above[0] & strict
        if looser:
            suppressed |= above[-1] & wanted[-1]
        alive[near[suppressed]] = False
        if voting:
            members.append(order[np.concatenate(([i], near[above[1]]))])
    return order[np.asarray(kept, dtype=np.int64)].astype(np.int64), members
