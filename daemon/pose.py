"""3D pick pose of a detected box (paper Eq. 8–10 and our metric method), pure functions.

``metric`` (default): robust depth (median of valid depth over the inner half of the box, never one pixel),
back-projection with K, and the board pose from the marker corners, so raised parts get no parallax error and
the camera need not look straight down. ``paper``: x, y from the ROI pixel scale, h = h_c − d with d the depth
at the box centre; kept to reproduce the reference method.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np

from daemon.geometry.raster import fill_quad, mask_pixels, quad_mask, quad_window
from daemon.geometry.rbox import rbox_to_corners
from daemon.markers import BoardPose

INNER_WIDTH = 0.5
INNER_LENGTH = 0.8
"""Share of the box's width and length whose depth is used (the rim of a box sees the floor behind it)."""
MIN_DEPTH_PIXELS = 12
MAX_SLOPE = float(np.tan(np.deg2rad(35.0)))
"""A fitted tilt steeper than this is a fit across two parts, not one part: the median is used instead."""
LINE_BINS, LINE_BAND_MM = 5, 3.0
"""The height fit's stretches along the axis and its inlier band (:func:`fit_height_along_axis`; second
validation set: height error 0.75 → 0.60 mm, position 1.85 → 1.74 mm; 6 or 8 stretches no better)."""
LINE_CLEAN_SHARE = 0.9
"""A first line with this share of the samples within the band is kept as it is (most parts: cheap); so is a
candidate line with it against a lower one (a tilted part whose middle another covers, its lower end's samples
on a flat line: third validation set 1.43 → 1.41 mm, matches more than 10 mm off 17 → 15; second 1.333 → 1.330
mm)."""
LINE_SCORED_SAMPLES = 128
"""About how many samples count each candidate line's inliers."""
OWN_LINE_SHARE, OWN_LINE_GAP_MM = 0.35, 5.0
"""The lowest candidate line with at least this share of the samples within its band is the part's own top where
it lies at least ``OWN_LINE_GAP_MM`` below the best-supported line: what else lies in its strip lies on it (third
validation set: matches > 15 mm 14 → 10, position 1.63 → 1.61 mm; second: 6 → 3, 1.58 → 1.50 mm; 0.25, 0.3, 0.4
or 0.45 no better on either; the most inliers, before). The gap keeps a tilted part's own line against a flatter
one that crosses it (with the far-end search: second set 1.44 → 1.43 mm, third 1.54 → 1.53 mm; 0, 3, 4, 6, 7.5
or 10 mm no better on both). A lower line that climbs above the best one at its own samples bridges two parts'
depths and is not the part's (third set 1.41 → 1.39 mm, matches > 10 mm 15 → 13; second 1.330 → 1.329 mm)."""
_BIN_PAIRS = np.triu_indices(LINE_BINS, 1)
PART_THICKNESS_MM = 15.0
"""Default part thickness when lying: the shipped model's pens (highlighters about 15 mm high)."""
STRIP_LENGTH, STRIP_WIDTH = 1.2, 0.5
"""The strip along the box's axis (shares of its length and width) whose depth shows where the part ends: 10 %
of its length past each end (on the second validation set 1.2 gave 2.97 mm, 1.3 3.02 mm, 1.5 3.05 mm)."""
FAR_STRIP_LENGTH = 1.5
"""The longer strip (share of the box's length) in which a part's other end is looked for, a part's length from
the one end seen, where the usual strip does not show it (:func:`middle_offset`; second validation set 1.50 →
1.44 mm, third 1.61 → 1.54 mm; 1.8 or 2.1 no better; searched within the usual strip only, 1.47 / 1.58 mm)."""
END_SEARCH_MM = 20.0
"""How far on either side of each box end the part's end is looked for in the depth."""
END_LENGTH_TOLERANCE_MM = 12.0
"""Ends found in the depth are used only if their distance is the box's length within this (else the split
found was the edge of something else)."""
MIN_END_SAMPLES = 3
"""Depth samples needed on each side of an end's split; as many lower ones in a row are a gap in the part."""
REACH_BAND_MM = 4.0
"""How near its fitted top a sample must lie to show that a part reaches there (:func:`reach`): within half a
thickness lies the pen beneath it too (session 21, after the gap rule of :func:`find_end`: second / third /
fourth validation sets 1.064 / 1.043 / 1.065 → 1.046 / 1.038 / 1.053 mm, matches > 15 mm off 3 / 3 / 3 → 2 / 3 / 2;
3 mm 1.047 / 1.049 / 1.054, 5 mm 1.064 / 1.042 / 1.050)."""
END_GAP_MM = 1.0
"""A part ends at most this far past its last depth sample (about half the samples' spacing): a wider stretch
without depth there is the stereo camera's shadow past the end, not the part (second validation set: position
2.56 → 2.32 mm; the middle of the gap, before: 0.5 → 2.33, 2 → 2.36, no gap at all 2.36)."""
SHADOW_MM = 8.0
"""No depth for at least this long right past a part's last samples, and depth again beyond: the camera's shadow
past its end. The part ends there even with too few lower samples in the search window to show the step."""
COVER_CHECK_MM = 8.0
"""An end is covered when samples higher than the part lie beyond this far inside it."""
PART_LENGTH_MM = 130.0
"""Default part length: the shipped model's pens (the generated ones are 125–135 mm long)."""
MAX_LOWER_SHARE, FIT_MARGIN_MM = 0.05, 3.0
"""A middle placed from one end or from the part's extent is kept only if at most this share of the depth
samples over the part placed there (``FIT_MARGIN_MM`` in from its ends) lies lower than it: otherwise the top
the pose fitted is that of a part lying across it (second validation set: 1.92 → 1.85 mm)."""
EXTENT_TOLERANCE_MM = 5.0
"""A part's depth reaching up to this much farther than the part is long is still its own (noise, a
neighbour's edge); beyond it, it is something else's."""


