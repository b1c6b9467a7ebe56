"""DRBox-v2 box encoding: regression targets of matched ground truth relative to priors, and the exact inverse.

Derivation. Pixels are x right, y down; an rbox angle ``a`` is counter-clockwise *on screen* (FORMATS.md §1),
so a prior's long axis is ``u = (cos a, −sin a)`` and its short axis ``v = (sin a, cos a)`` (``u`` turned 90°
clockwise on screen, as in :func:`daemon.geometry.rbox.rbox_to_corners`). The DRBox-v2 formulas

    tx = (dx·cos a + dy·sin a) / pw,   ty = (dx·sin a − dy·cos a) / ph

are the components of the centre offset ``d`` along and across the prior when ``dy`` points *up* — the frame
in which an on-screen counter-clockwise angle is the ordinary mathematical one. With ``dy_up = −dy`` they read
``tx = d·u / pw`` and ``ty = d·v / ph`` in pixel offsets, which is what we compute. Hence ``pw`` is the prior's
*length* (its side along ``a``: the .rbox ``L`` column, the reference's "width") and ``ph`` its width, and
``gw``, ``gh`` are the GT's length and width: ``tw = ln(gl/pl)``, ``th = ln(gwidth/pwidth)``. (The reference
code applies the formulas to y-down pixel offsets, i.e. projects on the mirrored axis ``(cos a, sin a)``,
which is the prior's axis only at 0° and 90°; for its square priors that only turns the offset frame, and the
round trip holds either way.)

Normalised coordinates. The reference divides positions and sizes by the image side before encoding; every
target is a ratio of lengths (offset over prior side, side over side) or an angle, so for the square ROI the
targets are the same in normalised units and in ROI pixels. Boxes here are in ROI pixels and no image size
is needed. (Normalising x and y by different sides would distort the angles; the ROI is square.)

Angle. ``Δθ = θ_gt − a`` wrapped to (−90°, 90°] (a box is the same at θ and θ + 180°), ``ta = tan Δθ``; decoding
takes ``atan(clip(ta, −1, 1))``, so it saturates at ±45° from the prior (ArIoU180 >= 0.5 allows |Δθ| up to 60°
for a near-perfect IoU; at an angle step <= 30° the forced best prior is within 15°). All five targets are
divided by the variances. For |Δθ| <= 45° ``decode(encode(gt, p), p)`` returns ``normalize_rbox(gt)`` up to
rounding (a square GT may come back with length and width swapped and the angle turned 90°: the same box).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from daemon.geometry.rbox import normalize_rbox

VARIANCES = (0.1, 0.1, 0.2, 0.2, 0.1)
"""DRBox-v2's target scales for (tx, ty, tw, th, ta)."""


def encode(matched_gt: ArrayLike, priors: ArrayLike, variances: ArrayLike = VARIANCES) -> np.ndarray:
    """Regression targets ``(..., 5)`` of ground-truth rboxes relative to their priors (shapes broadcast)."""
    g = normalize_rbox(matched_gt)
    p = np.asarray(priors, dtype=np.float64)
    a = np.deg2rad(p[..., 4])
    cos, sin = np.cos(a), np.sin(a)
    dx, dy = g[..., 0] - p[..., 0], g[..., 1] - p[..., 1]
    dtheta = 90.0 - np.mod(90.0 - (g[..., 4] - p[..., 4]), 180.0)  # wrapped to (-90, 90]
    targets = np.stack([(dx * cos - dy * sin) / p[..., 2], (dx * sin + dy * cos) / p[..., 3],
                        np.log(g[..., 2] / p[..., 2]), np.log(g[..., 3] / p[..., 3]),
                        np.tan(np.deg2rad(dtheta))], axis=-1)
    return targets / np.asarray(variances, dtype=np.float64)


def decode(offsets: ArrayLike, priors: ArrayLike, variances: ArrayLike = VARIANCES) -> np.ndarray:
    """Normalised rboxes ``(..., 5)`` from network offsets and priors: :func:`encode`'s inverse, ta clipped to ±1."""
    t = np.asarray(offsets, dtype=np.float64) * np.asarray(variances, dtype=np.float64)
    p = np.asarray(priors, dtype=np.float64)
    a = np.deg2rad(p[..., 4])
    cos, sin = np.cos(a), np.sin(a)
    along, across = t[..., 0] * p[..., 2], t[..., 1] * p[..., 3]
    boxes = np.stack([p[..., 0] + along * cos + across * sin, p[..., 1] - along * sin + across * cos,
                      p[..., 2] * np.exp(t[..., 2]), p[..., 3] * np.exp(t[..., 3]),
                      p[..., 4] + np.rad2deg(np.arctan(np.clip(t[..., 4], -1.0, 1.0)))], axis=-1)
    return normalize_rbox(boxes)
