"""The training loss: focal confidence with hard negatives, and the quality target that makes a score say how
well its box fits."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.detect.encoding import VARIANCES, decode, encode
from daemon.geometry.iou import ariou180

torch = pytest.importorskip("torch", reason="the train extra (PyTorch) is not installed")

from tools.train.loss import box_quality, multibox_loss  # noqa: E402

PRIORS = np.array([[50, 50, 76, 18, 0], [60, 52, 76, 18, 20], [150, 150, 76, 18, 40], [220, 80, 106, 25, 60]],
                  float)
PEN = np.array([54.0, 49.0, 80.0, 17.0, 6.0])


def _targets() -> tuple[torch.Tensor, torch.Tensor]:
    """Offsets of PEN to every prior, and labels: the first two priors positive, the others background."""
    loc = torch.from_numpy(encode(np.broadcast_to(PEN, (len(PRIORS), 5)), PRIORS)[None].astype(np.float32))
    return loc, torch.tensor([[1, 1, 0, 0]])


def test_box_quality_is_the_ariou_of_each_positive_predicted_box() -> None:
    loc_t, labels = _targets()
    pred = loc_t.clone()
    pred[0, 1] += torch.tensor([0.8, -1.5, 0.3, 0.0, 2.0])  # the second positive's box off in x, y, size and angle
    quality = box_quality(pred, loc_t, labels, PRIORS, VARIANCES)
    assert quality.shape == (2,)
    assert quality[0] == pytest.approx(1.0, abs=1e-6)  # the first is exact
    off = decode(pred[0, 1].numpy(), PRIORS[1], VARIANCES)
    assert quality[1] == pytest.approx(float(ariou180(off, PEN)), abs=1e-6)
    assert 0.3 < quality[1] < 0.9


def test_a_quality_of_one_is_the_plain_focal_loss() -> None:
    loc_t, labels = _targets()
    conf = torch.randn(1, len(PRIORS), 2, generator=torch.Generator().manual_seed(3))
    plain = multibox_loss(loc_t, conf, loc_t, labels)
    soft = multibox_loss(loc_t, conf, loc_t, labels, quality=torch.ones(2))
    assert soft[0].item() == pytest.approx(plain[0].item(), rel=1e-6)
    assert soft[1].item() == pytest.approx(plain[1].item(), rel=1e-6)


def test_a_positive_scored_at_its_quality_costs_nothing_and_others_are_pulled_to_it() -> None:
    loc_t, labels = _targets()
    quality = torch.tensor([0.9, 0.6])
    # both positives at exactly their quality, the negatives sure background: no confidence loss at all
    margin = torch.logit(torch.tensor([0.9, 0.6, 1e-6, 1e-6]))
    conf = torch.stack([torch.zeros(4), margin], dim=-1)[None]
    assert multibox_loss(loc_t, conf, loc_t, labels, quality=quality)[0].item() == pytest.approx(0.0, abs=1e-4)
    # scores moved off their quality: a few gradient steps bring each back to it, from above and from below
    logits = torch.stack([torch.zeros(4), torch.logit(torch.tensor([0.5, 0.95, 1e-6, 1e-6]))], dim=-1)[None]
    logits.requires_grad_(True)
    opt = torch.optim.SGD([logits], lr=5.0)
    for _ in range(300):
        opt.zero_grad()
        multibox_loss(loc_t, logits, loc_t, labels, quality=quality)[0].backward()
        opt.step()
    score = torch.softmax(logits.detach(), dim=-1)[0, :2, 1]
    np.testing.assert_allclose(score.numpy(), quality.numpy(), atol=0.02)
