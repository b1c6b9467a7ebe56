"""The stage timer of the perception cycle: a stage split around another counts both parts, the total is the
whole cycle, and many cycles give per-stage statistics in the order FORMATS.md §4 names the stages."""

from __future__ import annotations

import pytest

from daemon import stage_timer
from daemon.perception import STAGES
from daemon.stage_timer import StageTimer, StageTimes


def test_laps_sum_per_stage_and_the_total_is_the_whole_cycle(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = iter([10.0, 10.001, 10.004, 10.010, 10.011, 10.013])  # start, then one reading per lap (s)
    monkeypatch.setattr(stage_timer.time, "perf_counter", lambda: next(clock))
    timer = StageTimer()
    for stage in ("markers", "infer", "decode_nms", "infer", "decode_nms"):
        timer.lap(stage)
    timings = timer.timings_ms(STAGES)
    assert list(timings) == list(STAGES)
    assert timings == pytest.approx({"markers": 1.0, "warp": 0.0, "infer": 4.0, "decode_nms": 8.0, "pose": 0.0,
                                     "total": 13.0})


def test_many_cycles_give_medians_and_percentiles_per_stage() -> None:
    times = StageTimes(("a", "b"))
    assert not times
    for a in (1.0, 2.0, 9.0):
        times.add({"a": a, "b": 4.0})
    assert times and times.median() == {"a": 2.0, "b": 4.0}
    assert times.percentile(100) == {"a": 9.0, "b": 4.0}
