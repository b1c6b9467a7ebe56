"""The DRBox-v2 training loss: focal loss with hard-negative mining for confidence, smooth-L1 for the boxes.

Labels per prior: ``c > 0`` positive of class c, ``0`` negative, ``-1`` ignored (matched to a difficult object).
Hard negatives are the negatives with the lowest background probability, ``neg_ratio`` × positives per image.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

FOCAL_GAMMA = 2.5


def multibox_loss(loc_pred: torch.Tensor, conf_pred: torch.Tensor, loc_target: torch.Tensor, labels: torch.Tensor,
                  *, neg_ratio: float = 3.0, gamma: float = FOCAL_GAMMA) -> tuple[torch.Tensor, torch.Tensor]:
    """(confidence loss, location loss), both normalised by the number of positives in the batch."""
    pos = labels > 0
    num_pos = pos.sum(dim=1, keepdim=True)
    log_p = F.log_softmax(conf_pred, dim=-1)
    with torch.no_grad():
        # rank negatives by how confidently they are *not* background
        background = log_p[..., 0].clone()
        background[labels != 0] = float("inf")
        order = background.argsort(dim=1)
        rank = order.argsort(dim=1)
        num_neg = torch.clamp(neg_ratio * num_pos, min=neg_ratio).long()
        neg = (rank < num_neg) & (labels == 0)
    chosen = pos | neg
    target = labels.clamp(min=0)[chosen]
    lp = log_p[chosen].gather(1, target[:, None]).squeeze(1)
    focal = -((1.0 - lp.exp()) ** gamma) * lp
    n = torch.clamp(num_pos.sum(), min=1).float()
    conf_loss = focal.sum() / n
    loc_loss = F.smooth_l1_loss(loc_pred[pos], loc_target[pos], reduction="sum") / n
    return conf_loss, loc_loss
