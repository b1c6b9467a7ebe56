"""The DRBox-v2 training loss: focal loss with hard-negative mining for confidence, smooth-L1 for the boxes.

Labels per prior: ``c > 0`` positive of class c, ``0`` negative, ``-1`` ignored (matched to a difficult object).
Hard negatives are the negatives with the lowest background probability, ``neg_ratio`` × positives per image.
With a quality target per positive (:func:`box_quality`), a positive's class probability learns that soft
target instead of 1 (quality focal loss, Li et al. 2020), so a box's score also says how well it fits.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from daemon.detect.encoding import decode
from daemon.geometry.iou import ariou180

FOCAL_GAMMA = 2.5


def box_quality(loc_pred: torch.Tensor, loc_target: torch.Tensor, labels: torch.Tensor, priors: np.ndarray,
                variances: Sequence[float]) -> torch.Tensor:
    """ArIoU180 of each positive prior's predicted box with its ground truth, in ``labels > 0`` order (no grad).

    Both boxes are decoded from their offsets to the same prior, so the ground truth needs no other record.
    """
    pos = labels > 0
    prior_index = pos.nonzero()[:, 1].numpy()
    p = priors[prior_index]
    pred = decode(loc_pred[pos].detach().numpy(), p, variances)
    gt = decode(loc_target[pos].numpy(), p, variances)
    return torch.from_numpy(ariou180(pred, gt)).to(loc_pred.dtype)


def multibox_loss(loc_pred: torch.Tensor, conf_pred: torch.Tensor, loc_target: torch.Tensor, labels: torch.Tensor,
                  *, neg_ratio: float = 3.0, gamma: float = FOCAL_GAMMA, quality: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """(confidence loss, location loss), both normalised by the number of positives in the batch.

    ``quality`` (one value in 0..1 per positive, in ``labels > 0`` order): each positive's class probability
    p is trained towards it, ``−|q − p|^γ · (q·log p + (1 − q)·log p_background)``; without it, towards 1.
    """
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
    if quality is not None:
        soft = pos[chosen]
        q = torch.zeros_like(lp)
        q[soft] = quality
        lp_bg = log_p[chosen][:, 0]
        focal = torch.where(soft, -((q - lp.exp()).abs() ** gamma) * (q * lp + (1.0 - q) * lp_bg), focal)
    n = torch.clamp(num_pos.sum(), min=1).float()
    conf_loss = focal.sum() / n
    loc_loss = F.smooth_l1_loss(loc_pred[pos], loc_target[pos], reduction="sum") / n
    return conf_loss, loc_loss
