"""The daemon end to end: as a subprocess on a generated recording (targets vs ground truth, SIGTERM), start-up
failures, and its fault handling in-process (camera lost, marker hidden, markers moved, depth missing)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.chromium import run_chromium
from helpers.env import PROJECT_ROOT
from helpers.processes import free_port, sigterm
from pymodbus.client import ModbusTcpClient

from daemon.calibration import Calibration, MarkerBaseline, RobotTransform, save_calibration
from daemon.camera.replay import ReplayCamera, ReplayFaults
from daemon.config import load_config
from daemon.geometry.rbox import rbox_to_corners
from daemon.markers import MarkerDetector, marker_centres
from daemon.projection import roi_to_image
from daemon.publish import registers as reg
from daemon.reasons import Reason
from daemon.recording import Recording
from daemon.service import Service
from daemon.states import State
from tools.reliability.daemon_proc import derive_config
from tools.synth.generate import generate

MODEL = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"




@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("daemon") / "rec"
    generate(out, 1, seed=77, preset="paper", progress=False)  # one frame, replayed in a loop
    return out


def write_config(folder: Path, recording: Path, port: int, extra: str = "", fps: float = 10.0) -> Path:
    cfg = folder / "cell.toml"
    cfg.write_text(f'[camera.replay]\npath = "{recording}"\nfps = {fps}\n[detector]\nmodel = "{MODEL}"\n'
                   f'[status]\nport = {port}\n{extra}')
    return cfg


def get_json(port: int, path: str) -> object:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=2) as r:
        return json.loads(r.read())


def start(cfg: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "daemon", "--config", str(cfg)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def wait_for(proc: subprocess.Popen[str], port: int, state: str, timeout_s: float = 40.0) -> dict:
    """The status once ``state`` is reached, checking that the daemon answering is ``proc`` (its pid), not another
    listener on the port."""
    deadline = time.monotonic() + timeout_s
    last: dict = {}
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            last = get_json(port, "/api/status")  # type: ignore[assignment]
        except OSError:
            time.sleep(0.2)
            continue
        assert last.get("pid") == proc.pid, f"port {port} is answered by another process: {last}"
        if last.get("state") == state:
            return last
        time.sleep(0.2)
    raise AssertionError(f"state {state!r} not reached (exit code {proc.poll()}): last status {last}")


@pytest.fixture(scope="module")
def daemon_run(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The daemon as a subprocess on the recording: its published targets, then SIGTERM."""
    port, modbus_port = free_port(), free_port()
    proc = start(write_config(tmp_path_factory.mktemp("run"), scene, port,
                              f"[modbus]\nenabled = true\nport = {modbus_port}\n"))
    try:
        status = wait_for(proc, port, "ready")
        targets = [t for t in get_json(port, "/api/targets") if t["pickable"]]  # type: ignore[union-attr,index]
        time.sleep(0.3)  # a cycle later the first target is on the registers too
        client = ModbusTcpClient("127.0.0.1", port=modbus_port, timeout=2)
        assert client.connect()
        registers = client.read_holding_registers(0, count=reg.MAP_SIZE, device_id=1).registers
        client.close()
        mbpoll = shutil.which("mbpoll")
        mbpoll_out = subprocess.run([mbpoll, "-m", "tcp", "-a", "1", "-r", "13", "-c", "1", "-t", "4", "-1",
                                     "-p", str(modbus_port), "127.0.0.1"], capture_output=True, text=True,
                                    timeout=20).stdout if mbpoll else None
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/snapshot.jpg", timeout=2) as r:
            snapshot_type = r.headers["Content-Type"]
        chromium, page = shutil.which("chromium"), {}
        if chromium:  # the technician's view of this very daemon
            folder = tmp_path_factory.mktemp("chromium")
            page["dom"] = run_chromium(chromium, folder, f"http://127.0.0.1:{port}/", "--dump-dom").stdout
            page["png"] = folder / "status.png"
            run_chromium(chromium, folder, f"http://127.0.0.1:{port}/", f"--screenshot={page['png']}")
    finally:
        code, stopped_in, err = sigterm(proc)
    truth = [o for f in Recording(scene) for o in f.objects if not o.difficult]
    pairs = []
    for t in targets:  # type: ignore[union-attr]
        best = min(truth, key=lambda o: np.linalg.norm(np.subtract(t["position_mm"], o.position_mm)))
        d = abs(t["yaw_deg"] - best.yaw_deg) % 180
        pairs.append((float(np.linalg.norm(np.subtract(t["position_mm"], best.position_mm))), min(d, 180 - d)))
    return {"code": code, "stopped_in": stopped_in, "stderr": err, "pairs": pairs, "snapshot": snapshot_type,
            "page": page, "registers": reg.decode_block(registers), "mbpoll": mbpoll_out, "truth": truth,
            "targets": targets, "status": status}


