"""Where a part ends along its axis, how far it reaches, and so where its middle lies: from the depth profile
along the axis, each sample's axis position ``s_mm`` and its height ``dh_mm`` relative to the part's fitted top
(:mod:`daemon.pose.top_line`).

Samples within half a thickness of the top are on the part, lower ones are past its end (or in a gap), higher
ones are a part lying on it. The network places a box's centre along a long part to a couple of millimetres and
only guesses where a hidden end is; the ends seen in the depth place the part to about a millimetre.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from daemon.pose.tuning import DEFAULT_TUNING, PoseTuning


def end_covered(s_mm: np.ndarray, dh_mm: np.ndarray, thickness_mm: float, expected_mm: float,
                tuning: PoseTuning = DEFAULT_TUNING) -> bool:
    """Whether a higher object lies over the part's end near ``expected_mm`` (> 0): samples more than half a
    thickness above its top from ``cover_check_mm`` inside that end on."""
    t = tuning
    over = (dh_mm > thickness_mm / 2) & (s_mm > expected_mm - t.cover_check_mm) & (s_mm < expected_mm + t.end_search_mm)
    return bool(np.count_nonzero(over) >= t.min_end_samples)


def find_end(s_mm: np.ndarray, dh_mm: np.ndarray, thickness_mm: float, expected_mm: float,
             tuning: PoseTuning = DEFAULT_TUNING) -> float | None:
    """Where the part ends near ``expected_mm`` (> 0) along its axis; None if the end is not seen.

    The end is the split that leaves the most samples on the right side of it (at least ``end_split_share``, at
    least ``min_end_samples`` on each side), halfway between the samples either side of it but at most
    ``end_gap_mm`` past the last one on the part, and not past the first gap (``min_end_samples`` lower samples
    in a row after one on the part); the samples beyond that gap do not count: what lies at the part's height
    there is another part lying end to end with it. Fewer samples past the split will do where the next sample
    (searched beyond the window too) is at least ``shadow_mm`` away: the camera's shadow. An end covered by a
    higher object (:func:`end_covered`) is not seen. The split is met in board millimetres, so a part's end face,
    seen obliquely, lies at the end and not beyond it.
    """
    t = tuning
    half = thickness_mm / 2
    near = np.abs(s_mm - expected_mm) < t.end_search_mm
    s, dh = s_mm[near], dh_mm[near]
    if len(s) < 2 * t.min_end_samples or end_covered(s, dh, thickness_mm, expected_mm, t):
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
    gaps = lower_runs(below, t)
    gaps = gaps[gaps > on[0]]
    if len(gaps):  # the part does not go on past a gap: what lies beyond it is not its own
        n = gaps[0] + t.min_end_samples
        s, dh, right = s[:n], dh[:n], right[:n]
    j = int(np.argmax(right))
    k = j + 1
    if k < t.min_end_samples or right[j] < t.end_split_share * len(s):
        return None
    if len(s) - k >= t.min_end_samples:
        after = float(s[k])
    else:  # too few samples past the split: an end only where a shadow follows (the strip may just stop there)
        beyond = s_mm[s_mm > s[k - 1]]
        if len(beyond) == 0 or beyond.min() - s[k - 1] < t.shadow_mm:
            return None
        after = float(beyond.min())
    return float(min(0.5 * (s[k - 1] + after), s[k - 1] + t.end_gap_mm))


def lower_runs(below: np.ndarray, tuning: PoseTuning = DEFAULT_TUNING) -> np.ndarray:
    """Where (indices into samples sorted along the axis) ``min_end_samples`` samples in a row lie lower than
    the part (``below``, bool): a gap in it."""
    n = tuning.min_end_samples
    runs = np.convolve(below.astype(np.int64), np.ones(n, np.int64), "valid")  # lower ones from i on
    return np.flatnonzero(runs == n)


def reach(s_mm: np.ndarray, dh_mm: np.ndarray, thickness_mm: float, tuning: PoseTuning = DEFAULT_TUNING
          ) -> tuple[float, float]:
    """How far (≥ 0) along s > 0 the part certainly extends, and how far it can. The first: its farthest sample
    within ``reach_band_mm`` of its top before the first gap (:func:`lower_runs`); stretches under higher objects
    or without depth do not stop it: the part goes on under them. The second: where the first gap after a sample
    on it begins (infinite: the part is not seen to end)."""
    ahead = s_mm > 0
    if not ahead.any():
        return 0.0, math.inf
    order = np.argsort(s_mm[ahead])
    s, dh = s_mm[ahead][order], dh_mm[ahead][order]
    on = np.abs(dh) <= tuning.reach_band_mm
    gaps = lower_runs(dh < -thickness_mm / 2, tuning)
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
                  past: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None,
                  tuning: PoseTuning = DEFAULT_TUNING) -> Middle | None:
    """Axis offset of the part's middle from s = 0 (the box's middle), or None to keep the box's middle.

    - Both ends seen, about the box's length apart: halfway between them.
    - One end seen, the other under a higher object: half the part's length from the end seen.
    - No end seen: the box's middle, moved just enough that the part, ``part_length_mm`` long, still covers all
      of its own depth on both sides and ends before a gap in it on either side (:func:`reach`: a box more than
      the end search off along its part has the part's end outside that search), unless that depth reaches
      farther than the part is long (``extent_tolerance_mm``).
    - One end seen and neither of the above: the other end looked for a part's length from it, also in the
      samples past the strip (``past``, fetched only then); both, about a part's length apart, put the middle
      between them.

    ``part_length_mm`` 0 takes the box's length. An end seen with the other one unclear, also a part's length
    away, leaves the box's middle: real pens' rounded ends drop out of the depth some millimetres early, which
    only the midpoint cancels. So does a middle from one end or the extent that would put the part over lower
    depth (``max_lower_share``).
    """
    t = tuning
    if thickness_mm <= 0 or len(s_mm) == 0:
        return None
    length = part_length_mm or box_length_mm
    plus = find_end(s_mm, dh_mm, thickness_mm, box_length_mm / 2, t)
    minus = find_end(-s_mm, dh_mm, thickness_mm, box_length_mm / 2, t)
    if plus is not None and minus is not None:
        if abs(plus + minus - box_length_mm) > t.end_length_tolerance_mm:
            return None
        return Middle(0.5 * (plus - minus), (1, -1), plus + minus)
    offset = _offset_without_both_ends(s_mm, dh_mm, plus, minus, thickness_mm, box_length_mm, length, t)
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
    other = find_end(-sign * s_mm, dh_mm, thickness_mm, length - seen, t)
    if other is None or abs(seen + other - length) > t.end_length_tolerance_mm:
        return None
    return Middle(sign * 0.5 * (seen - other), (1, -1), seen + other)


def pick_point_shift(slope: float, ends: Sequence[int], thickness_mm: float) -> float:
    """How far along the axis (mm, s as for :func:`middle_offset`) the pick point, the middle of the part's top,
    lies from the middle placed, for a part whose top rises by ``slope`` along s.

    Tilted by t, the top's middle lies ``thickness_mm / 2 · sin t`` from the axis's middle towards the lower
    end. A middle placed from the box (the silhouette's centre) or from the raised end is the axis's: that end's
    face, turned up, is seen down to half a thickness below the top at the axis's end. One placed from the lower
    end is already the top's: that face is turned down and the depth drops at its top rim. From both ends, half.
    """
    axis_share = sum(e * slope >= 0 for e in ends) / len(ends) if len(ends) else 1.0
    return -thickness_mm / 2 * slope / math.hypot(1.0, slope) * axis_share


def _offset_without_both_ends(s_mm: np.ndarray, dh_mm: np.ndarray, plus: float | None, minus: float | None,
                              thickness_mm: float, box_length_mm: float, length: float, tuning: PoseTuning
                              ) -> float | None:
    """:func:`middle_offset` from one end seen (``plus`` or ``minus``, the other under a higher object) or from the
    extent of the part's depth (neither seen)."""
    t = tuning
    ends = np.abs(np.abs(s_mm) - box_length_mm / 2) < t.end_search_mm  # the samples near either end, for cover checks
    s, dh = s_mm[ends], dh_mm[ends]
    if plus is not None:
        offset = plus - length / 2 if end_covered(-s, dh, thickness_mm, box_length_mm / 2, t) else None
    elif minus is not None:
        offset = length / 2 - minus if end_covered(s, dh, thickness_mm, box_length_mm / 2, t) else None
    else:  # the part covers its own depth on both sides and ends before a gap on either
        ahead, ahead_gap = reach(s_mm, dh_mm, thickness_mm, t)
        behind, behind_gap = reach(-s_mm, dh_mm, thickness_mm, t)
        lowest = max(ahead, length - behind_gap) - length / 2
        highest = length / 2 - max(behind, length - ahead_gap)
        if lowest > highest + t.extent_tolerance_mm:
            return None
        offset = 0.5 * (lowest + highest) if lowest > highest else min(max(0.0, lowest), highest)
    if offset is None:
        return None
    between = np.abs(s_mm - offset) < length / 2 - t.fit_margin_mm
    lower = np.count_nonzero(dh_mm[between] < -thickness_mm / 2)
    return offset if lower <= t.max_lower_share * np.count_nonzero(between) else None
