"""The training loss: focal confidence with hard negatives, and the quality target that makes a score say how
well its box fits."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.detect.encoding import VARIANCES, decode, encode
from daemon.geometry.iou import ariou180

torch = pytest.importorskip("torch", reason="the train extra (PyTorch) is not installed")

from tools.train.loss import box_quality, gaussian_kld_loss, multibox_loss  # noqa: E402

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


def _gaussian(rbox: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and covariance of an rbox's outline in pixels (angle counter-clockwise on screen, y down)."""
    a = np.deg2rad(rbox[4])
    u, w = np.array([np.cos(a), -np.sin(a)]), np.array([np.sin(a), np.cos(a)])
    return rbox[:2], (rbox[2] / 2) ** 2 * np.outer(u, u) + (rbox[3] / 2) ** 2 * np.outer(w, w)


def test_the_kld_loss_is_the_divergence_of_the_decoded_boxes_gaussians() -> None:
    """Against KL(N_t ‖ N_p) of the boxes decoded in pixels (numpy linear algebra, not the loss's frame): the
    same value for boxes off in every way, 0 for an exact box, and more for a pixel across a pen than along it."""
    rng = np.random.default_rng(3)
    priors = np.repeat(PRIORS, 8, axis=0)
    target = encode(priors + rng.normal(0.0, [3, 3, 6, 2, 12], priors.shape), priors)
    pred = target + rng.normal(0.0, 1.0, target.shape)
    got = gaussian_kld_loss(torch.from_numpy(pred), torch.from_numpy(target), torch.from_numpy(priors[:, 2:4]),
                            VARIANCES).numpy()
    for k in range(len(priors)):
        (mp, sp), (mt, st) = _gaussian(decode(pred[k], priors[k])), _gaussian(decode(target[k], priors[k]))
        inv = np.linalg.inv(sp)
        log_det = np.log(np.linalg.det(sp) / np.linalg.det(st))
        kl = 0.5 * (np.trace(inv @ st) + (mp - mt) @ inv @ (mp - mt) - 2 + log_det)
        assert got[k] == pytest.approx(1 - 1 / (1 + np.log1p(np.sqrt(kl))), rel=1e-6, abs=1e-9)
    exact = encode(np.broadcast_to(PEN, (len(PRIORS), 5)), PRIORS)
    sizes = torch.from_numpy(PRIORS[:, 2:4])
    assert gaussian_kld_loss(torch.from_numpy(exact), torch.from_numpy(exact), sizes, VARIANCES).max() < 2e-3
    c, s = np.cos(np.deg2rad(PEN[4])), np.sin(np.deg2rad(PEN[4]))  # one pixel along / across the pen
    along, across = (encode(np.broadcast_to(PEN + np.array(d), (len(PRIORS), 5)), PRIORS)
                     for d in ([c, -s, 0, 0, 0], [s, c, 0, 0, 0]))
    off_along = gaussian_kld_loss(torch.from_numpy(along), torch.from_numpy(exact), sizes, VARIANCES)
    off_across = gaussian_kld_loss(torch.from_numpy(across), torch.from_numpy(exact), sizes, VARIANCES)
    assert torch.all(off_across > 2 * off_along)


def test_the_kld_term_pulls_a_box_onto_its_part() -> None:
    """With only the KLD term's gradient, a box 2 px off across, 3 px too long and 5° turned comes back onto the
    pen; without prior sizes the loss refuses to guess."""
    loc_t, labels = _targets()
    conf = torch.zeros(1, len(PRIORS), 2)
    sizes = torch.from_numpy(PRIORS[:, 2:4]).float()
    start = encode(np.broadcast_to(PEN + np.array([0.2, 2.0, 3.0, 0.0, 5.0]), (len(PRIORS), 5)), PRIORS)
    loc = torch.from_numpy(start[None].astype(np.float32)).requires_grad_(True)
    opt = torch.optim.Adam([loc], lr=0.02)
    for _ in range(300):
        opt.zero_grad()
        kld_only = multibox_loss(loc, conf, loc_t, labels, kld_weight=1.0, prior_sizes=sizes)[1] - \
            multibox_loss(loc, conf, loc_t, labels)[1]
        kld_only.backward()
        opt.step()
    box = decode(loc[0, 0].detach().numpy(), PRIORS[0])
    assert float(ariou180(box, PEN)) > 0.97
    with pytest.raises(ValueError, match="sizes"):
        multibox_loss(loc, conf, loc_t, labels, kld_weight=1.0)
