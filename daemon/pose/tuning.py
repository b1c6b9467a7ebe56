"""The metric pose's tuning: every threshold and share it measures a part with, in one frozen dataclass.

The defaults suit the shipped model's parts (pens about 130 mm long and 15 mm thick, seen by a D455-class
stereo camera from about 800 mm). A model card may carry its own per class (``pose_tuning``), and the
configuration may set them per class (``[pose.tuning.<class>]``); :func:`class_tunings` says which one a
detection gets.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Annotated

import numpy as np

from daemon.constraints import Between, FieldError, NonNegative, Positive, PositiveInt, Score

PART_THICKNESS_MM = 15.0
"""Default part thickness when lying: the shipped model's pens (highlighters about 15 mm high)."""
PART_LENGTH_MM = 130.0
"""Default part length: the shipped model's pens (the generated ones are 125–135 mm long)."""
MAD_TO_SIGMA = 1.4826
"""The median absolute deviation of normally distributed values times this is their standard deviation."""

Share = Annotated[float, Between(0, 1, low_open=True)]
"""A share of a box's length or width, or of samples: more than 0, at most 1."""


@dataclass(frozen=True)
class PoseTuning:
    """How the metric pose reads a part's depth; lengths in mm along the board, shares of the detected box or of
    the depth samples. The modules that use each field are named at it."""

    # the depth patch (daemon.pose.metric, daemon.pose.depth_patch)
    inner_length: Share = 0.8
    """Share of the box's length whose depth measures the part's height (the box's rim sees what lies behind)."""
    inner_width: Share = 0.5
    """Share of the box's width whose depth measures the part's height."""
    strip_length: Positive = 1.2
    """The strip along the box's axis whose depth shows where the part ends, as a share of the box's length: it
    reaches past both ends of the box."""
    strip_width: Share = 0.5
    """The strip's width, as a share of the box's."""
    far_strip_length: Positive = 1.5
    """The longer strip (share of the box's length) searched for a part's other end, a part's length from the one
    end seen, where the usual strip does not show it."""
    min_depth_pixels: PositiveInt = 12
    """Fewer depth pixels than this over a part measure nothing: its height falls back to the floor plane's."""
    min_valid_share: Score = 0.2
    """A part whose inner quad has depth over less than this share of its pixels falls back to the floor plane's
    height (flagged low-confidence)."""
    floor_share: NonNegative = 0.5
    """A box whose measured top lies lower than this share of the part's thickness above the table sees the floor
    between parts, not a part: it is dropped (daemon.perception)."""

    # the line the part's top follows along its axis (daemon.pose.top_line)
    max_tilt_deg: Annotated[float, Between(0, 90, high_open=True)] = 35.0
    """A fitted line rising more steeply than this is a fit across two parts, not one part's top."""
    min_fit_span_mm: NonNegative = 15.0
    """A line needs samples over at least this much of the axis; over less, the part's top is flat (the median)."""
    trim_mads: Positive = 3.0
    """The first line is fitted to the samples within this many standard deviations of the median height
    (estimated from the median absolute deviation), or within ``trim_min_mm`` of it, whichever is wider."""
    trim_min_mm: NonNegative = 3.0
    """The least half-width of that trim: depth in whole millimetres can have a median absolute deviation of 0."""
    line_band_mm: Positive = 3.0
    """A sample within this of a line supports it."""
    line_clean_share: Share = 0.9
    """A line with this share of the samples in its band is the part's top as it is."""
    line_bins: Annotated[int, Between(2)] = 5
    """Candidate lines join the median heights of this many stretches along the axis, pairwise."""
    line_scored_samples: PositiveInt = 128
    """About how many samples count each candidate line's support."""
    own_line_share: Share = 0.35
    """The lowest candidate line with this share of the samples in its band is the part's own top, where it lies
    ``own_line_gap_mm`` below the best-supported line: what else lies in a part's strip lies on the part."""
    own_line_gap_mm: NonNegative = 5.0
    """How far below the best-supported line a lower one must lie to be taken instead (a tilted part's own line
    keeps against a flatter one crossing it)."""

    # whether the line's slope is the part's tilt (daemon.pose.top_line.LineSupport); if not, the tilt is 0, flagged
    min_tilt_samples: PositiveInt = 40
    """A tilt needs at least this many depth samples within ``line_band_mm`` of the part's top line."""
    min_tilt_span_mm: NonNegative = 30.0
    """... reaching over at least this much of the part's axis: over a short stretch a slope is mostly noise."""
    max_tilt_residual_mm: Positive = 1.6
    """... lying on average (root mean square) no farther off the line than this: samples spread evenly across the
    band (about 1.7 mm for a 3 mm band) show no surface."""

    # the part's ends, its reach and its middle (daemon.pose.ends)
    end_search_mm: Positive = 20.0
    """How far on either side of each box end the part's end is looked for in the depth."""
    end_split_share: Share = 0.85
    """An end is a split along the axis that leaves at least this share of the samples near it on the right side
    (on the part before it, lower after it)."""
    min_end_samples: PositiveInt = 3
    """Depth samples needed on each side of an end's split; as many lower ones in a row are a gap in the part."""
    end_gap_mm: NonNegative = 1.0
    """A part ends at most this far past its last depth sample (about half the samples' spacing): a wider
    stretch without depth there is the camera's shadow past the end."""
    shadow_mm: NonNegative = 8.0
    """No depth for at least this long right past a part's last samples, and depth again beyond, is the camera's
    shadow past its end: the part ends there even with too few lower samples to show the step."""
    cover_check_mm: NonNegative = 8.0
    """An end is covered when samples higher than the part lie beyond this far inside it."""
    end_length_tolerance_mm: NonNegative = 12.0
    """Two ends are the part's only if their distance is its length within this (else one is something else's
    edge)."""
    reach_band_mm: NonNegative = 4.0
    """How near its fitted top a sample must lie to show that the part reaches there (a part beneath it lies a
    whole thickness lower)."""
    extent_tolerance_mm: NonNegative = 5.0
    """A part's depth reaching up to this much farther than the part is long is still its own (noise, a
    neighbour's edge); beyond it, it is something else's."""
    max_lower_share: Score = 0.05
    """A middle placed from one end or from the part's extent is kept only if at most this share of the depth
    samples over the part placed there lies lower than it: otherwise the top fitted is a part's lying across it."""
    fit_margin_mm: NonNegative = 3.0
    """The samples counted for ``max_lower_share`` lie this far in from the placed part's ends."""

    def __post_init__(self) -> None:
        """The inner quad lies within the strip, and the far strip reaches past it."""
        if self.inner_length > self.strip_length:
            raise FieldError("inner_length", f"expected at most strip_length ({self.strip_length}), got "
                                             f"{self.inner_length}")
        if self.inner_width > self.strip_width:
            raise FieldError("inner_width", f"expected at most strip_width ({self.strip_width}), got "
                                            f"{self.inner_width}")
        if self.far_strip_length < self.strip_length:
            raise FieldError("far_strip_length", f"expected at least strip_length ({self.strip_length}), got "
                                                 f"{self.far_strip_length}")

    @cached_property
    def max_slope(self) -> float:
        """``max_tilt_deg`` as a rise per millimetre along the axis."""
        return float(np.tan(np.deg2rad(self.max_tilt_deg)))

    @cached_property
    def bin_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """The pairs (i < j) of the ``line_bins`` stretches that make the candidate lines."""
        i, j = np.triu_indices(self.line_bins, 1)
        return i, j


DEFAULT_TUNING = PoseTuning()


def class_tunings(classes: Sequence[str], card: Mapping[str, PoseTuning], config: Mapping[str, PoseTuning]
                  ) -> dict[int, PoseTuning]:
    """Each class id's tuning (ids from 1, as detections number ``classes``): the configuration's table for the
    class, else the model card's, else the defaults. A table replaces the other whole: keys it leaves out take
    the defaults, not the card's values."""
    return {k: config.get(name) or card.get(name) or DEFAULT_TUNING for k, name in enumerate(classes, start=1)}


def unknown_classes(tuned: Mapping[str, object], classes: Sequence[str]) -> list[str]:
    """The class names ``tuned`` has a table for that are none of ``classes``, sorted: a misspelt name would
    otherwise leave its class on the defaults without a word."""
    return sorted(set(tuned) - set(classes))
