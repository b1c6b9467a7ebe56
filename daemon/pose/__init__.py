"""The 3D pick pose of each detected box (pipeline step 5), in the board frame.

Two methods: ``metric`` (default, :mod:`daemon.pose.metric`) measures each part in the depth image, back-projected
with K and the board pose from the markers, so that raised or tilted parts get no parallax error and the camera
need not look straight down; ``paper`` (:mod:`daemon.pose.paper`) is the reference method (planar pixel scale,
the depth at the box centre), kept to reproduce it. The metric method reads, in this order:

- :mod:`daemon.pose.depth_patch`: the depth pixels over a box's strip along its axis, and which other boxes
  cover each of them (the depth there is theirs when they lie higher);
- :mod:`daemon.pose.top_line`: the straight line the part's top follows along its axis (its height and tilt);
- :mod:`daemon.pose.ends`: where the part's ends lie in that profile, how far it reaches, and so where its
  middle is;
- :mod:`daemon.pose.tuning`: the thresholds all of them use, settable per part class.

Frames and transforms are :mod:`daemon.projection`'s.
"""

from __future__ import annotations

from dataclasses import dataclass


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
    tilt_low_confidence: bool = False
    """True when the depth cannot say how the part leans: ``tilt_deg`` is then 0, not a guess."""
    fitted_tilt_deg: float = 0.0
    """The slope the depth fit found, trusted or not (as ``tilt_deg`` where trusted): it places the part's box in
    the ROI (:func:`daemon.pose.metric.boxes_in_roi`), where the height the fit gave is used too; not published."""
