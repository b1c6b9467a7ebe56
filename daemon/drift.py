"""The calibration-drift monitor: do this frame's markers sit where they were at commissioning?

Markers are fixed in the cell, so a marker found away from its baseline position means the camera or the
board was bumped: ``DRIFT``, and no picks until someone recommissions. A hidden marker (the arm passing over
it) is fine while at least two visible ones agree with the baseline; fewer than two is ``NO_MARKERS``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from daemon.calibration import MarkerBaseline


class MarkerState(enum.Enum):
    OK = "ok"
    DRIFT = "drift"
    NO_MARKERS = "no_markers"


@dataclass(frozen=True)
class MarkerCheck:
    """The verdict, which markers agree, which moved, and by how much at most (px)."""

    state: MarkerState
    agreeing: tuple[int, ...]
    moved: tuple[int, ...]
    max_shift_px: float


def check_markers(centres_px: dict[int, np.ndarray], baseline: MarkerBaseline, threshold_px: float,
                  min_agreeing: int = 2) -> MarkerCheck:
    """Compare detected marker centres with the baseline."""
    shifts = {i: float(np.linalg.norm(np.asarray(c) - baseline.centres_px[i]))
              for i, c in centres_px.items() if i in baseline.centres_px}
    moved = tuple(sorted(i for i, s in shifts.items() if s > threshold_px))
    agreeing = tuple(sorted(i for i, s in shifts.items() if s <= threshold_px))
    worst = max(shifts.values(), default=0.0)
    if moved:
        state = MarkerState.DRIFT
    elif len(agreeing) < min_agreeing:
        state = MarkerState.NO_MARKERS
    else:
        state = MarkerState.OK
    return MarkerCheck(state, agreeing, moved, worst)
