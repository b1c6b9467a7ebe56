"""Which of two boxes on one part the depth confirms: a sure box whose depth shows neither of its part's ends
trades places with a less sure box over the same part whose depth shows one (pure function).

The network sometimes keeps two boxes on a partly hidden part: a sure one turned a few degrees or 10–20 px off
along it, and a less sure one on it. The pose of the first finds no end of the part in the depth (its strip
runs beside the part or past the wrong places), that of the second finds one or both. Trading places keeps the
scores where they were, so which part is found at which score does not change; only the box and pose that the
sure score stands for do (third validation set: matches more than 15 mm off 8 → 6).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from daemon.geometry.iou import rbox_iou_matrix
from daemon.pose import Pose

SAME_PART_IOU = 0.3
"""Boxes overlapping at least this much (rotated IoU) may be one part's."""
SAME_PART_ANGLE_DEG = 12.0
"""... if their angles differ by at most this."""
MIN_SCORE = 0.2
"""A box less sure than this never takes a surer one's place."""


def depth_anchored_order(boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, poses: Sequence[Pose],
                         part_thickness_mm: float) -> np.ndarray:
    """Index of the box (and pose) that each detection's slot takes, its score staying: ``order[a] = b`` where
    the sure box ``a``, measured in the depth but with no end of its part seen, trades with the surest box
    ``b`` of its class at most as sure (score ≥ ``MIN_SCORE``) that overlaps it (``SAME_PART_IOU``,
    ``SAME_PART_ANGLE_DEG``), lies at its height (within half a part thickness) and whose depth shows at least
    one end of its part."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    scores, class_ids = np.asarray(scores), np.asarray(class_ids)
    order = np.arange(len(boxes))
    if len(boxes) < 2:
        return order
    iou = rbox_iou_matrix(boxes, boxes)
    turn = np.abs((boxes[:, None, 4] - boxes[None, :, 4] + 90.0) % 180.0 - 90.0)
    height = np.array([p.position_mm[2] for p in poses])
    anchored = np.array([p.ends_seen > 0 for p in poses], bool)
    unplaced = np.array([not p.low_confidence and p.ends_seen == 0 for p in poses], bool)
    settled = np.zeros(len(boxes), bool)
    by_score = np.argsort(-scores, kind="stable")
    for a in by_score:
        if settled[a] or not unplaced[a]:
            continue
        same = (~settled & anchored & (class_ids == class_ids[a]) & (scores <= scores[a]) & (scores >= MIN_SCORE)
                & (iou[a] >= SAME_PART_IOU) & (turn[a] <= SAME_PART_ANGLE_DEG)
                & (np.abs(height - height[a]) <= part_thickness_mm / 2))
        same[a] = False
        candidates = [b for b in by_score if same[b]]
        if candidates:
            b = candidates[0]
            order[a], order[b] = b, a
            settled[[a, b]] = True
    return order
