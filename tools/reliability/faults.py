"""The fault matrix: each fault applied to a daemon subprocess, with what was expected and what it did.

Every row starts its own daemon (free loopback ports, a temporary folder) on the configuration given, so rows
are independent. Where a PLC takes part, the acknowledged sequence numbers are checked for lost and duplicated
picks (:func:`tools.reliability.plc.check_acks`).
"""

from __future__ import annotations

import itertools
import signal
import socket
import struct
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from daemon.calibration import Calibration, RobotTransform, save_calibration
from daemon.recording import Recording
from daemon.states import State
from tools.reliability.daemon_proc import Daemon, derive_config, merge
from tools.reliability.plc import (
    AckLog,
    acknowledge,
    check_acks,
    connect,
    finish_pick,
    read_map,
    run_clients,
    summarise,
    wait_acks,
)

ROBOT = RobotTransform(R=((1, 0, 0), (0, -1, 0), (0, 0, -1)), t=(0.0, 0.0, 0.0))
"""A board → robot transform for the rows that need a robot calibration."""


@dataclass
class Row:
    """One fault: what should happen, what did, and the pick accounting where a PLC handshake took part."""

    fault: str
    expected: str
    observed: str = ""
    passed: bool = False
    picks: str = "n/a"
    seconds: float = 0.0


@dataclass
class Cell:
    """A daemon of the matrix with its folder and ports."""

    daemon: Daemon
    folder: Path
    modbus_port: int


CELL = {"camera": {"replay": {"fps": 20.0, "loop": True}}, "modbus": {"enabled": True}}
"""What every row's daemon has unless the row says otherwise: Modbus on, the replay looping at 20 fps."""


@contextmanager
def cell(source: Path, overrides: dict[str, Any], **daemon_kwargs: Any) -> Iterator[Cell]:
    """A daemon on ``source`` with :data:`CELL` and ``overrides``, stopped on exit."""
    with tempfile.TemporaryDirectory(prefix="binpick-fault-") as tmp:
        folder = Path(tmp)
        cfg, status_port, modbus_port = derive_config(source, folder, merge(CELL, overrides))
        daemon = Daemon(cfg, status_port, **daemon_kwargs)
        try:
            yield Cell(daemon, folder, modbus_port)
        finally:
            if daemon.exit_code is None:
                daemon.stop()


@contextmanager
def plc(c: Cell, count: int = 1) -> Iterator[tuple[AckLog, Callable[[], dict[str, Any]]]]:
    """Once the daemon is ready, PLC clients handling its targets; yields the ack log and a summary function."""
    c.daemon.wait_for("ready")
    stop = threading.Event()
    clients, log = run_clients(c.modbus_port, count, stop)
    result: dict[str, Any] = {}

    def report() -> dict[str, Any]:
        stop.set()
        result.update(summarise(clients, log))
        return result

    try:
        yield log, report
    finally:
        stop.set()


def picks_ok(p: dict[str, Any]) -> bool:
    """Targets were acknowledged, none lost, none duplicated."""
    return p["acknowledged"] > 0 and p["lost"] == 0 and p["duplicates"] == 0


def picks_text(p: dict[str, Any]) -> str:
    """The pick column: 'ok' or 'FAIL', with the figures."""
    return (f"{'ok' if picks_ok(p) else 'FAIL'}: {p['acknowledged']} acknowledged, {p['lost']} lost, "
            f"{p['duplicates']} duplicated")


def state_spans(daemon: Daemon, seconds: float, period_s: float = 0.05) -> list[tuple[str, float]]:
    """(state, how long it lasted) of every complete stretch of one state seen by polling for ``seconds``."""
    changes: list[tuple[float, str]] = []
    t0 = time.monotonic()
    while (now := time.monotonic()) < t0 + seconds:
        state = daemon.status()["state"]
        if not changes or changes[-1][1] != state:
            changes.append((now - t0, state))
        time.sleep(period_s)
    return [(s, t1 - t) for (t, s), (t1, _) in itertools.pairwise(changes[1:])]


