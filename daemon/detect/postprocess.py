"""From raw network outputs to detections, in NumPy: score threshold first, decode the survivors, rotated NMS.

A DRBox head scores ~10⁵ priors; only the few above the threshold are decoded, so decoding costs little.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from daemon.detect.encoding import decode
from daemon.geometry.nms import nms_with_voting, rotated_nms

VOTE_IOU = 0.6
"""Box-voting overlap: a kept box becomes the score-weighted mean of the duplicates above it, whose regression
errors are independent (the centre along a part is the box's least certain parameter)."""


@dataclass(frozen=True)
class Detections:
    """Rotated boxes in ROI pixels (N, 5), scores (N,), 1-based class ids (N,) as in ``.rbox`` files."""

    boxes: np.ndarray
    scores: np.ndarray
    class_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)

    @staticmethod
    def empty() -> Detections:
        return Detections(np.zeros((0, 5)), np.zeros(0), np.zeros(0, np.int64))


def class_probabilities(logits: np.ndarray) -> np.ndarray:
    """Softmax over the class axis (last), background first."""
    z = logits - logits.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def postprocess(loc: np.ndarray, logits: np.ndarray, priors: np.ndarray, variances: Sequence[float], *,
                score_threshold: float, nms_iou: float, vote_iou: float | None = VOTE_IOU, sure_score: float = 0.0,
                nms_iou_unsure: float | None = None, max_detections: int = 100, pre_nms_top_k: int = 1000
                ) -> Detections:
    """Detections of one image from its offsets (P, 5) and class logits (P, C + 1).

    Each box kept by NMS is refined by box voting over the candidates that overlap it by more than
    ``vote_iou`` (None: the NMS winners as they are); a box scoring above ``sure_score`` only by those
    scoring above it too (:func:`nms_with_voting`). Boxes scoring at most ``sure_score`` are suppressed only
    above ``nms_iou_unsure`` (None: ``nms_iou``), so the sure boxes stay as they are.
    """
    if logits.shape[1] == 2:  # one class: the softmax of two logits is a sigmoid of their difference
        margin = logits[:, 1] - logits[:, 0]
        t = min(max(score_threshold, 1e-12), 1.0 - 1e-12)
        cand = np.flatnonzero(margin > np.log(t / (1.0 - t)))  # sigmoid(margin) > t, without exp over all priors
        cls = np.ones(len(cand), np.int64)
        cand_scores = 1.0 / (1.0 + np.exp(-margin[cand].astype(np.float64)))
    else:
        fg = class_probabilities(logits)[:, 1:]
        cls0 = fg.argmax(axis=1)
        best = fg[np.arange(len(fg)), cls0]
        cand = np.flatnonzero(best > score_threshold)
        cls = cls0[cand] + 1
        cand_scores = best[cand]
    if len(cand) == 0:
        return Detections.empty()
    if len(cand) > pre_nms_top_k:
        # in prior order, as without the cut: quantized scores tie, and NMS breaks ties by that order
        top = np.sort(np.argpartition(-cand_scores, pre_nms_top_k)[:pre_nms_top_k])
        cand, cls, cand_scores = cand[top], cls[top], cand_scores[top]
    boxes = decode(loc[cand], priors[cand], variances)
    if vote_iou is None:
        keep = rotated_nms(boxes, cand_scores, nms_iou, max_output=max_detections, class_ids=cls,
                           sure_score=sure_score, unsure_iou=nms_iou_unsure)
        return Detections(boxes[keep], cand_scores[keep], cls[keep])
    keep, voted = nms_with_voting(boxes, cand_scores, nms_iou, vote_iou, max_output=max_detections, class_ids=cls,
                                  sure_score=sure_score, unsure_iou=nms_iou_unsure)
    return Detections(voted, cand_scores[keep], cls[keep])
