"""Soak run: the daemon at full speed on a looping recording for a fixed time, sampled every few seconds.

Each sample reads ``/api/status`` (cycle count, last cycle's stage times, faults, state) and the process's
VmRSS. The report gives throughput, memory at the end of the warm-up and at the end with a linear-fit growth
rate, the cycle time's median in the first and last tenth of the run (drift), the daemon's WARNING/ERROR
lines, its fault counters, the PLC clients' figures with the lost/duplicate check, and how it stopped.
"""

from __future__ import annotations

import itertools
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tools.reliability.daemon_proc import Daemon, derive_config
from tools.reliability.plc import run_clients, summarise


@dataclass(frozen=True)
class Sample:
    """One look at the daemon."""

    t_s: float
    cycle: int
    rss_mib: float
    cycle_ms: float
    """Sum of the last cycle's stage times (markers → pose)."""
    state: str


def _period_ms(a: Sample, b: Sample) -> float | None:
    """Wall time per cycle between two samples (everything the loop does, not only perception)."""
    return 1000.0 * (b.t_s - a.t_s) / (b.cycle - a.cycle) if b.cycle > a.cycle else None


def summarise_samples(samples: list[Sample]) -> dict[str, Any]:
    """Memory and cycle-time figures of the samples taken after the warm-up."""
    t = np.array([s.t_s for s in samples])
    rss = np.array([s.rss_mib for s in samples])
    slope = float(np.polyfit(t, rss, 1)[0]) * 3600.0 if len(samples) >= 3 and t[-1] > t[0] else 0.0
    tenth = max(1, len(samples) // 10)
    periods = [p for a, b in itertools.pairwise(samples) if (p := _period_ms(a, b)) is not None]
    ptenth = max(1, len(periods) // 10)

    def med(values: list[float]) -> float | None:
        return round(float(np.median(values)), 2) if values else None

    return {
        "memory_mib": {"start": round(float(rss[0]), 1), "end": round(float(rss[-1]), 1),
                       "max": round(float(rss.max()), 1), "growth": round(float(rss[-1] - rss[0]), 1),
                       "per_hour_fit": round(slope, 1)},
        "cycle_ms": {"first_tenth_median": med([s.cycle_ms for s in samples[:tenth]]),
                     "last_tenth_median": med([s.cycle_ms for s in samples[-tenth:]])},
        "period_ms": {"first_tenth_median": med(periods[:ptenth]), "last_tenth_median": med(periods[-ptenth:])},
        "states_seen": sorted({s.state for s in samples}),
    }


def run_soak(config: Path, seconds: float, *, clients: int = 0, recording: Path | None = None,
             sample_s: float = 5.0, warmup_s: float = 10.0, progress: bool = True,
             on_sample: Callable[[Sample], None] | None = None) -> dict[str, Any]:
    """Soak the daemon of ``config`` (at full speed, optionally on ``recording``) for ``seconds``; the report."""
    replay: dict[str, Any] = {"fps": 0.0, "loop": True}  # fps 0: as fast as frames are read
    if recording is not None:
        replay["path"] = str(recording.resolve())
    overrides: dict[str, Any] = {"camera": {"replay": replay}}
    if clients:
        overrides["modbus"] = {"enabled": True}
    with tempfile.TemporaryDirectory(prefix="binpick-soak-") as tmp:
        cfg, status_port, modbus_port = derive_config(config, Path(tmp), overrides)
        daemon = Daemon(cfg, status_port)
        stop = threading.Event()
        plcs, log = [], None
        samples: list[Sample] = []
        last: dict[str, Any] = {}
        try:
            daemon.wait_for("ready")
            if clients:
                plcs, log = run_clients(modbus_port, clients, stop)
            t0 = time.monotonic()
            bar = tqdm(total=round(seconds), unit="s", desc="soak", disable=None if progress else True)
            next_at = t0 + warmup_s
            while (now := time.monotonic()) < t0 + seconds:
                if now >= next_at:
                    last = daemon.status()
                    sample = Sample(now - t0, int(last["cycle"]), daemon.rss_mib(),
                                    float(sum(last["timings_ms"].values())), str(last["state"]))
                    samples.append(sample)
                    bar.set_postfix(cycles=sample.cycle, fps=last["fps"], rss=f"{sample.rss_mib:.0f}MiB")
                    if on_sample is not None:
                        on_sample(sample)
                    next_at += sample_s
                bar.update(round(now - t0) - bar.n)
                time.sleep(min(0.5, max(0.0, next_at - time.monotonic())))
            last = daemon.status()
            samples.append(Sample(time.monotonic() - t0, int(last["cycle"]), daemon.rss_mib(),
                                  float(sum(last["timings_ms"].values())), str(last["state"])))
            bar.update(round(seconds) - bar.n)
            bar.close()
            duration = time.monotonic() - t0
        finally:
            stop.set()
            daemon.stop()
    plc = summarise(plcs, log) if log is not None else None
    cycles = samples[-1].cycle - samples[0].cycle if len(samples) > 1 else 0
    span = samples[-1].t_s - samples[0].t_s if len(samples) > 1 else 0.0
    problems = daemon.problems()
    return {
        "config": str(config), "recording": None if recording is None else str(recording),
        "duration_s": round(duration, 1), "warmup_s": warmup_s, "samples": len(samples),
        "cycles": int(last.get("cycle", 0)), "cycles_per_s": round(cycles / span, 2) if span > 0 else None,
        **summarise_samples(samples),
        "daemon_errors": len(problems), "daemon_error_lines": problems[:20],
        "faults": last.get("faults", {}), "final_state": last.get("state"),
        "modbus": plc,
        "exit_code": daemon.exit_code, "stop_s": round(daemon.stop_s or 0.0, 3),
        "series": [{"t_s": round(s.t_s, 1), "cycle": s.cycle, "rss_mib": round(s.rss_mib, 2),
                    "cycle_ms": round(s.cycle_ms, 2)} for s in samples],
    }


def verdict(report: dict[str, Any], max_growth_mib: float = 50.0) -> list[str]:
    """What is wrong with a soak report (empty: it passed)."""
    problems = []
    if report["daemon_errors"]:
        problems.append(f"{report['daemon_errors']} WARNING/ERROR lines in the daemon's log")
    if report["memory_mib"]["growth"] > max_growth_mib:
        problems.append(f"memory grew {report['memory_mib']['growth']} MiB (> {max_growth_mib})")
    plc = report["modbus"]
    if plc is not None and (plc["errors"] or plc["lost"] or plc["duplicates"] or plc["epochs_seen"] != 1):
        problems.append(f"modbus: {plc['errors']} errors, {plc['lost']} lost, {plc['duplicates']} duplicated, "
                        f"{plc['epochs_seen']} epochs")
    if report["exit_code"] != 0 or report["stop_s"] > 2.0:
        problems.append(f"stop: exit {report['exit_code']} after {report['stop_s']} s")
    return problems
