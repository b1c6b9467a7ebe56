"""The depth over one detected box: the valid depth pixels of its strip along the axis, the inner quad whose
depth measures the part, and which other boxes cover each of those pixels.

Where boxes overlap, the depth belongs to the upper part; :meth:`DepthPatch.select` leaves the pixels of the
boxes lying higher out of a part's depth, so that a pen in a pile keeps its own surface.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from daemon.geometry.raster import fill_quad, mask_pixels, quad_mask, quad_window


@dataclass(frozen=True)
class DepthPatch:
    """The depth over one object's axis strip: its valid pixels, which of them lie in the inner quad whose depth
    measures the object, and, per other quad, which of them it covers."""

    px: np.ndarray
    """Pixels (N, 2) with valid depth."""
    depth_mm: np.ndarray
    """Their depths (N,)."""
    covered: np.ndarray
    """(M, P) bool: other quad m covers the object's pixel p (all P pixels, valid or not; False outside the inner
    quad, where coverage is not needed)."""
    valid: np.ndarray
    """(P,) bool: pixel p has depth (the N above, in order)."""
    inner: np.ndarray
    """(P,) bool: pixel p lies in the inner quad."""

    def select(self, exclude: Sequence[int], min_pixels: int) -> tuple[np.ndarray, float]:
        """Which valid inner pixels (mask over ``px``) lie outside the ``exclude``-th other quads, and the valid
        share of the region used.

        Where leaving all of them out would leave fewer than ``min_pixels`` with depth (a pen buried in a pile),
        they are left out one by one in the order given, as long as enough depth remains.
        """
        region = self.inner
        if len(exclude):
            exclusive = self.inner & ~self.covered[list(exclude)].any(axis=0)
            if np.count_nonzero(exclusive & self.valid) >= min_pixels:
                region = exclusive
            else:
                for m in exclude:
                    fewer = region & ~self.covered[m]
                    if np.count_nonzero(fewer & self.valid) < min_pixels:
                        break
                    region = fewer
        share = float(np.count_nonzero(region & self.valid)) / max(1, int(np.count_nonzero(region)))
        return region[self.valid], share


def depth_patch(depth_mm: np.ndarray, quad_px: np.ndarray, others_px: Sequence[np.ndarray], inner_px: np.ndarray
                ) -> DepthPatch:
    """The depth pixels inside ``quad_px``, which of them lie inside ``inner_px`` (a quad within it), and their
    coverage by each of ``others_px`` (image quads)."""
    window = quad_window(quad_px, depth_mm.shape)
    xs = ys = np.zeros(0, np.int32)
    if window is not None:
        x0, y0, x1, y1 = window
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        fill_quad(mask, quad_px, (x0, y0), 1)
        fill_quad(mask, inner_px, (x0, y0), 2)
        xs, ys = mask_pixels(mask)
    if not len(xs):  # off the image or empty
        none = np.zeros(0, bool)
        return DepthPatch(np.zeros((0, 2)), np.zeros(0), np.zeros((len(others_px), 0), bool), none, none)
    values = depth_mm[y0:y1, x0:x1][ys, xs]
    inner = mask[ys, xs] == 2
    # coverage matters only where the depth is used: over the inner pixels, each other quad drawn in their bounds
    covered = np.zeros((len(others_px), len(ys)), bool)
    at = np.flatnonzero(inner)
    if len(others_px) and len(at):
        iy, ix = ys[at], xs[at]
        ibox = (int(ix.min()) + x0, int(iy.min()) + y0, int(ix.max()) + 1 + x0, int(iy.max()) + 1 + y0)
        iy, ix = iy - (ibox[1] - y0), ix - (ibox[0] - x0)
        quads = np.asarray(others_px, dtype=np.float64).reshape(-1, 4, 2)
        lo, hi = quads.min(axis=1), quads.max(axis=1)
        meets = (hi[:, 0] >= ibox[0]) & (lo[:, 0] < ibox[2]) & (hi[:, 1] >= ibox[1]) & (lo[:, 1] < ibox[3])
        for m in np.flatnonzero(meets):
            covered[m, at] = quad_mask(quads[m], ibox)[iy, ix]
    valid = values > 0
    px = np.empty((np.count_nonzero(valid), 2))
    px[:, 0], px[:, 1] = xs[valid] + x0, ys[valid] + y0
    return DepthPatch(px, values[valid].astype(np.float64), covered, valid, inner)
