"""Angle refinement of detected boxes by calipers along their long edges: a part's straight edges fix its axis
more finely than the network's tan-offset regression does.

Along each long edge of a box, intensity profiles are sampled across the edge (a caliper, as in industrial
measuring tools); the strongest step in each profile is the edge there, to a sub-pixel. A straight line is fitted
to each edge's points robustly (Theil–Sen, then the points within a pixel of it), so where a neighbour covers
part of the edge, or its own edge runs through the profile, those points fall out instead of pulling the line
along, as they would pull a mean gradient direction over the box. The box turns onto the slope the inliers of
both edges share.
"""

from __future__ import annotations

import cv2
import numpy as np

SPAN = 0.48
"""The calipers cover ±this share of the box's length about its centre."""
CALIPERS = 30
"""Calipers per long edge (about every 2.6 px along a pen)."""
REACH = 0.18
"""Each profile reaches ±this share of the box's width across the box's edge line."""
SAMPLES = 11
"""Samples per profile (about every 0.7 px across a pen's edge)."""
MIN_STEP = 12.0
"""Grey levels per pixel: a weaker step is no edge (a blank or blurred stretch). Low enough for the softer edges
of a real D455 frame, whose pens a higher threshold leaves with too few edge points to be refined at all."""
INLIER_PX = 1.0
"""Edge points within this of an edge's robust line are its inliers."""
MIN_INLIERS = 6
MIN_INLIER_SPAN = 0.3
"""An edge is used if its inliers are at least this many and cover at least this share of the box's length."""
MAX_TURN_DEG = 10.0
"""A larger correction is the edge of something else: the network's angle stays."""
WEAK_SUPPORT = 22
"""Fewer edge points than this from the network's angle (of 2 × CALIPERS; a pen in the open gives about 40, a
box more than 6° off about 15) and the calipers also start from ``OTHER_STARTS_DEG`` about it."""
OTHER_STARTS_DEG = (-16.0, -8.0, 8.0, 16.0)
SWITCH_RATIO, SWITCH_MARGIN = 2.0, 10
"""Another start wins if it finds at least this many times, and this many more, edge points. The second stage
already turns boxes onto their parts, so a start turned far from the network's angle must find clearly more of the
edges to win: with a smaller ratio, a box on a pen in a pile turns onto its neighbour's edges."""

_PAIRS = np.triu_indices(CALIPERS, 1)


