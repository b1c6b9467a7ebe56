"""The straight line a part's top follows along its axis, fitted robustly to the depth of its strip: the part's
height at its middle and its tilt, also where one end is hidden or other parts lie across it; and how well the
depth supports that line (:func:`line_support`), which says whether its tilt can be trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from daemon.pose.tuning import DEFAULT_TUNING, MAD_TO_SIGMA, PoseTuning


def median(values: np.ndarray) -> float:
    """Median of a 1-D array by partial sorting (``np.median`` costs several times more on small arrays)."""
    n = len(values)
    half = n // 2
    if n % 2:
        return float(np.partition(values, half)[half])
    part = np.partition(values, (half - 1, half))
    return float(0.5 * (part[half - 1] + part[half]))


def _too_few(s: np.ndarray, tuning: PoseTuning) -> bool:
    """Whether samples at axis positions ``s`` are too few, or span too little of the axis, to fit a line to."""
    return len(s) < tuning.min_depth_pixels or s.max() - s.min() < tuning.min_fit_span_mm  # np.ptp costs more


def _least_squares(s: np.ndarray, h: np.ndarray, tuning: PoseTuning) -> tuple[float, float] | None:
    """Height at s = 0 and slope of the least-squares line h(s); None from few samples, a short span or a slope
    steeper than ``max_tilt_deg`` (a fit across two parts)."""
    if _too_few(s, tuning):
        return None
    s_mean, h_mean = s.sum() / len(s), h.sum() / len(h)  # np.mean's wrapper costs more than the sum
    ds = s - s_mean
    slope = float(ds @ (h - h_mean) / (ds @ ds))  # closed form (polyfit costs 10× more)
    return None if abs(slope) > tuning.max_slope else (float(h_mean - slope * s_mean), slope)


def fit_height_along_axis(s_mm: np.ndarray, h_mm: np.ndarray, tuning: PoseTuning = DEFAULT_TUNING
                          ) -> tuple[float, float]:
    """Height at s = 0 and slope of a robust straight-line fit h(s) along the object's axis (tilted parts, one
    end hidden); slope 0 where no line can be trusted (few pixels, a short span, or too steep).

    A part's top is one straight line along it; the other depth in its strip (a part lying across it that no
    sure box covers, one under an end) lies off that line, wherever it is. The line through the samples near the
    median height (``trim_mads``) is kept if nearly all samples (``line_clean_share``) lie within
    ``line_band_mm`` of it. Otherwise candidate lines join the medians of ``line_bins`` stretches along the axis,
    pairwise, besides the flat line at the median height; the one with the most samples within the band wins, or
    the lowest (at s = 0) of those with ``own_line_share`` of them where it lies ``own_line_gap_mm`` lower, and
    is refitted to those. The depth over a part that does not belong to it is that of parts lying on it, higher,
    even where they cover most of it: the lowest well-supported line is the part, where the first line alone
    would be pulled up by a pen lying across a steeply tilted one. A best line with ``line_clean_share`` of the
    samples leaves nothing else in the strip: it is the part, also where a flat line through its lower end's
    samples is well supported too. A lower line that climbs above the best one at some of its own samples is
    none: it bridges this part's depth and a higher part's, where a part lying on this one lies above it
    wherever both are.
    """
    t = tuning
    med = median(h_mm)
    mad = median(np.abs(h_mm - med))
    trimmed = np.abs(h_mm - med) <= max(t.trim_min_mm, t.trim_mads * MAD_TO_SIGMA * mad)
    line = _least_squares(s_mm[trimmed], h_mm[trimmed], t)
    n = len(s_mm)
    if line is None and _too_few(s_mm, t):
        return median(h_mm[trimmed]), 0.0
    if line is not None and np.count_nonzero(np.abs(h_mm - line[0] - line[1] * s_mm) <= t.line_band_mm) >= \
            t.line_clean_share * n:
        return line
    order = np.argsort(s_mm)
    s, h = s_mm[order], h_mm[order]
    per_bin = n // t.line_bins
    middle = per_bin // 2
    bin_s = s[middle:per_bin * t.line_bins:per_bin]  # s is sorted: each stretch's middle sample
    bin_h = np.partition(h[:per_bin * t.line_bins].reshape(t.line_bins, per_bin), middle, axis=1)[:, middle]
    i, j = t.bin_pairs
    slopes, heights = np.zeros(len(i) + 1), np.empty(len(i) + 1)
    slopes[1:] = (bin_h[j] - bin_h[i]) / np.maximum(bin_s[j] - bin_s[i], 1e-6)
    heights[0], heights[1:] = med, bin_h[i] - slopes[1:] * bin_s[i]
    usable = np.abs(slopes) <= t.max_slope
    slopes, heights = slopes[usable], heights[usable]
    step = max(1, n // t.line_scored_samples)  # every step-th sample scores the lines: as good, far cheaper
    scored = np.abs(h[::step] - heights[:, None] - slopes[:, None] * s[::step]) <= t.line_band_mm
    support = np.count_nonzero(scored, axis=1)
    best = int(np.argmax(support))
    if support[best] < t.line_clean_share * scored.shape[1]:
        over_best = (heights - heights[best])[:, None] + (slopes - slopes[best])[:, None] * s[::step] > t.line_band_mm
        own = np.flatnonzero((support >= t.own_line_share * scored.shape[1])
                             & (heights[best] - heights >= t.own_line_gap_mm) & ~(scored & over_best).any(axis=1))
        if len(own):
            best = int(own[np.argmin(heights[own])])
    on = np.abs(h - heights[best] - slopes[best] * s) <= t.line_band_mm
    if not on.any():
        return med, 0.0
    return _least_squares(s[on], h[on], t) or (median(h[on]), 0.0)


@dataclass(frozen=True)
class LineSupport:
    """The depth samples a fitted top line stands on: those within ``line_band_mm`` of it."""

    samples: int
    span_mm: float
    """How far along the axis they reach, end to end."""
    residual_mm: float
    """Their root-mean-square height off the line (0 without samples)."""

    def tilt_trusted(self, tuning: PoseTuning) -> bool:
        """Whether the line's slope is the part's tilt: enough samples (``min_tilt_samples``) over enough of the
        axis (``min_tilt_span_mm``), lying close to it (``max_tilt_residual_mm``)."""
        return (self.samples >= tuning.min_tilt_samples and self.span_mm >= tuning.min_tilt_span_mm
                and self.residual_mm <= tuning.max_tilt_residual_mm)


def line_support(s_mm: np.ndarray, h_mm: np.ndarray, height_mm: float, slope: float,
                 tuning: PoseTuning = DEFAULT_TUNING) -> LineSupport:
    """The samples (axis positions ``s_mm``, heights ``h_mm``) that support the line h = height + slope · s."""
    off = h_mm - height_mm - slope * s_mm
    on = np.abs(off) <= tuning.line_band_mm
    n = int(np.count_nonzero(on))
    if not n:
        return LineSupport(0, 0.0, 0.0)
    s_on = s_mm[on]
    return LineSupport(n, float(s_on.max() - s_on.min()), math.sqrt(float(off[on] @ off[on]) / n))