def camera_disconnect(source: Path) -> Row:
    """The camera drops after every 40 frames (2 s at 20 fps) and is reopened 0.5 s later."""
    row = Row("camera disconnect (replay fault injection: after every 40 frames) with a PLC taking targets",
              "camera_fault within 1 s of the drop (ready lasts ≤ 3 s: 2 s of frames + 1 s), ready again within "
              "1 s of the 0.5 s reconnect delay, faults.camera counts each drop, PLC loses no pick")
    overrides = {"camera": {"reconnect_s": [0.5, 0.5]}}
    with cell(source, overrides, module=("tools.reliability.inject_camera",),
              extra_args=("--disconnect-after", "40")) as c, plc(c) as (_, report):
        spans = state_spans(c.daemon, 8.0)
        faults = c.daemon.status()["faults"]["camera"]
        p = report()
    ready = [d for s, d in spans if s == "ready"]
    down = [d for s, d in spans if s == "camera_fault"]
    row.observed = (f"{len(down)} complete camera_fault stretches of {_range(down)} s between ready stretches of "
                    f"{_range(ready)} s; other states: {sorted({s for s, _ in spans} - {'ready', 'camera_fault'})}; "
                    f"faults.camera = {faults}")
    row.picks = picks_text(p)
    row.passed = (len(down) >= 2 and len(ready) >= 1 and max(ready) <= 3.0 and max(down) <= 1.5
                  and faults >= len(down) and picks_ok(p))
    return row


def _range(values: list[float]) -> str:
    return f"{min(values):.2f}–{max(values):.2f}" if values else "-"


def robot_absent(source: Path) -> Row:
    """RTDE enabled towards an address where no controller answers."""
    row = Row("robot absent (RTDE on, no controller at 127.0.0.9)",
              "state robot_disconnected with the robot named, Modbus state 7, no target handed out")
    with tempfile.TemporaryDirectory() as tmp:
        cal = save_calibration(Calibration(robot=ROBOT), Path(tmp) / "calibration.json")
        overrides = {"calibration": {"path": str(cal)},
                     "rtde": {"enabled": True, "host": "127.0.0.9", "timeout_s": 0.5, "restart_s": 0.5}}
        with cell(source, overrides) as c:
            status = c.daemon.wait_for("robot_disconnected", timeout_s=30)
            time.sleep(2.0)  # a couple of seconds of cycles: still nothing handed out
            client = connect(c.modbus_port)
            m = read_map(client)
            client.close()
            status = c.daemon.status()
    row.observed = (f"state {status['state']} ({status['message']!r}); Modbus state {m['state']:.0f}, target_seq "
                    f"{m['target_seq']:.0f}, robot_frame {m['robot_frame']:.0f}")
    row.picks = f"{'ok' if m['target_seq'] == 0 else 'FAIL'}: no target handed out while the robot is absent"
    row.passed = (status["state"] == "robot_disconnected" and "robot 127.0.0.9 not connected" in status["message"]
                  and m["state"] == State.ROBOT_DISCONNECTED and m["target_seq"] == 0)
    return row


def _drop(client: Any) -> None:
    """Vanish like a PLC whose cable is pulled: reset the connection (SO_LINGER 0), no orderly close."""
    sock = client.socket
    if sock is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    client.close()