def refine_angles(roi: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Copy of ``boxes`` (N, 5, ROI px) with each angle turned onto its long edges where both or one are clear.

    The calipers see an edge only within ±5° of where they start. They start from the network's angle; where
    they find few edge points there (a box turned 20° off a pen lies across its edges), also from
    ``OTHER_STARTS_DEG`` about it, and a start that finds clearly more of the edges wins.
    """
    out = np.array(boxes, dtype=np.float64).reshape(-1, 5)
    if not len(out):
        return out
    gray = cv2.cvtColor(roi, cv2.COLOR_BGR2GRAY) if roi.ndim == 3 else roi
    gray = gray.astype(np.float32)
    angle, support = _caliper_angles(gray, out)
    weak = np.flatnonzero(support < WEAK_SUPPORT)
    if len(weak):
        tried = np.repeat(out[None, weak], len(OTHER_STARTS_DEG), axis=0)  # (S, W, 5)
        tried[..., 4] += np.asarray(OTHER_STARTS_DEG)[:, None]
        other, other_support = (a.reshape(tried.shape[:2]) for a in _caliper_angles(gray, tried.reshape(-1, 5)))
        best = np.argmax(other_support, axis=0)
        cols = np.arange(len(weak))
        won = other_support[best, cols] >= np.maximum(SWITCH_RATIO * support[weak], support[weak] + SWITCH_MARGIN)
        angle[weak[won]] = other[best, cols][won]
        support[weak[won]] = other_support[best, cols][won]
    ok = support > 0
    out[ok, 4] = angle[ok]
    return out


def _caliper_angles(gray: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each box's angle turned onto its edges from where it starts, and the number of edge points behind it
    (0: no edge found, or a turn larger than ``MAX_TURN_DEG``)."""
    s, t, found = edge_points(gray, boxes)
    slope, support = common_slope(s, t, found, boxes[:, 2])
    turn = np.degrees(np.arctan(slope))
    # an edge line t = c + slope·s runs along u + slope·v: the box turns by −atan(slope) (angles CCW, y down)
    return (boxes[:, 4] - turn) % 180.0, np.where(np.abs(turn) <= MAX_TURN_DEG, support, 0)


def edge_points(gray: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge points of each box's two long edges: axis positions ``s`` (N, CALIPERS) and, per edge (N, 2,
    CALIPERS), the edge's offset ``t`` across the axis (along v, px) and whether a step was found there.

    Box frame: u = (cos a, −sin a) along the box, v = (sin a, cos a) across it; edge 0 lies at t ≈ −w/2, edge 1
    at t ≈ +w/2.
    """
    a = np.deg2rad(boxes[:, 4])
    u = np.stack([np.cos(a), -np.sin(a)], axis=1)
    v = np.stack([np.sin(a), np.cos(a)], axis=1)
    s = np.linspace(-SPAN, SPAN, CALIPERS) * boxes[:, 2:3]  # (N, C)
    reach = REACH * boxes[:, 3]
    across = np.linspace(-1.0, 1.0, SAMPLES)[None, :] * reach[:, None]  # (N, D), from inside to outside
    side = np.array([-1.0, 1.0])
    t = side[None, :, None] * (boxes[:, 3, None, None] / 2 + across[:, None, :])  # (N, 2, D), offsets along v
    pts = (boxes[:, None, None, None, :2] + s[:, None, :, None, None] * u[:, None, None, None, :]
           + t[:, :, None, :, None] * v[:, None, None, None, :])  # (N, 2, C, D, 2)
    n = len(boxes)
    flat = pts.reshape(n * 2 * CALIPERS, SAMPLES, 2).astype(np.float32)
    profile = cv2.remap(gray, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    step = np.abs(np.diff(profile, axis=1))  # (P, D − 1): the step between neighbouring samples
    j = np.clip(np.argmax(step, axis=1), 1, SAMPLES - 3)
    rows = np.arange(len(step))
    y0, y1, y2 = step[rows, j - 1], step[rows, j], step[rows, j + 1]
    curve = y0 - 2.0 * y1 + y2
    peak = np.divide(0.5 * (y0 - y2), curve, out=np.zeros_like(curve), where=curve < -1e-6)
    at = j + 0.5 + np.clip(peak, -0.5, 0.5)  # sub-sample position of the strongest step, in samples
    pitch = np.repeat(2.0 * reach / (SAMPLES - 1), 2 * CALIPERS)
    strong = (y1 >= step.max(axis=1)) & (y1 / pitch >= MIN_STEP)
    offset = (-1.0 + at * 2.0 / (SAMPLES - 1)) * np.repeat(reach, 2 * CALIPERS)  # outward of the edge line
    edge_t = np.repeat(side[None, :], n, 0)[..., None] * (boxes[:, 3, None, None] / 2
                                                           + offset.reshape(n, 2, CALIPERS))
    return s, edge_t, strong.reshape(n, 2, CALIPERS)


def common_slope(s: np.ndarray, t: np.ndarray, found: np.ndarray, length: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The slope dt/ds the two edges' inliers share (least squares about each edge's own mean), per box, and
    its support: the number of inlier points on the edges that qualified (enough inliers over enough of the
    length; 0: no slope)."""
    n = len(s)
    ss = np.broadcast_to(s[:, None, :], t.shape)
    i, k = _PAIRS
    slope0 = _median_where((t[..., k] - t[..., i]) / (ss[..., k] - ss[..., i]), found[..., i] & found[..., k])
    rest = t - slope0[..., None] * ss
    level = _median_where(rest, found)
    inlier = found & (np.abs(rest - level[..., None]) < INLIER_PX)
    covered = np.where(inlier, ss, -np.inf).max(axis=2) - np.where(inlier, ss, np.inf).min(axis=2)
    edge_ok = (np.count_nonzero(inlier, axis=2) >= MIN_INLIERS) & (covered >= MIN_INLIER_SPAN * length[:, None])
    w = inlier & edge_ok[..., None]
    count = np.maximum(np.count_nonzero(w, axis=2), 1)
    ds = np.where(w, ss - (np.where(w, ss, 0.0).sum(axis=2) / count)[..., None], 0.0)
    dt = np.where(w, t - (np.where(w, t, 0.0).sum(axis=2) / count)[..., None], 0.0)
    num, den = (ds * dt).sum(axis=(1, 2)), (ds * ds).sum(axis=(1, 2))
    usable = edge_ok.any(axis=1) & (den > 0)
    return np.divide(num, den, out=np.zeros(n), where=usable), np.where(usable, np.count_nonzero(w, axis=(1, 2)), 0)


def _median_where(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Median over the last axis of the ``valid`` entries (0 where there are none), one sort for all rows
    (``np.nanmedian`` loops over the rows)."""
    n = np.count_nonzero(valid, axis=-1)
    ordered = np.sort(np.where(valid, x, np.inf), axis=-1)
    lo = np.take_along_axis(ordered, np.maximum(n - 1, 0)[..., None] // 2, axis=-1)[..., 0]
    hi = np.take_along_axis(ordered, (n // 2)[..., None], axis=-1)[..., 0]
    return np.where(n > 0, 0.5 * (lo + hi), 0.0)