def test_the_plc_reads_a_true_target_over_modbus(daemon_run: dict) -> None:
    r = daemon_run["registers"]
    assert r["protocol_version"] == reg.PROTOCOL_VERSION and r["state"] == int(State.READY)
    assert r["target_seq"] != 0 and r["target_status"] == 1  # offered, waiting for the PLC's ack
    position = (r["target_x"], r["target_y"], r["target_h"])
    err = min(np.linalg.norm(np.subtract(position, o.position_mm)) for o in daemon_run["truth"])
    assert err <= 5.0, (position, err)


def test_the_plcs_class_id_is_the_cards_class_listed_on_the_status_api(daemon_run: dict) -> None:
    """The class id on Modbus numbers the model card's classes from 1; /api/status names each id, and
    /api/targets gives each target's id and name."""
    names = {c["id"]: c["name"] for c in daemon_run["status"]["classes"]}
    assert names == {1: "pen"}  # the shipped model's card: classes ["pen"]
    assert daemon_run["registers"]["target_class"] in names
    assert daemon_run["targets"] and all(names[t["class_id"]] == t["class"] for t in daemon_run["targets"])


def test_every_target_carries_its_tilt_in_the_api_and_on_modbus(daemon_run: dict) -> None:
    """/api/targets gives each object's tilt (°) and whether the depth could tell it; the PLC reads the offered
    target's tilt and that flag in the registers appended for them."""
    targets = daemon_run["targets"]
    assert targets and all({"tilt_deg", "tilt_low_confidence"} <= t.keys() for t in targets), targets
    assert all(isinstance(t["tilt_deg"], float) and -90 < t["tilt_deg"] < 90 for t in targets)
    assert all(isinstance(t["tilt_low_confidence"], bool) for t in targets)
    assert all(t["tilt_deg"] == 0 for t in targets if t["tilt_low_confidence"])  # unsure: 0, not a guess
    assert any(not t["tilt_low_confidence"] for t in targets)  # the demo's depth bears out most tilts
    r = daemon_run["registers"]
    assert -90 < r["target_tilt"] < 90 and r["target_tilt_low_confidence"] in (0, 1)


def test_mbpoll_sees_the_target_sequence_number(daemon_run: dict, require_tool: Callable[[str], str]) -> None:
    require_tool("mbpoll")
    line = next(ln for ln in daemon_run["mbpoll"].splitlines() if ln.strip().startswith("[13]:"))
    assert int(line.split(":")[1].split()[0]) == daemon_run["registers"]["target_seq"] != 0


@pytest.mark.slow
def test_status_page_of_the_running_daemon_in_chromium(daemon_run: dict, require_tool: Callable[[str], str]) -> None:
    require_tool("chromium")
    dom = daemon_run["page"]["dom"]
    assert re.search(r'<span id="state" class="ok">ready</span>', dom), dom[:2000]
    assert re.search(r'<img[^>]* src="/snapshot\.jpg\?t=\d+"', dom), "annotated frame not shown"
    picks = re.search(r'<table id="targets">(.*?)</table>', dom, re.S)
    assert picks and "<th" in picks[1] and ">tilt_deg</th>" in picks[1], dom[:3000]  # each target's tilt
    image = cv2.imread(str(daemon_run["page"]["png"]), cv2.IMREAD_COLOR)
    assert image is not None and len(np.unique(image.reshape(-1, 3), axis=0)) > 200


