"""Stage timings of the perception cycle: one cycle's laps (:class:`StageTimer`) and their statistics over many
cycles (:class:`StageTimes`), for the daemon's status, ``binpick eval`` and ``binpick bench`` alike."""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping

import numpy as np


class StageTimer:
    """Laps of a monotonic clock in ms, summed per stage: a stage lapped twice (work split around another stage)
    counts both parts."""

    def __init__(self) -> None:
        self._start = self._last = time.perf_counter()
        self._ms: dict[str, float] = {}

    def lap(self, stage: str) -> float:
        """Add the time since the previous lap (or the start) to ``stage``; returns that stage's ms so far."""
        now = time.perf_counter()
        self._ms[stage] = self._ms.get(stage, 0.0) + (now - self._last) * 1e3
        self._last = now
        return self._ms[stage]

    def timings_ms(self, stages: Iterable[str]) -> dict[str, float]:
        """Each of ``stages`` (0 for one never lapped) and ``total``: the start to the last lap."""
        out = {s: self._ms.get(s, 0.0) for s in stages if s != "total"}
        out["total"] = (self._last - self._start) * 1e3
        return out


class StageTimes:
    """The stage timings of many cycles, in the order the stages first appear."""

    def __init__(self, stages: Iterable[str] = ()) -> None:
        self._ms: dict[str, list[float]] = {s: [] for s in stages}

    def add(self, timings_ms: Mapping[str, float]) -> None:
        """Record one cycle's timings."""
        for stage, ms in timings_ms.items():
            self._ms.setdefault(stage, []).append(ms)

    def __bool__(self) -> bool:
        return any(self._ms.values())

    def median(self) -> dict[str, float]:
        """Each stage's median in ms, to the microsecond."""
        return {s: round(float(np.median(v)), 3) for s, v in self._ms.items()}

    def percentile(self, q: float) -> dict[str, float]:
        """Each stage's ``q``-th percentile in ms, to the microsecond."""
        return {s: round(float(np.percentile(v, q)), 3) for s, v in self._ms.items()}