def _offered(port: int, timeout_s: float = 10.0) -> dict[str, float]:
    """The map once a target is offered (status 1)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        client = connect(port)
        m = read_map(client)
        client.close()
        if m["target_status"] == 1 and m["state"] == State.READY:
            return m
        time.sleep(0.05)
    raise RuntimeError("no target offered")


def plc_disconnect(source: Path) -> Row:
    """The PLC drops after reading a target, and again after acknowledging one; it reconnects each time."""
    row = Row("PLC disconnect mid-handshake (reset after reading a target, and after acknowledging it)",
              "after reconnecting the same target (seq, position) is still offered, then still acknowledged; "
              "the next target has the next seq")
    with cell(source, {}) as c:
        c.daemon.wait_for("ready")
        first = _offered(c.modbus_port)
        client = connect(c.modbus_port)
        read_map(client)
        _drop(client)  # read the target, vanished before acknowledging it
        c.daemon.wait_cycles(20)
        client = connect(c.modbus_port)
        again = read_map(client)
        acknowledge(client, int(again["target_seq"]))
        _drop(client)  # acknowledged, vanished before pick_done
        c.daemon.wait_cycles(20)
        client = connect(c.modbus_port)
        acked = read_map(client)
        finish_pick(client, int(acked["command_done"]))
        client.close()
        following = _offered(c.modbus_port)
    same = all(again[k] == first[k] for k in ("target_seq", "target_x", "target_y", "target_yaw"))
    kept = acked["target_seq"] == first["target_seq"] and acked["target_status"] == 2
    seqs = [int(first["target_seq"]), int(following["target_seq"])]
    p = check_acks(seqs, first=seqs[0])
    row.observed = (f"offered seq {first['target_seq']:.0f}; after drop 1: seq {again['target_seq']:.0f} status "
                    f"{again['target_status']:.0f} ({'same' if same else 'DIFFERENT'} target); after drop 2: seq "
                    f"{acked['target_seq']:.0f} status {acked['target_status']:.0f}; next target seq "
                    f"{following['target_seq']:.0f}")
    row.picks = picks_text(p)
    row.passed = same and again["target_status"] == 1 and kept and picks_ok(p)
    return row


def snapshot_disk_full(source: Path, limit_bytes: int = 32 * 1024) -> Row:
    """Snapshots every 5 cycles into a folder where no file may grow beyond ``limit_bytes`` (RLIMIT_FSIZE)."""
    row = Row(f"disk full for snapshots (every 5 cycles; writes fail beyond {limit_bytes // 1024} KiB)",
              "each failed snapshot logged and counted in faults.snapshot; cycles go on in state ready; no "
              "half-written frame or temporary file left; PLC loses no pick")
    with tempfile.TemporaryDirectory() as tmp:
        snaps = Path(tmp) / "snaps"
        overrides = {"snapshots": {"dir": str(snaps), "every_n_cycles": 5}}
        with cell(source, overrides, file_size_limit=limit_bytes) as c, plc(c) as (log, report):
            before = c.daemon.status()
            wait_acks(log, 3, timeout_s=10.0)
            status = c.daemon.wait_cycles(30)
            p = report()
            logged = c.daemon.logged("not saved:")
        folders = [f for f in snaps.iterdir() if f.is_dir()] if snaps.is_dir() else []
        frames = sum(len(Recording(f)) for f in folders if (f / "recording.json").is_file())
        leftovers = [f.name for f in snaps.rglob("*.tmp")] if snaps.is_dir() else []
    failures = status["faults"]["snapshot"]
    row.observed = (f"{failures} snapshots failed (logged: {logged}) over {status['cycle'] - before['cycle']} "
                    f"cycles, state {status['state']}; {frames} frames readable in {len(folders)} snapshot folders, "
                    f"{len(leftovers)} temporary files left")
    row.picks = picks_text(p)
    row.passed = failures >= 5 and logged and status["state"] == "ready" and frames == 0 and not leftovers \
        and picks_ok(p)
    return row


def sigterm_mid_cycle(source: Path, repeats: int = 3) -> Row:
    """SIGTERM while cycling at full speed with two PLC clients connected, ``repeats`` times."""
    row = Row(f"SIGTERM mid-cycle (full speed, 2 PLC clients connected; {repeats} runs)",
              "exit code 0 within 2 s, 'stopped' logged, every time")
    results, picks = [], []
    for i in range(repeats):
        with cell(source, {"camera": {"replay": {"fps": 0.0}}}) as c, plc(c, 2) as (log, report):
            wait_acks(log, 2, timeout_s=10.0)
            c.daemon.wait_cycles(5)
            time.sleep(0.013 * i)  # a different point of the cycle each run
            code = c.daemon.stop()
            results.append((code, c.daemon.stop_s or 0.0, c.daemon.logged("stopped")))
            picks.append(report())
    worst = max(s for _, s, _ in results)
    row.observed = f"exit codes {[r[0] for r in results]}, stop times up to {worst:.2f} s, 'stopped' logged " \
                   f"{sum(r[2] for r in results)}/{repeats}"
    total = {k: sum(p[k] for p in picks) for k in ("acknowledged", "lost", "duplicates")}
    row.picks = picks_text(total)
    row.passed = all(code == 0 and s <= 2.0 and ok for code, s, ok in results) and picks_ok(total)
    return row


CORRUPTIONS: dict[str, tuple[str, Callable[[Path], None]]] = {
    "truncated": ("truncated JSON", lambda p: p.write_text(p.read_text()[: len(p.read_text()) // 2])),
    "rotation": ("robot.R not a rotation", lambda p: p.write_text(p.read_text().replace("-1", "-2", 1))),
}
"""Damaged calibration files by name: (description, how the file is damaged)."""


def corrupt_calibration_at_start(source: Path, kind: str) -> Row:
    """The calibration file is damaged before the daemon starts."""
    what, damage = CORRUPTIONS[kind]
    row = Row(f"corrupt calibration at start ({what})",
              "exit code 1 before READY, the message names the file; the status page never served")
    with tempfile.TemporaryDirectory() as tmp:
        cal = save_calibration(Calibration(robot=ROBOT), Path(tmp) / "calibration.json")
        damage(cal)
        with cell(source, {"calibration": {"path": str(cal)}}) as c:
            code = c.daemon.wait_exit(60)
            message = next((ln for ln in c.daemon.lines if "cannot start" in ln), "")
            served = any("ready" in ln.lower() for ln in c.daemon.lines)
    row.observed = f"exit code {code}: {message!r}; ready logged: {served}"
    row.passed = code == 1 and str(cal) in message and not served
    return row


def corrupt_calibration_on_sighup(source: Path) -> Row:
    """A damaged calibration arrives with SIGHUP; then a good one (without robot) does."""
    row = Row("corrupt calibration on SIGHUP, then a good one",
              "the damaged file is refused and logged, the previous calibration kept (Modbus robot_frame stays 1), "
              "cycles go on in ready; the good one is then taken (robot_frame 0); PLC loses no pick")
    with tempfile.TemporaryDirectory() as tmp:
        cal = save_calibration(Calibration(robot=ROBOT), Path(tmp) / "calibration.json")
        with cell(source, {"calibration": {"path": str(cal)}}) as c, plc(c) as (log, report):
            wait_acks(log, 2, timeout_s=10.0)
            client = connect(c.modbus_port)
            frame_before = read_map(client)["robot_frame"]
            cal.write_text('{"format": "binpick-calibration/1", "robot": {"R": [[1, 0]]')
            c.daemon.signal(signal.SIGHUP)
            refused = _wait_log(c.daemon, "calibration reload failed, keeping the previous one")
            status = c.daemon.wait_cycles(10)
            frame_kept = read_map(client)["robot_frame"]
            save_calibration(Calibration(), cal)
            c.daemon.signal(signal.SIGHUP)
            reloaded = _wait_log(c.daemon, "calibration reloaded")
            time.sleep(0.2)
            frame_after = read_map(client)["robot_frame"]
            client.close()
            wait_acks(log, len(log.seqs) + 2, timeout_s=10.0)
            p = report()
    row.observed = (f"robot_frame {frame_before:.0f} → damaged file: refused {refused}, state {status['state']}, "
                    f"robot_frame {frame_kept:.0f} → good file: reloaded {reloaded}, robot_frame {frame_after:.0f}")
    row.picks = picks_text(p)
    row.passed = (frame_before == 1 and refused and status["state"] == "ready" and frame_kept == 1 and reloaded
                  and frame_after == 0 and picks_ok(p))
    return row


def _wait_log(daemon: Daemon, fragment: str, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if daemon.logged(fragment):
            return True
        time.sleep(0.05)
    return False


MATRIX: dict[str, Callable[[Path], Row]] = {
    "camera": camera_disconnect,
    "robot": robot_absent,
    "plc": plc_disconnect,
    "disk": snapshot_disk_full,
    "sigterm": sigterm_mid_cycle,
    **{f"calibration-start-{kind}": (lambda s, k=kind: corrupt_calibration_at_start(s, k)) for kind in CORRUPTIONS},
    "calibration-sighup": corrupt_calibration_on_sighup,
}
"""Every row by name, in the order the matrix runs them."""


def run_row(name: str, source: Path) -> Row:
    """One row; an exception is a failed row with the error as the observation, never an aborted matrix."""
    t0 = time.monotonic()
    try:
        row = MATRIX[name](source)
    except Exception as e:
        row = Row(name, "(see the row's function)", f"{type(e).__name__}: {e}", False)
    row.seconds = round(time.monotonic() - t0, 1)
    return row


def run_matrix(source: Path, names: list[str] | None = None,
               on_row: Callable[[Row], None] | None = None) -> list[dict[str, Any]]:
    """Run the rows ``names`` (all by default) in order; their results as JSON-able dicts."""
    rows = []
    for name in names or list(MATRIX):
        row = run_row(name, source)
        if on_row is not None:
            on_row(row)
        rows.append(asdict(row))
    return rows