def test_daemon_publishes_targets_and_stops_on_sigterm(daemon_run: dict) -> None:
    assert daemon_run["code"] == 0 and daemon_run["stopped_in"] <= 2.0, daemon_run["stderr"]
    assert "READY" in daemon_run["stderr"] and "stopped" in daemon_run["stderr"]
    assert daemon_run["snapshot"] == "image/jpeg"
    assert len(daemon_run["pairs"]) >= 2
    assert sum(err <= 5.0 for err, _ in daemon_run["pairs"]) >= 2  # most targets are real pens, where they are


def test_daemon_targets_match_the_ground_truth_within_5_mm_and_2_degrees(daemon_run: dict) -> None:
    """Every published target is a real pen of the recording, placed within 5 mm and 2° (nearest ground truth)."""
    assert len(daemon_run["pairs"]) >= 2
    assert all(err <= 5.0 and yaw <= 2.0 for err, yaw in daemon_run["pairs"]), daemon_run["pairs"]


def test_why_nothing_is_pickable_is_shown_in_the_api_the_page_and_on_modbus(
        scene: Path, tmp_path: Path, require_tool: Callable[[str], str]) -> None:
    """Pens in the bin but a score nobody reaches: every object is listed in /api/targets as not pickable with the
    reason "score", the status page lists them with it, and a PLC reads their count and reason code 1."""
    chromium = require_tool("chromium")
    port, modbus_port = free_port(), free_port()
    proc = start(write_config(tmp_path, scene, port, "[picking]\nmin_score = 0.99\n"
                              f"[modbus]\nenabled = true\nport = {modbus_port}\n"))
    try:
        status = wait_for(proc, port, "none_pickable")
        objects = get_json(port, "/api/targets")
        assert isinstance(objects, list) and len(objects) >= 2, objects
        assert all((o["pickable"], o["reason"], o["reason_code"], o["rank"]) == (False, "score", 1, None)
                   for o in objects), objects
        assert all(o["score"] < 0.99 for o in objects)
        client = ModbusTcpClient("127.0.0.1", port=modbus_port, timeout=2)
        assert client.connect()
        m = reg.decode_block(client.read_holding_registers(0, count=reg.MAP_SIZE, device_id=1).registers)
        client.close()
        assert (m["state"], m["pickable"], m["not_pickable_reason"]) == (State.NONE_PICKABLE, 0, 1)
        assert m["not_pickable"] == m["seen"] == len(objects)
        dom = run_chromium(chromium, tmp_path, f"http://127.0.0.1:{port}/", "--dump-dom").stdout
    finally:
        code, _, err = sigterm(proc)
    assert code == 0, err
    assert f"0 of {len(objects)} objects pickable" in status["message"]
    left_out = re.search(r'<table id="rejected">(.*?)</table>', dom, re.S)
    assert left_out is not None, dom[:3000]
    assert left_out[1].count('<td class="bad">score</td>') == len(objects), left_out[1]
    assert re.search(r'<table id="targets">.*no targets.*?</table>', dom, re.S)


