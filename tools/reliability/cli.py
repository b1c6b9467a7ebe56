"""Reliability suite (``binpick soak``): soak the daemon (default), run the fault matrix (--faults) or fuzz (--fuzz).

The soak runs the daemon of ``--config`` as a subprocess on its replay recording at full speed for ``--minutes``
with ``--modbus-clients`` PLC clients taking targets; the fault matrix applies each fault to its own daemon; the
fuzz sends random frames to the Modbus server and random input to the configuration and recording readers
(needs the dev extra). Everything runs on loopback; the JSON report is written atomically; exit 1 on failure.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from daemon.atomic import write_json_atomic
from daemon.config import ConfigError
from tools.cli import UsageError, int_at_least


def configure(parser: argparse.ArgumentParser) -> None:
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--faults", nargs="*", metavar="ROW", help="run the fault matrix (all rows, or those named)")
    mode.add_argument("--fuzz", action="store_true", help="fuzz the Modbus server and the config/recording readers")
    parser.add_argument("--config", default="config/demo.toml", help="the daemon's configuration (a replay camera)")
    parser.add_argument("--json", required=True, help="where to write the report")
    parser.add_argument("--minutes", type=float, default=20.0, help="soak duration (default 20)")
    parser.add_argument("--modbus-clients", type=int_at_least(0), default=0, help="PLC clients during the soak")
    parser.add_argument("--recording", help="soak on this recording instead of the config's (e.g. from binpick synth)")
    parser.add_argument("--sample-s", type=float, default=5.0, help="seconds between samples of the soak")
    parser.add_argument("--warmup-s", type=float, default=10.0, help="soak warm-up before the first sample")
    parser.add_argument("--frames", type=int_at_least(1), default=2000, help="Modbus fuzz frames")
    parser.add_argument("--examples", type=int_at_least(1), default=200, help="hypothesis examples per reader")


def main(args: argparse.Namespace) -> int:
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # clients' retries after the daemon stopped
    try:
        if args.fuzz:
            report, failed = _fuzz(args)
        elif args.faults is not None:
            report, failed = _faults(args)
        else:
            report, failed = _soak(args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_json_atomic(args.json, report)
    print(f"report: {args.json}{' — FAILED' if failed else ''}")
    return 1 if failed else 0


def _soak(args: argparse.Namespace) -> tuple[dict[str, Any], bool]:
    from tools.reliability.soak import run_soak, verdict

    report = run_soak(Path(args.config), args.minutes * 60.0, clients=args.modbus_clients,
                      recording=Path(args.recording) if args.recording else None, sample_s=args.sample_s,
                      warmup_s=args.warmup_s)
    report["problems"] = verdict(report)
    m, plc = report["memory_mib"], report["modbus"]
    print(f"{report['duration_s']:.0f} s, {report['cycles']} cycles ({report['cycles_per_s']}/s); memory "
          f"{m['start']} → {m['end']} MiB ({m['per_hour_fit']:+} MiB/h fit); cycle "
          f"{report['cycle_ms']['first_tenth_median']} → {report['cycle_ms']['last_tenth_median']} ms; "
          f"{report['daemon_errors']} warnings/errors; exit {report['exit_code']} in {report['stop_s']} s")
    if plc is not None:
        print(f"modbus: {plc['clients']} clients, {plc['reads']} reads, {plc['errors']} errors, "
              f"{plc['acknowledged']} targets acknowledged, {plc['lost']} lost, {plc['duplicates']} duplicated")
    for problem in report["problems"]:
        print(f"FAIL: {problem}")
    return report, bool(report["problems"])


def _faults(args: argparse.Namespace) -> tuple[dict[str, Any], bool]:
    from tools.reliability.faults import MATRIX, Row, run_matrix

    unknown = sorted(set(args.faults) - set(MATRIX))
    if unknown:
        raise UsageError(f"unknown rows {unknown}; rows: {', '.join(MATRIX)}")

    def show(row: Row) -> None:
        print(f"{'PASS' if row.passed else 'FAIL'}  {row.fault} ({row.seconds:.1f} s)\n      {row.observed}\n"
              f"      picks: {row.picks}", flush=True)

    rows = run_matrix(Path(args.config), args.faults or None, on_row=show)
    return {"config": args.config, "rows": rows}, not all(r["passed"] for r in rows)


def _fuzz(args: argparse.Namespace) -> tuple[dict[str, Any], bool]:
    from tools.reliability.modbus_fuzz import fuzz_modbus

    try:
        from tools.reliability.reader_fuzz import edge_sweep, fuzz_readers
    except ImportError as e:
        raise SystemExit(f"error: the reader fuzz needs hypothesis (pip install '.[dev]'): {e}") from None
    modbus = fuzz_modbus(args.frames).to_json()
    print(f"modbus: {modbus['frames']} frames, {len(modbus['failures'])} failures, "
          f"{modbus['health_checks']} health checks")
    readers = fuzz_readers(args.examples)
    for r in readers:
        print(f"{'PASS' if r['passed'] else 'FAIL'}  {r['reader']} ({r['examples']} examples)"
              + (f": {r['failure'][:300]}" if r["failure"] else ""))
    sweep = edge_sweep()
    print(f"edge-value sweep of recording.json and frame metadata: {len(sweep)} failures")
    for line in sweep:
        print(f"FAIL  {line}")
    failed = bool(modbus["failures"]) or not all(r["passed"] for r in readers) or bool(sweep)
    return {"modbus": modbus, "readers": readers, "edge_sweep_failures": sweep}, failed
