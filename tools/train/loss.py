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

from daemon.detect.encoding import VARIANCES, decode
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


def gaussian_kld_loss(pred: torch.Tensor, target: torch.Tensor, prior_sizes: torch.Tensor,
                      variances: Sequence[float]) -> torch.Tensor:
    """Per box ``1 − 1 / (1 + ln(1 + √KL(N_target ‖ N_pred)))`` of two offset sets ``(N, 5)`` to the same priors
    (sizes ``(N, 2)``: length, width), each box as the 2-D Gaussian of its outline (Yang et al., *Learning
    High-Precision Bounding Box for Rotated Object Detection via Kullback-Leibler Divergence*, 2021).

    Unlike smooth-L1 on the offsets, it weighs a box's errors by its shape: across a long part more than along
    it, and its angle by the aspect ratio. Both boxes are taken in their prior's frame (along, across), so the
    prior's own position and angle drop out; the angle offset is not clipped, so the gradient never stops.
    """
    v = torch.as_tensor(variances, dtype=pred.dtype)

    def gaussian(t: torch.Tensor) -> tuple[torch.Tensor, ...]:
        t = t * v
        angle = torch.atan(t[:, 4])
        c, s = torch.cos(angle), torch.sin(angle)
        centre = torch.stack([t[:, 0] * prior_sizes[:, 0], t[:, 1] * prior_sizes[:, 1]], dim=1)
        axis, normal = torch.stack([c, -s], dim=1), torch.stack([s, c], dim=1)  # the box's axes in (along, across)
        log_size = torch.log(prior_sizes) + t[:, 2:4]
        return centre, axis, normal, log_size

    mu_p, e_p, f_p, log_p = gaussian(pred)
    mu_t, e_t, f_t, log_t = gaussian(target)
    half_p = torch.exp(log_p) / 2  # the predicted Gaussian's standard deviations along its axes

    def in_pred_metric(x: torch.Tensor) -> torch.Tensor:
        """x^T Σ_pred^-1 x per row."""
        return ((x * e_p).sum(1) / half_p[:, 0]) ** 2 + ((x * f_p).sum(1) / half_p[:, 1]) ** 2

    half_t = torch.exp(log_t) / 2
    trace = half_t[:, 0] ** 2 * in_pred_metric(e_t) + half_t[:, 1] ** 2 * in_pred_metric(f_t)
    kl = 0.5 * (trace + in_pred_metric(mu_p - mu_t) - 2.0) + (log_p - log_t).sum(1)
    return 1.0 - 1.0 / (1.0 + torch.log1p(torch.sqrt(kl.clamp(min=1e-7))))


def multibox_loss(loc_pred: torch.Tensor, conf_pred: torch.Tensor, loc_target: torch.Tensor, labels: torch.Tensor,
                  *, neg_ratio: float = 3.0, gamma: float = FOCAL_GAMMA, quality: torch.Tensor | None = None,
                  kld_weight: float = 0.0, prior_sizes: torch.Tensor | None = None,
                  variances: Sequence[float] = VARIANCES) -> tuple[torch.Tensor, torch.Tensor]:
    """(confidence loss, location loss), both normalised by the number of positives in the batch.

    ``quality`` (one value in 0..1 per positive, in ``labels > 0`` order): each positive's class probability
    p is trained towards it, ``−|q − p|^γ · (q·log p + (1 − q)·log p_background)``; without it, towards 1.
    ``kld_weight`` > 0 adds that many times :func:`gaussian_kld_loss` to the location loss (``prior_sizes``
    (P, 2): each prior's length and width).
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
    if kld_weight > 0:
        if prior_sizes is None:
            raise ValueError("the KLD location loss needs the priors' sizes")
        sizes = prior_sizes[pos.nonzero()[:, 1]]
        loc_loss = loc_loss + kld_weight * gaussian_kld_loss(loc_pred[pos], loc_target[pos], sizes, variances).sum() / n
    return conf_loss, loc_loss