def test_the_reach_is_checked_in_the_robot_base_of_the_loaded_calibration(scene: Path, tmp_path: Path) -> None:
    """With the robot base 2 m from the bin, a UR3's 500 mm reach leaves every pen out; without the reach rule the
    same frame has targets."""
    cal = save_calibration(Calibration(robot=RobotTransform(R=((1, 0, 0), (0, -1, 0), (0, 0, -1)),
                                                            t=(-2000.0, 0.0, 0.0))), tmp_path / "calibration.json")
    frame = Recording(scene).read(0)
    far = _service(tmp_path, scene, f'[calibration]\npath = "{cal}"\n[picking]\nreach_mm = 500.0\n')
    cycle = far.process(frame.color, frame.depth, frame.K, 0.0)
    assert cycle.state is State.NONE_PICKABLE and cycle.targets == [] and cycle.rejected
    assert {t.reason for t in cycle.rejected} == {Reason.OUT_OF_REACH}
    assert (cycle.not_pickable, cycle.not_pickable_reason) == (cycle.seen, int(Reason.OUT_OF_REACH))
    near = _service(tmp_path, scene, f'[calibration]\npath = "{cal}"\n')
    assert near.process(frame.color, frame.depth, frame.K, 0.0).targets


def test_missing_model_fails_before_ready(scene: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "cell.toml"
    cfg.write_text(f'[camera.replay]\npath = "{scene}"\n[detector]\nmodel = "{tmp_path / "none.onnx"}"\n')
    proc = subprocess.run([sys.executable, "-m", "daemon", "--config", str(cfg)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 1 and "model file missing" in proc.stderr and "ready" not in proc.stderr.lower()


def test_malformed_config_names_file_and_key(tmp_path: Path) -> None:
    cfg = tmp_path / "cell.toml"
    cfg.write_text('[picking]\norder = "fastest"\n')
    proc = subprocess.run([sys.executable, "-m", "daemon", "--config", str(cfg)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and f"{cfg}: picking.order: expected one of" in proc.stderr


def _service(tmp_path: Path, scene: Path, extra: str = "", factory=None) -> Service:
    config = load_config(write_config(tmp_path, scene, free_port(), extra))
    return Service(config, camera_factory=factory)


def test_camera_disconnect_is_reported_within_a_second_and_recovers(scene: Path, tmp_path: Path) -> None:
    service = _service(tmp_path, scene, "[camera]\nreconnect_s = [1.0, 1.0]\n",
                       factory=lambda: ReplayCamera(scene, fps=20, faults=ReplayFaults(disconnect_after=6)))
    runner = threading.Thread(target=service.run, daemon=True)
    runner.start()
    try:
        deadline = time.monotonic() + 20
        seen_fault = last_ready = None
        while time.monotonic() < deadline:
            now = time.monotonic()
            if service.state is State.READY and seen_fault is None:
                last_ready = now
            if service.state is State.CAMERA_FAULT and seen_fault is None:
                seen_fault = now
            if seen_fault and service.state is State.READY:
                break
            time.sleep(0.01)
        assert seen_fault is not None and last_ready is not None, "camera fault never reported"
        assert seen_fault - last_ready <= 1.0  # frames came every 50 ms until the disconnect
        assert service.state is State.READY, "targets did not resume after the reconnect"
        assert service.faults()["camera"] >= 1
    finally:
        service.stop()
        runner.join(5)


def test_healthz_is_503_during_a_camera_fault_and_200_when_ready(scene: Path, tmp_path: Path) -> None:
    """/healthz read with a real HTTP client while the daemon loses its camera and gets it back."""
    port = free_port()
    config = load_config(write_config(tmp_path, scene, port, "[camera]\nreconnect_s = [1.0, 1.0]\n"))
    service = Service(config, camera_factory=lambda: ReplayCamera(scene, fps=20,
                                                                  faults=ReplayFaults(disconnect_after=10)))
    service.start_status_page()
    runner = threading.Thread(target=service.run, daemon=True)
    runner.start()

    def health() -> tuple[int, str]:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                return r.status, r.read().decode()
        except urllib.error.HTTPError as e:
            with e:
                return e.code, e.read().decode()
        except OSError:
            return 0, ""

    try:
        bodies: list[tuple[int, str]] = []
        wanted = [(200, "ok ready"), (503, "unhealthy camera_fault: camera lost"), (200, "ok ")]  # in this order
        deadline = time.monotonic() + 20
        while wanted and time.monotonic() < deadline:
            code, body = health()
            bodies.append((code, body))
            if code == wanted[0][0] and body.startswith(wanted[0][1]):
                wanted.pop(0)
            time.sleep(0.05)
        assert not wanted, f"not seen: {wanted}; answers: {sorted(set(bodies))}"
    finally:
        service.stop()
        runner.join(5)


def test_hidden_marker_still_publishes_and_moved_markers_report_drift(scene: Path, tmp_path: Path) -> None:
    rec = Recording(scene)
    frame = rec.read(0)
    corners = MarkerDetector(rec.info.board).detect(frame.color)
    cal = tmp_path / "calibration.json"
    save_calibration(Calibration(MarkerBaseline({i: tuple(c) for i, c in marker_centres(corners).items()},
                                                (640, 480))), cal)
    service = _service(tmp_path, scene, f'[calibration]\npath = "{cal}"\n')
    assert service.process(frame.color, frame.depth, frame.K, 0.0).state is State.READY
    hidden = frame.color.copy()
    quad = corners[1].astype(np.int32)
    cv2.fillConvexPoly(hidden, quad, (60, 60, 60))  # the robot arm over marker 1
    cycle = service.process(hidden, frame.depth, frame.K, 0.0)
    assert cycle.state is State.READY and cycle.targets and "hidden" in cycle.message
    bumped = cv2.warpAffine(frame.color, np.float32([[1, 0, 6], [0, 1, 2]]), (640, 480))  # camera knocked
    cycle = service.process(bumped, frame.depth, frame.K, 0.0)
    assert cycle.state is State.DRIFT and cycle.targets == []


def test_missing_depth_over_an_object_gives_a_low_confidence_target(scene: Path, tmp_path: Path) -> None:
    rec = Recording(scene)
    frame = rec.read(0)
    first = _service(tmp_path, scene).process(frame.color, frame.depth, frame.K, 0.0)
    assert first.targets and not any(t.low_confidence for t in first.targets)
    lowest = first.targets[-1]  # highest first: the last one lies lowest, on the floor
    service = _service(tmp_path, scene, f"[pose]\npart_top_height_mm = {lowest.position_mm[2]:.1f}\n")
    result = service.perception.process(frame.color, frame.depth, frame.K)
    outline = roi_to_image(np.linalg.inv(result.view.H), rbox_to_corners(lowest.rbox_roi))
    holed = frame.depth.copy()
    cv2.fillConvexPoly(holed, np.rint(outline).astype(np.int32), 0)
    cycle = service.process(frame.color, holed, frame.K, 0.0)
    flagged = [t for t in cycle.targets if t.low_confidence]
    assert len(flagged) == 1 and flagged[0].position_mm[2] == pytest.approx(lowest.position_mm[2], abs=0.1)
    assert np.linalg.norm(np.subtract(flagged[0].position_mm[:2], lowest.position_mm[:2])) < 3.0


def test_snapshots_replay_to_the_same_targets_and_are_bounded(scene: Path, tmp_path: Path) -> None:
    snaps = tmp_path / "snaps"
    service = _service(tmp_path, scene, f'[snapshots]\ndir = "{snaps}"\nkeep = 2\n')
    frame = Recording(scene).read(0)
    written = []
    for _ in range(4):
        service.snapshots.request()
        cycle = service.process(frame.color, frame.depth, frame.K, 0.0)
        written.append(service.snapshots.after_cycle(cycle.number, cycle.state.name, frame.color, frame.depth,
                                                     frame.K, {"targets": [t.to_json() for t in cycle.targets]}))
    assert len([p for p in snaps.iterdir() if p.is_dir()]) <= 2
    latest = written[-1]
    again = Service(load_config(write_config(tmp_path, latest, free_port())))
    replayed = Recording(latest).read(0)
    assert replayed.extra["binpick_snapshot"]["reason"] == "request"
    result = again.process(replayed.color, replayed.depth, replayed.K, 0.0)
    assert [t.to_json() for t in result.targets] == replayed.extra["binpick_snapshot"]["targets"]


def test_a_failing_snapshot_disk_loses_the_snapshot_not_the_cycle(scene: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    service = _service(tmp_path, scene, f'[snapshots]\ndir = "{blocker / "snaps"}"\n')
    frame = Recording(scene).read(0)
    service.snapshots.request()
    cycle = service.process(frame.color, frame.depth, frame.K, 0.0)
    assert service.snapshots.after_cycle(cycle.number, cycle.state.name, frame.color, frame.depth, frame.K,
                                         {}) is None
    assert service.faults()["snapshot"] == 1 and cycle.state is State.READY


def test_the_demo_config_runs_serves_modbus_and_stops_cleanly(require_tool: Callable[[str], str],
                                                               tmp_path: Path) -> None:
    """The README's run command (`make demo` = the daemon on config/demo.toml): READY, mbpoll sees a target."""
    mbpoll = require_tool("mbpoll")
    cfg, port, modbus_port = derive_config(PROJECT_ROOT / "config" / "demo.toml", tmp_path)  # on free ports
    proc = start(cfg)
    try:
        wait_for(proc, port, "ready")
        deadline, seq = time.monotonic() + 10, 0
        while seq == 0 and time.monotonic() < deadline:
            out = subprocess.run([mbpoll, "-m", "tcp", "-a", "1", "-r", "13", "-c", "1", "-t", "4", "-1",
                                  "-p", str(modbus_port), "127.0.0.1"], capture_output=True, text=True,
                                 timeout=20).stdout
            seq = int(next(ln for ln in out.splitlines() if ln.strip().startswith("[13]:")).split(":")[1].split()[0])
        assert seq != 0
    finally:
        code, stopped_in, _ = sigterm(proc)
    assert code == 0 and stopped_in <= 2.0


def test_on_demand_mode_detects_once_per_trigger_on_a_later_frame(scene: Path, tmp_path: Path) -> None:
    service = _service(tmp_path, scene, '[trigger]\nmode = "on_demand"\n')
    cycles: list[float] = []
    service.listeners.append(lambda c: cycles.append(time.monotonic()))
    runner = threading.Thread(target=service.run, daemon=True)
    runner.start()
    try:
        time.sleep(1.0)
        assert cycles == []  # no trigger, no cycle
        pressed = time.monotonic()
        service.trigger()
        deadline = time.monotonic() + 5
        while not cycles and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)
        assert len(cycles) == 1 and cycles[0] > pressed
    finally:
        service.stop()
        runner.join(5)


def test_an_absent_robot_is_reported_and_no_target_is_handed_out(scene: Path, tmp_path: Path) -> None:
    """RTDE on but no controller: state ROBOT_DISCONNECTED on the status page and the Modbus state register,
    targets computed but not offered; the robot-frame registers say the cell is calibrated."""
    cal = save_calibration(Calibration(robot=RobotTransform(R=((1, 0, 0), (0, -1, 0), (0, 0, -1)), t=(0, 0, 0))),
                           tmp_path / "calibration.json")
    port, modbus_port = free_port(), free_port()
    proc = start(write_config(tmp_path, scene, port, f'[calibration]\npath = "{cal}"\n'
                              '[rtde]\nenabled = true\nhost = "127.0.0.9"\ntimeout_s = 0.5\nrestart_s = 0.5\n'
                              f"[modbus]\nenabled = true\nport = {modbus_port}\n"))
    try:
        status = wait_for(proc, port, "robot_disconnected")
        assert "robot 127.0.0.9 not connected" in status["message"]
        assert any(t["pickable"] for t in get_json(port, "/api/targets"))  # type: ignore[union-attr,index]
        client = ModbusTcpClient("127.0.0.1", port=modbus_port, timeout=2)
        assert client.connect()
        m = reg.decode_block(client.read_holding_registers(0, count=reg.MAP_SIZE, device_id=1).registers)
        client.close()
        assert (m["state"], m["target_seq"], m["robot_frame"]) == (State.ROBOT_DISCONNECTED, 0, 1)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0


def test_rtde_without_the_robot_calibration_fails_before_ready(scene: Path, tmp_path: Path) -> None:
    cfg = write_config(tmp_path, scene, free_port(), "[rtde]\nenabled = true\n")
    proc = subprocess.run([sys.executable, "-m", "daemon", "--config", str(cfg)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 1 and "RTDE needs the board → robot transform" in proc.stderr
    assert "ready" not in proc.stderr.lower()


# --- start-up: signals at any moment, addresses taken ------------------------------------------------------


def catches_sigterm(pid: int) -> bool:
    """The kernel's view of the process: SIGTERM has a handler (``SigCgt`` in /proc/PID/status)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = next(int(ln.split()[1], 16) for ln in status.splitlines() if ln.startswith("SigCgt:"))
    return bool(caught >> (signal.SIGTERM - 1) & 1)


class Start:
    """One daemon start on ``scene`` with ports and an sd_notify socket of its own (an earlier start may still be
    stopping): signals at chosen moments, then its outcome."""

    def __init__(self, scene: Path, folder: Path, extra: str = "") -> None:
        folder.mkdir()
        cfg = write_config(folder, scene, free_port(), f"[modbus]\nenabled = true\nport = {free_port()}\n{extra}")
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(str(folder / "notify.sock"))
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "daemon", "--config", str(cfg)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1",
                                          "NOTIFY_SOCKET": str(folder / "notify.sock")})
        self.lines: list[str] = []
        self.messages: list[str] = []
        """sd_notify messages received."""
        self.sent: list[float] = []
        """When each signal was sent, seconds after the start."""

    def catchable(self) -> Start:
        """Wait for the first moment the process has a SIGTERM handler: before it, the interpreter itself is
        starting (~20 ms), which no program can shorten."""
        deadline = time.monotonic() + 20
        while not catches_sigterm(self.proc.pid) and self.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.001)
        return self

    def at(self, seconds: float) -> Start:
        """Wait until ``seconds`` after the start, and until it is catchable."""
        self.catchable()
        time.sleep(max(0.0, self.t0 + seconds - time.monotonic()))
        return self

    def later(self, seconds: float) -> Start:
        return self.at(time.monotonic() - self.t0 + seconds)

    def until_ready(self) -> Start:
        """Read the log until the daemon's own "ready" line."""
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            if re.search(r"binpick \S+ ready:", line):
                return self
        raise AssertionError(f"no ready line; exit code {self.proc.wait(5)}: {''.join(self.lines)}")

    def until_notified(self, message: str, timeout_s: float = 10.0) -> Start:
        """Read sd_notify messages until ``message``."""
        deadline = time.monotonic() + timeout_s
        while message not in self.messages:
            self.notify.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                self.messages += self.notify.recv(4096).decode().splitlines()
            except TimeoutError:
                raise AssertionError(f"{message} not received: {self.messages}") from None
        return self

    def send(self, sig: signal.Signals = signal.SIGTERM) -> Start:
        assert self.proc.poll() is None, f"exited with {self.proc.returncode} before {sig.name}"
        self.sent.append(round(time.monotonic() - self.t0, 3))
        self.proc.send_signal(sig)
        return self

    def outcome(self) -> tuple[int, str, list[str]]:
        """Exit code, log and sd_notify messages, once it has ended (SIGKILL after 15 s)."""
        try:
            _, err = self.proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        self.notify.setblocking(False)
        try:
            while True:
                self.messages += self.notify.recv(4096).decode().splitlines()
        except BlockingIOError:
            self.notify.close()
        return self.proc.returncode, "".join(self.lines) + err, self.messages


def test_sigterm_at_ten_moments_of_start_up_exits_0(scene: Path, tmp_path: Path) -> None:
    """SIGTERM at ten moments of start-up: the first at which the process catches it, then spread over the
    imports, the configuration, the model load and the binds, up to just after READY: exit 0 every time.
    Stopped before READY, it says so and never reports READY (log or sd_notify). A second SIGTERM 0.1 s after
    the first changes nothing, during start-up or while stopping; SIGINT is SIGTERM."""
    first = Start(scene, tmp_path / "after-ready").until_ready()
    ready_s = time.monotonic() - first.t0  # how long start-up takes here (cold: later starts are quicker)
    starts = {"just after READY": first.send(), "first catchable moment": Start(scene, tmp_path / "0").at(0).send()}
    for k in range(1, 9):
        starts[f"{k}/9 of start-up"] = Start(scene, tmp_path / str(k)).at(ready_s * k / 9).send()
    starts["SIGINT (Ctrl-C)"] = Start(scene, tmp_path / "int").at(ready_s / 2).send(signal.SIGINT)
    starts["twice during start-up"] = Start(scene, tmp_path / "twice-1").at(ready_s / 3).send()
    starts["twice while stopping"] = Start(scene, tmp_path / "twice-2").until_ready().send()
    for name in ("twice during start-up", "twice while stopping"):
        if starts[name].later(0.1).proc.poll() is None:
            starts[name].send()
    outcomes = {name: start.outcome() for name, start in starts.items()}
    summary = {name: (code, "READY=1" in notes, starts[name].sent) for name, (code, _, notes) in outcomes.items()}
    failed = {name: result for name, result in summary.items() if result[0] != 0}
    assert not failed, f"start-up {ready_s:.2f} s; exit code, READY, signals sent (s): {failed}"
    for name, (_, log, notes) in outcomes.items():
        ready = "READY=1" in notes
        assert ready == bool(re.search(r"binpick \S+ ready:", log)), (name, log, notes)
        assert ready or "before ready" in log, (name, log)
        assert "Traceback" not in log, (name, log)
    assert not summary["first catchable moment"][1], ("READY after a SIGTERM in start-up", outcomes)


def test_sighup_during_start_up_is_kept_for_after_ready(scene: Path, tmp_path: Path) -> None:
    """SIGHUP before READY does not kill the daemon: it reloads the calibration once it serves."""
    cal = save_calibration(Calibration(robot=RobotTransform(R=((1, 0, 0), (0, 1, 0), (0, 0, 1)), t=(0, 0, 0))),
                           tmp_path / "calibration.json")
    start = Start(scene, tmp_path / "hup", f'[calibration]\npath = "{cal}"\n').at(0).send(signal.SIGHUP)
    code, log, messages = start.until_notified("RELOADING=1").send().outcome()
    assert code == 0, log
    assert messages.index("READY=1") < messages.index("RELOADING=1"), messages  # READY first, then the reload
    assert log.index(" ready:") < log.index("calibration reloaded"), log


@pytest.mark.parametrize("taken", ["status", "modbus"])
def test_a_taken_port_is_a_clean_exit_1_naming_the_address(taken: str, scene: Path, tmp_path: Path) -> None:
    with socket.socket() as held:  # a listener of this test's own on the port
        held.bind(("127.0.0.1", free_port()))
        held.listen()
        port = held.getsockname()[1]
        ports = {"status": port if taken == "status" else free_port(),
                 "modbus": port if taken == "modbus" else free_port()}
        cfg = write_config(tmp_path, scene, ports["status"], f"[modbus]\nenabled = true\nport = {ports['modbus']}\n")
        proc = subprocess.run([sys.executable, "-m", "daemon", "--config", str(cfg)], capture_output=True,
                              text=True, timeout=60)
    what = {"status": "the status page on 127.0.0.1", "modbus": "the Modbus server (TCP 127.0.0.1"}[taken]
    assert proc.returncode == 1, proc.stderr
    assert re.search(rf"ERROR binpick: cannot start {re.escape(what)}:{port}\b", proc.stderr), proc.stderr
    assert "Traceback" not in proc.stderr and not re.search(r"binpick \S+ ready:", proc.stderr)