@dataclass(frozen=True)
class Pose:
    """Pick point (board frame, h above the table) and yaw of one object."""

    position_mm: tuple[float, float, float]
    yaw_deg: float
    valid_depth_share: float
    low_confidence: bool
    """True when the depth over the object was missing and h comes from the floor plane + part height."""
    tilt_deg: float = 0.0
    """How steeply the part's axis rises along the yaw's direction (cos yaw, sin yaw); 0 where not measured."""
    length_mm: float = 0.0
    """The part's length between its two ends seen in the depth; 0 where they were not both seen."""


def _homogeneous(pts: np.ndarray) -> np.ndarray:
    """Points (N, 2) with a column of ones appended (np.c_ costs ten times more on small arrays)."""
    return np.column_stack([pts, np.ones(len(pts))])


def roi_to_image(H_inv: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """ROI points (N, 2) → camera pixels through the inverse ROI homography (paper Eq. 8)."""
    q = _homogeneous(pts) @ H_inv.T
    return q[:, :2] / q[:, 2:3]


def outlines_px(H_inv: np.ndarray, boxes: np.ndarray) -> list[np.ndarray]:
    """Each ROI box's corners (4, 2) in camera pixels, one homography product for all of them."""
    return list(_scaled_quads_px(H_inv, boxes, 1.0, 1.0))


def _scaled_quads_px(H_inv: np.ndarray, boxes: np.ndarray, length: float, width: float) -> np.ndarray:
    """Image quads (N, 4, 2) of the ROI boxes with their lengths and widths scaled."""
    scaled = np.asarray(boxes, dtype=np.float64).reshape(-1, 5) * (1.0, 1.0, length, width, 1.0)
    return roi_to_image(H_inv, rbox_to_corners(scaled).reshape(-1, 2)).reshape(-1, 4, 2)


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

    def select(self, exclude: Sequence[int]) -> tuple[np.ndarray, float]:
        """Which valid inner pixels (mask over ``px``) lie outside the ``exclude``-th other quads, and the valid
        share of the region used.

        Where leaving all of them out would leave too little depth (a pen buried in a pile), they are left out
        one by one in the order given, as long as enough depth remains.
        """
        region = self.inner
        if len(exclude):
            exclusive = self.inner & ~self.covered[list(exclude)].any(axis=0)
            if np.count_nonzero(exclusive & self.valid) >= MIN_DEPTH_PIXELS:
                region = exclusive
            else:
                for m in exclude:
                    fewer = region & ~self.covered[m]
                    if np.count_nonzero(fewer & self.valid) < MIN_DEPTH_PIXELS:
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


def median(values: np.ndarray) -> float:
    """Median of a 1-D array by partial sorting (``np.median`` costs several times more on small arrays)."""
    n = len(values)
    half = n // 2
    if n % 2:
        return float(np.partition(values, half)[half])
    part = np.partition(values, (half - 1, half))
    return float(0.5 * (part[half - 1] + part[half]))


def _least_squares(s: np.ndarray, h: np.ndarray) -> tuple[float, float] | None:
    """Height at s = 0 and slope of the least-squares line h(s); None from few samples, a short span or a slope
    steeper than ``MAX_SLOPE`` (a fit across two parts)."""
    if len(s) < MIN_DEPTH_PIXELS or s.max() - s.min() < 15.0:  # np.ptp costs several times more
        return None
    s_mean, h_mean = s.sum() / len(s), h.sum() / len(h)  # np.mean's wrapper costs more than the sum
    ds = s - s_mean
    slope = float(ds @ (h - h_mean) / (ds @ ds))  # closed form (polyfit costs 10× more)
    return None if abs(slope) > MAX_SLOPE else (float(h_mean - slope * s_mean), slope)


def fit_height_along_axis(s_mm: np.ndarray, h_mm: np.ndarray) -> tuple[float, float]:
    """Height at s = 0 and slope of a robust straight-line fit h(s) along the object's axis (tilted parts, one
    end hidden); slope 0 where no line can be trusted (few pixels, a short span, or steeper than 35°).

    A part's top is one straight line along it; the other depth in its strip (a part lying across it that no
    sure box covers, one under an end) lies off that line, wherever it is. The line through the samples within
    a few MADs of the median height is kept if nearly all samples lie within ``LINE_BAND_MM`` of it. Otherwise
    candidate lines join the medians of ``LINE_BINS`` stretches along the axis, pairwise, besides the flat line
    at the median height; the one with the most samples within the band wins, or the lowest (at s = 0) of those
    with ``OWN_LINE_SHARE`` of them where it lies ``OWN_LINE_GAP_MM`` lower, and is refitted to those. The depth
    over a part that does not belong to it is that of parts lying on it, higher, even where they cover most of it;
    the lowest well-supported line is the part. (The first line alone was pulled by a pen across a steeply tilted
    one: 15 mm too high.) A best line with ``LINE_CLEAN_SHARE`` of the samples leaves nothing else in the strip:
    it is the part, also where a flat line through its lower end's samples is well supported too. A lower line
    that climbs above the best one at some of its own samples is none: it bridges this part's depth and a higher
    part's, where a part lying on this one lies above it wherever both are.
    """
    med = median(h_mm)
    mad = median(np.abs(h_mm - med))
    trimmed = np.abs(h_mm - med) <= max(3.0, 3.0 * 1.4826 * mad)
    line = _least_squares(s_mm[trimmed], h_mm[trimmed])
    n = len(s_mm)
    if line is None and (n < MIN_DEPTH_PIXELS or s_mm.max() - s_mm.min() < 15.0):
        return median(h_mm[trimmed]), 0.0
    if line is not None and np.count_nonzero(np.abs(h_mm - line[0] - line[1] * s_mm) <= LINE_BAND_MM) >= \
            LINE_CLEAN_SHARE * n:
        return line
    order = np.argsort(s_mm)
    s, h = s_mm[order], h_mm[order]
    per_bin = n // LINE_BINS
    middle = per_bin // 2
    bin_s = s[middle:per_bin * LINE_BINS:per_bin]  # s is sorted: each stretch's middle sample
    bin_h = np.partition(h[:per_bin * LINE_BINS].reshape(LINE_BINS, per_bin), middle, axis=1)[:, middle]
    i, j = _BIN_PAIRS
    slopes, heights = np.zeros(len(i) + 1), np.empty(len(i) + 1)
    slopes[1:] = (bin_h[j] - bin_h[i]) / np.maximum(bin_s[j] - bin_s[i], 1e-6)
    heights[0], heights[1:] = med, bin_h[i] - slopes[1:] * bin_s[i]
    usable = np.abs(slopes) <= MAX_SLOPE
    slopes, heights = slopes[usable], heights[usable]
    step = max(1, n // LINE_SCORED_SAMPLES)  # every step-th sample scores the lines: as good, far cheaper
    scored = np.abs(h[::step] - heights[:, None] - slopes[:, None] * s[::step]) <= LINE_BAND_MM
    support = np.count_nonzero(scored, axis=1)
    best = int(np.argmax(support))
    if support[best] < LINE_CLEAN_SHARE * scored.shape[1]:
        over_best = (heights - heights[best])[:, None] + (slopes - slopes[best])[:, None] * s[::step] > LINE_BAND_MM
        own = np.flatnonzero((support >= OWN_LINE_SHARE * scored.shape[1])
                             & (heights[best] - heights >= OWN_LINE_GAP_MM) & ~(scored & over_best).any(axis=1))
        if len(own):
            best = int(own[np.argmin(heights[own])])
    on = np.abs(h - heights[best] - slopes[best] * s) <= LINE_BAND_MM
    if not on.any():
        return med, 0.0
    return _least_squares(s[on], h[on]) or (median(h[on]), 0.0)


def end_covered(s_mm: np.ndarray, dh_mm: np.ndarray, thickness_mm: float, expected_mm: float) -> bool:
    """Whether a higher object lies over the part's end near ``expected_mm`` (> 0): samples (as in
    :func:`find_end`) more than half a thickness above its top from ``COVER_CHECK_MM`` inside that end on."""
    over = (dh_mm > thickness_mm / 2) & (s_mm > expected_mm - COVER_CHECK_MM) & (s_mm < expected_mm + END_SEARCH_MM)
    return bool(np.count_nonzero(over) >= MIN_END_SAMPLES)


def find_end(s_mm: np.ndarray, dh_mm: np.ndarray, thickness_mm: float, expected_mm: float) -> float | None:
    """Where the part ends near ``expected_mm`` (> 0) along its axis, from depth samples at axis positions
    ``s_mm`` with heights ``dh_mm`` relative to the part's fitted top; None if the end is not seen.

    Samples within half a thickness of the top are on the part, those lower are past its end. The end is the
    split that leaves the most samples on the right side of it (at least 85 %, at least three on each side),
    halfway between the samples either side of it but at most ``END_GAP_MM`` past the last one on the part, and
    not past the first gap (``MIN_END_SAMPLES`` lower samples in a row after one on the part), and the samples
    beyond that gap do not count: what lies at the part's height there is another part lying end to end with it
    (session 21: second / third / fourth validation sets 1.094 / 1.073 / 1.104 → 1.064 / 1.043 / 1.065 mm, AP11 at
    ArIoU 0.9 of the third and fourth 0.853 / 0.799 → 0.865 / 0.836; with the gap only as a limit on the split,
    1.073 / 1.073 / 1.103 mm).
    Fewer than three samples past the split will do where the next sample (searched beyond the window too) is at
    least ``SHADOW_MM`` away: a shadow. An end covered by a higher object (:func:`end_covered`) is not seen. The
    split is met in board millimetres, so a part's end face, seen obliquely, lies at the end and not beyond it.
    """
    half = thickness_mm / 2
    near = np.abs(s_mm - expected_mm) < END_SEARCH_MM
    s, dh = s_mm[near], dh_mm[near]
    if len(s) < 2 * MIN_END_SAMPLES or end_covered(s, dh, thickness_mm, expected_mm):
        return None
    order = np.argsort(s)
    s, dh = s[order], dh[order]
    above, below = dh > half, dh < -half
    # a split after sample j places correctly the samples on the part up to j and the lower ones after it:
    # the count of lower ones plus the running sum of +1 (on the part), −1 (lower), 0 (above)
    right = np.cumsum(1 - 2 * below - above) + np.count_nonzero(below)
    on = np.flatnonzero(~below & ~above)
    if len(on) == 0:
        return None
    gaps = lower_runs(below)
    gaps = gaps[gaps > on[0]]
    if len(gaps):  # the part does not go on past a gap: what lies beyond it is not its own
        n = gaps[0] + MIN_END_SAMPLES
        s, dh, right = s[:n], dh[:n], right[:n]
    j = int(np.argmax(right))
    k = j + 1
    if k < MIN_END_SAMPLES or right[j] < 0.85 * len(s):
        return None
    if len(s) - k >= MIN_END_SAMPLES:
        after = float(s[k])
    else:  # too few samples past the split: an end only where a shadow follows (the strip may just stop there)
        beyond = s_mm[s_mm > s[k - 1]]
        if len(beyond) == 0 or beyond.min() - s[k - 1] < SHADOW_MM:
            return None
        after = float(beyond.min())
    return float(min(0.5 * (s[k - 1] + after), s[k - 1] + END_GAP_MM))


def lower_runs(below: np.ndarray) -> np.ndarray:
    """Where (indices into samples sorted along the axis) ``MIN_END_SAMPLES`` samples in a row lie lower than
    the part (``below``, bool): a gap in it."""
    runs = np.convolve(below.astype(np.int64), np.ones(MIN_END_SAMPLES, np.int64), "valid")  # lower ones from i on
    return np.flatnonzero(runs == MIN_END_SAMPLES)


def reach(s_mm: np.ndarray, dh_mm: np.ndarray, thickness_mm: float) -> tuple[float, float]:
    """How far (≥ 0) along s > 0 the part certainly extends, and how far it can. The first: its farthest sample
    within ``REACH_BAND_MM`` of its top (heights relative to it, as in :func:`find_end`) before the first gap
    (:func:`lower_runs`); stretches under higher objects or without depth do not stop it: the part goes on under
    them. The second: where the first gap after a sample on it begins (infinite: the part is not seen to end)."""
    ahead = s_mm > 0
    if not ahead.any():
        return 0.0, math.inf
    order = np.argsort(s_mm[ahead])
    s, dh = s_mm[ahead][order], dh_mm[ahead][order]
    on = np.abs(dh) <= REACH_BAND_MM
    gaps = lower_runs(dh < -thickness_mm / 2)
    last = np.flatnonzero(on[:gaps[0] if len(gaps) else len(s)])
    after = gaps[gaps > np.argmax(on)] if on.any() else gaps[:0]
    return (float(s[last[-1]]) if len(last) else 0.0), (float(s[after[0]]) if len(after) else math.inf)


class Middle(NamedTuple):
    """Where :func:`middle_offset` puts a part's middle: its offset along the axis (mm) and the signs (+1 at
    s > 0, −1 at s < 0) of the part's ends seen in the depth that placed it (none: its extent did)."""

    offset: float
    ends: tuple[int, ...]
    span: float = 0.0
    """How far apart (mm, along s) the two ends seen lie; 0 unless both placed the middle."""


def middle_offset(s_mm: np.ndarray, dh_mm: np.ndarray, thickness_mm: float, box_length_mm: float,
                  part_length_mm: float = 0.0,
                  past: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None) -> Middle | None:
    """Axis offset of the part's middle from s = 0 (the box's middle) from the depth samples along it (as in
    :func:`find_end`), or None to keep the box's middle.

    - Both ends seen, about the box's length apart: halfway between them. The network places a box's centre
      along a long part to about 1.4 px (2.6 mm); its ends in the depth fix it to about a millimetre.
    - One end seen, the other under a higher object: half the part's length from the end seen. The network only
      guesses where a hidden end is (boxes 10–20 px off along such pens).
    - No end seen: the box's middle, moved just enough that the part, ``part_length_mm`` long, still covers all
      of its own depth on both sides and ends before a gap in it on either side (:func:`reach`: a box more than
      the end search off along its part has the part's end outside that search), unless that depth reaches
      farther than the part is long (session 21, the gaps: second / third / fourth validation sets 1.046 / 1.038
      / 1.053 → 1.042 / 1.016 / 1.054 mm, the third's worst 32.8 → 25.4 mm; the test set's worst, 25.5 mm, went
      to 1.1 mm).
    - One end seen and neither of the above: the other end looked for a part's length from it, also in the
      samples past the strip (``past``, fetched only then); both, about a part's length apart, put the middle
      between them.

    ``part_length_mm`` 0 takes the box's length. An end seen with the other one unclear, also a part's length
    away, leaves the box's middle: real pens' rounded ends drop out of the depth some millimetres early, which
    only the midpoint cancels. So does a middle from one end or the extent that would put the part over lower
    depth (``MAX_LOWER_SHARE``).
    """
    if thickness_mm <= 0 or len(s_mm) == 0:
        return None
    length = part_length_mm or box_length_mm
    plus = find_end(s_mm, dh_mm, thickness_mm, box_length_mm / 2)
    minus = find_end(-s_mm, dh_mm, thickness_mm, box_length_mm / 2)
    if plus is not None and minus is not None:
        if abs(plus + minus - box_length_mm) > END_LENGTH_TOLERANCE_MM:
            return None
        return Middle(0.5 * (plus - minus), (1, -1), plus + minus)
    offset = _offset_without_both_ends(s_mm, dh_mm, plus, minus, thickness_mm, box_length_mm, length)
    seen, sign = (plus, 1) if plus is not None else (minus, -1)
    if offset is not None:
        return Middle(offset, () if seen is None else (sign,))
    if seen is None:
        return None
    if length <= seen:
        return None
    if past is not None:
        past_s, past_dh = past()
        s_mm, dh_mm = np.concatenate([s_mm, past_s]), np.concatenate([dh_mm, past_dh])
    other = find_end(-sign * s_mm, dh_mm, thickness_mm, length - seen)
    if other is None or abs(seen + other - length) > END_LENGTH_TOLERANCE_MM:
        return None
    return Middle(sign * 0.5 * (seen - other), (1, -1), seen + other)


def pick_point_shift(slope: float, ends: Sequence[int], thickness_mm: float) -> float:
    """How far along the axis (mm, s as for :func:`middle_offset`) the pick point, the middle of the part's top,
    lies from the middle placed, for a part whose top rises by ``slope`` along s.

    Tilted by t, the top's middle lies ``thickness_mm / 2 · sin t`` from the axis's middle towards the lower
    end. A middle placed from the box (the silhouette's centre) or from the raised end is the axis's: that end's
    face, turned up, is seen down to half a thickness below the top at the axis's end. One placed from the lower
    end is already the top's: that face is turned down and the depth drops at its top rim. From both ends, half
    (second validation set: position 1.43 → 1.33 mm, third 1.53 → 1.43 mm, with the part's length met level).
    """
    axis_share = sum(e * slope >= 0 for e in ends) / len(ends) if len(ends) else 1.0
    return -thickness_mm / 2 * slope / math.hypot(1.0, slope) * axis_share


def _offset_without_both_ends(s_mm: np.ndarray, dh_mm: np.ndarray, plus: float | None, minus: float | None,
                              thickness_mm: float, box_length_mm: float, length: float) -> float | None:
    """:func:`middle_offset` from one end seen (``plus`` or ``minus``, the other under a higher object) or from the
    extent of the part's depth (neither seen)."""
    ends = np.abs(np.abs(s_mm) - box_length_mm / 2) < END_SEARCH_MM  # the samples near either end, for the cover checks
    s, dh = s_mm[ends], dh_mm[ends]
    if plus is not None:
        offset = plus - length / 2 if end_covered(-s, dh, thickness_mm, box_length_mm / 2) else None
    elif minus is not None:
        offset = length / 2 - minus if end_covered(s, dh, thickness_mm, box_length_mm / 2) else None
    else:  # the part covers its own depth on both sides and ends before a gap on either
        (ahead, ahead_gap), (behind, behind_gap) = reach(s_mm, dh_mm, thickness_mm), reach(-s_mm, dh_mm, thickness_mm)
        lowest = max(ahead, length - behind_gap) - length / 2
        highest = length / 2 - max(behind, length - ahead_gap)
        if lowest > highest + EXTENT_TOLERANCE_MM:
            return None
        offset = 0.5 * (lowest + highest) if lowest > highest else min(max(0.0, lowest), highest)
    if offset is None:
        return None
    between = np.abs(s_mm - offset) < length / 2 - FIT_MARGIN_MM
    lower = np.count_nonzero(dh_mm[between] < -thickness_mm / 2)
    return offset if lower <= MAX_LOWER_SHARE * np.count_nonzero(between) else None


def boxes_in_roi(poses: Sequence[Pose], H: np.ndarray, K: np.ndarray, pose: BoardPose, part_thickness_mm: float,
                 part_length_mm: float = 0.0) -> np.ndarray:
    """Centre and length (N, 3: cx, cy, length px) of the box each pose's part has in the ROI, so that a box moved
    there lies where the depth put its part.

    The centre is the image of the axis's middle, the inverse of the box centre's ray (:func:`metric_pose`; a
    tilted part's axis lies up the slope from its pick point, :func:`pick_point_shift`). Given the part's length,
    its measured one (``Pose.length_mm``) or else ``part_length_mm``, the centre moves along the box to the middle
    of the part's seen extent, as a label encloses it: of a tilted part the nearer, raised end looks longer (second
    validation set: AP at ArIoU 0.9 0.671 → 0.675, third 0.622 → 0.628); the length is that extent's (0 where no
    length is given).
    """
    p = np.array([q.position_mm for q in poses], dtype=np.float64).reshape(-1, 3)
    tilt, yaw, length = np.array([[math.radians(q.tilt_deg), math.radians(q.yaw_deg), q.length_mm or part_length_mm]
                                  for q in poses]).reshape(-1, 3).T
    along = np.column_stack([np.cos(yaw), np.sin(yaw)])
    half = part_thickness_mm / 2
    axis = np.column_stack([np.cos(tilt)[:, None] * along, -np.sin(tilt)])  # board frame, z into the table
    normal = np.column_stack([-np.sin(tilt)[:, None] * along, -np.cos(tilt)])  # up from the axis to the top
    middle = np.column_stack([p[:, :2], -p[:, 2]]) - half * normal
    out = np.zeros((len(p), 3))
    out[:, :2] = _board_to_roi(middle, H, K, pose)
    has = np.flatnonzero(length > 0)
    if not len(has):
        return out
    rims = np.stack([middle[has] + e * length[has, None] / 2 * axis[has] + r * half * normal[has]
                     for e in (1.0, -1.0) for r in (1.0, -1.0)], axis=1)  # (M, 4, 3): top and bottom of both ends
    q = _board_to_roi(rims.reshape(-1, 3), H, K, pose).reshape(-1, 4, 2)
    d = q[:, :2].mean(axis=1) - q[:, 2:].mean(axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    seen = np.einsum("nkd,nd->nk", q, d)
    lo, hi = seen.min(axis=1), seen.max(axis=1)
    out[has, :2] += d * (0.5 * (lo + hi) - np.einsum("nd,nd->n", out[has, :2], d))[:, None]
    out[has, 2] = hi - lo
    return out


def _board_to_roi(points: np.ndarray, H: np.ndarray, K: np.ndarray, pose: BoardPose) -> np.ndarray:
    """Board-frame points (N, 3, z into the table) → ROI pixels (N, 2)."""
    image = (points @ pose.R.T + pose.t) @ K.T
    roi = _homogeneous(image[:, :2] / image[:, 2:3]) @ H.T
    return roi[:, :2] / roi[:, 2:3]


def _ray_to_board(pose: BoardPose, K_inv: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and ray directions (N, 3) of pixels, in the board frame (z into the table)."""
    dirs_cam = _homogeneous(px) @ K_inv.T
    return -pose.R.T @ pose.t, dirs_cam @ pose.R


def _on_height(origin: np.ndarray, dirs: np.ndarray, h_mm: float | np.ndarray) -> np.ndarray:
    """Intersections of board-frame rays with the plane at height h above the table (z = −h; one h, or one per
    ray)."""
    s = (-h_mm - origin[2]) / dirs[:, 2]
    return origin + dirs * s[:, None]


def _unit_xy(v: np.ndarray) -> np.ndarray:
    """The board-plane direction of a vector, unit length."""
    return v[:2] / max(float(np.linalg.norm(v[:2])), 1e-9)


def _yaw_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(b[1] - a[1], b[0] - a[0]))) % 180.0


def _patches(boxes: np.ndarray, H_inv: np.ndarray, depth_mm: np.ndarray, others_px: Sequence[Sequence[np.ndarray]]
             ) -> list[DepthPatch]:
    """Each box's depth patch: its axis strip past both ends, whose inner quad measures the height, with the
    coverage by its ``others_px``."""
    strips = _scaled_quads_px(H_inv, boxes, STRIP_LENGTH, STRIP_WIDTH)
    inners = _scaled_quads_px(H_inv, boxes, INNER_LENGTH, INNER_WIDTH)
    return [depth_patch(depth_mm, s, o, i) for s, i, o in zip(strips, inners, others_px, strict=True)]


def _points_past_strip(depth_mm: np.ndarray, box: np.ndarray, H_inv: np.ndarray, K_inv: np.ndarray,
                       pose: BoardPose) -> np.ndarray:
    """The depth (board frame, N × 3) of a box's far strip (``FAR_STRIP_LENGTH``) past its usual one."""
    far, strip = (_scaled_quads_px(H_inv, box[None], length, STRIP_WIDTH)[0]
                  for length in (FAR_STRIP_LENGTH, STRIP_LENGTH))
    patch = depth_patch(depth_mm, far, [], strip)
    past = ~patch.inner[patch.valid]
    return _board_points(patch.px[past], patch.depth_mm[past], K_inv, pose)


def _board_points(px: np.ndarray, z: np.ndarray, K_inv: np.ndarray, pose: BoardPose) -> np.ndarray:
    """Depth pixels back-projected into the board frame (N, 3), z into the table."""
    return (z[:, None] * (_homogeneous(px) @ K_inv.T) - pose.t) @ pose.R


def metric_pose(rbox: np.ndarray, H_inv: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, pose: BoardPose,
                *, exclude_px: Sequence[np.ndarray] = (), fallback_height_mm: float, part_thickness_mm: float = 0.0,
                part_length_mm: float = 0.0, min_valid_share: float = 0.2) -> Pose:
    """Pose from robust depth + back-projection; falls back to a known top height when depth is missing.

    ``exclude_px`` are image quads (:func:`outlines_px`) of objects lying on this one: their pixels are kept
    out of its depth. The box centre is the image of the part's middle, ``part_thickness_mm / 2`` below its
    top, so its ray is met at that height: a part seen obliquely gets no parallax error from its own thickness.
    ``part_length_mm`` (0: the box's) places the middle from one end where the other is hidden
    (:func:`middle_offset`).
    """
    rbox = np.asarray(rbox, dtype=np.float64)
    K_inv = np.linalg.inv(K)
    patch = _patches(rbox[None], H_inv, depth_mm, [list(exclude_px)])[0]
    keep, share = patch.select(range(len(exclude_px)))
    strip = _board_points(patch.px, patch.depth_mm, K_inv, pose)
    origin, rays = _axis_rays(rbox[None], H_inv, K_inv, pose)
    return _pose_from_depth(origin, rays[0], strip, keep, share,
                            fallback_height_mm=fallback_height_mm, part_thickness_mm=part_thickness_mm,
                            part_length_mm=part_length_mm, min_valid_share=min_valid_share,
                            points_past=partial(_points_past_strip, depth_mm, rbox, H_inv, K_inv, pose))


def _axis_rays(boxes: np.ndarray, H_inv: np.ndarray, K_inv: np.ndarray, pose: BoardPose
               ) -> tuple[np.ndarray, np.ndarray]:
    """The camera centre and, per box, the board-frame rays (N, 3, 3) of its centre and of its long axis's two
    ends (for the axis's direction), in one homography and one ray product for all boxes."""
    a = np.deg2rad(boxes[:, 4])
    half = boxes[:, 2:3] / 2 * np.stack([np.cos(a), -np.sin(a)], axis=1)
    centres = boxes[:, :2]
    points = np.stack([centres, centres - half, centres + half], axis=1).reshape(-1, 2)
    origin, dirs = _ray_to_board(pose, K_inv, roi_to_image(H_inv, points))
    return origin, dirs.reshape(-1, 3, 3)


def _pose_from_depth(origin: np.ndarray, rays: np.ndarray, strip: np.ndarray, keep: np.ndarray, share: float, *,
                     fallback_height_mm: float, part_thickness_mm: float, part_length_mm: float,
                     points_past: Callable[[], np.ndarray], min_valid_share: float = 0.2) -> Pose:
    """``metric_pose`` from the depth of the object's axis strip (:func:`_patches`), back-projected into the
    board frame (N, 3), of which ``keep`` measures the object: the box's rays (:func:`_axis_rays`) met at the
    part's height, its middle moved along the axis to where the part's ends in the depth put it
    (:func:`middle_offset`, with the depth past the strip from ``points_past`` where it needs it)."""
    centre_dir, end_dirs = rays[:1], rays[1:]
    low = bool(np.count_nonzero(keep) < MIN_DEPTH_PIXELS or share < min_valid_share)
    slope = length = 0.0
    if low:
        h = fallback_height_mm
    else:
        heights = -strip[:, 2]
        guess = _on_height(origin, centre_dir, median(heights[keep]))[0]
        ends = _on_height(origin, end_dirs, float(-guess[2]))
        axis = _unit_xy(ends[1] - ends[0])
        s = (strip[:, :2] - guess[:2]) @ axis
        h, slope = fit_height_along_axis(s[keep], heights[keep])
    middle = _on_height(origin, centre_dir, h - part_thickness_mm / 2)[0]
    ends = _on_height(origin, end_dirs, h - part_thickness_mm / 2)
    if not low:
        s0 = float((middle[:2] - guess[:2]) @ axis)  # s is measured from guess
        top, tilt = h, slope

        def past() -> tuple[np.ndarray, np.ndarray]:
            points = points_past()
            s_past = (points[:, :2] - guess[:2]) @ axis
            return s_past - s0, -points[:, 2] - (top + tilt * s_past)

        placed = middle_offset(s - s0, heights - (top + tilt * s), part_thickness_mm,
                               float(np.linalg.norm((ends[1] - ends[0])[:2])),
                               part_length_mm / math.hypot(1.0, slope), past)  # its length, met level
        if placed is not None and placed.span:  # the raised end seen at the axis's end, the lower at its top rim
            length = placed.span * math.hypot(1.0, slope) - part_thickness_mm / 2 * abs(slope)
        offset = (0.0 if placed is None else placed.offset) + pick_point_shift(
            slope, () if placed is None else placed.ends, part_thickness_mm)
        middle = middle + offset * np.array([axis[0], axis[1], 0.0])  # along the top: the pick point
        h += slope * offset
    if slope:  # a tilted part: each end's ray met at that end's own height, or the yaw takes the parallax
        along = (ends - middle)[:, :2] @ _unit_xy(ends[1] - ends[0])
        ends = _on_height(origin, end_dirs, h - part_thickness_mm / 2 + slope * along)
    yaw = _yaw_deg(ends[0], ends[1])
    rise = 0.0
    if slope:  # rising along the axis the depth was fitted on: along the yaw's direction, or against it
        y = math.radians(yaw)
        rise = math.copysign(math.degrees(math.atan(slope)), slope * (axis[0] * math.cos(y) + axis[1] * math.sin(y)))
    return Pose((float(middle[0]), float(middle[1]), float(h)), yaw, share, low, rise, length)


def metric_poses(boxes: np.ndarray, H_inv: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, pose: BoardPose, *,
                 fallback_height_mm: float, part_thickness_mm: float, part_length_mm: float = 0.0,
                 occluders: np.ndarray | None = None, occluder_boxes: np.ndarray | None = None) -> list[Pose]:
    """Poses of all detections of a frame; each object's depth leaves out the objects lying on top of it.

    Where two boxes overlap, the depth belongs to the upper object. Which one that is follows from each box's
    rough height, the median over the pixels no other box covers (in a pile, where others cover nearly all of
    a box, over those that the highest of them leave, by a first such estimate): a box more than half a part
    thickness higher lies on top. Pixels shared with a lower neighbour stay in (this object is on top there),
    so a pen in a pile keeps its own surface and never takes the height of the pen across it. ``occluders``
    (N,) bool marks the boxes that may cover others (None: all), so that an unsure detection cannot hide a sure
    one's depth; ``occluder_boxes`` (N, 5) where they cover it (None: the boxes themselves), e.g. the boxes
    centred on their parts by a first pass.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    cover = np.ones(len(boxes), bool) if occluders is None else np.asarray(occluders, bool)
    quads = outlines_px(H_inv, boxes if occluder_boxes is None else np.asarray(occluder_boxes, np.float64))
    K_inv = np.linalg.inv(K)
    others = [[j for j in np.flatnonzero(cover) if j != k] for k in range(len(boxes))]
    patches = _patches(boxes, H_inv, depth_mm, [[quads[j] for j in o] for o in others])
    points = [_board_points(p.px, p.depth_mm, K_inv, pose) for p in patches]
    origin, rays = _axis_rays(boxes, H_inv, K_inv, pose)

    def rough_heights(exclude: list[list[int]]) -> list[float | None]:
        """Each box's median height over its pixels outside the other boxes (``DepthPatch.select``)."""
        out: list[float | None] = []
        for p, pts, ex in zip(patches, points, exclude, strict=True):
            keep, _ = p.select(ex)
            out.append(median(-pts[keep, 2]) if np.count_nonzero(keep) >= MIN_DEPTH_PIXELS else None)
        return out

    def highest_first(k: int, heights: list[float | None]) -> list[int]:
        """Box k's others (indices into ``others[k]``), the highest first (unmeasured ones last)."""
        return sorted(range(len(others[k])), key=lambda m: -(heights[others[k][m]] or -np.inf))

    first = rough_heights([list(range(len(o))) for o in others])
    rough = rough_heights([highest_first(k, first) for k in range(len(boxes))])
    poses = []
    for k, (p, pts) in enumerate(zip(patches, points, strict=True)):
        own = rough[k]
        above = [m for m in highest_first(k, rough) if (other := rough[others[k][m]]) is not None
                 and (own is None or other > own + part_thickness_mm / 2)]
        keep, share = p.select(above)
        poses.append(_pose_from_depth(origin, rays[k], pts, keep, share,
                                      fallback_height_mm=fallback_height_mm, part_thickness_mm=part_thickness_mm,
                                      part_length_mm=part_length_mm,
                                      points_past=partial(_points_past_strip, depth_mm, boxes[k], H_inv, K_inv, pose)))
    return poses


def paper_pose(rbox: np.ndarray, H_inv: np.ndarray, depth_mm: np.ndarray, mm_per_px: float,
               camera_height_mm: float) -> Pose:
    """The reference method: x = s·kx, y = s·ky, h = h_c − d(centre pixel), yaw from the box angle."""
    rbox = np.asarray(rbox, dtype=np.float64)
    u, v = np.rint(roi_to_image(H_inv, rbox[None, :2])[0]).astype(int)
    inside = 0 <= v < depth_mm.shape[0] and 0 <= u < depth_mm.shape[1]
    d = float(depth_mm[v, u]) if inside else 0.0
    h = camera_height_mm - d if d > 0 else 0.0
    return Pose((float(rbox[0] * mm_per_px), float(rbox[1] * mm_per_px), h), float(-rbox[4]) % 180.0,
                1.0 if d > 0 else 0.0, d == 0)


def camera_height_mm(pose: BoardPose) -> float:
    """Distance of the camera centre from the table plane (the paper's h_c), from the board pose."""
    return float(-(-pose.R.T @ pose.t)[2])
