"""Every output of the daemon through one interface: targets only from fresh READY frames, the daemon's state on
the robot's side, a new calibration everywhere or nowhere, and no part handed to two consumers. Against the real
Service, the real Modbus server and ur_rtde talking to the emulated controller (its own process)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
from helpers.env import PROJECT_ROOT
from helpers.processes import free_port
from helpers.rtde_emulator import Emulator
from pymodbus.client import ModbusTcpClient

from daemon.calibration import Calibration, RobotTransform, save_calibration
from daemon.camera.base import Camera, CameraDisconnected, CameraError, Frame
from daemon.camera.replay import ReplayCamera
from daemon.config import ModbusConfig, RtdeConfig, load_config
from daemon.publish import registers as reg
from daemon.publish.arbiter import Arbiter
from daemon.publish.handshake import DETAIL_WAIT_FRAME, Handshake
from daemon.publish.modbus import ModbusPublisher
from daemon.publish.rtde import ACK_REGISTER, SEQ_REGISTER, STATE_REGISTER, RtdePublisher
from daemon.service import Service
from daemon.states import State
from tools.synth.generate import generate

pytestmark = pytest.mark.timeout(120)
MODEL = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"
FLIP = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
SEQ, STATE, ACK = f"input_int_register_{SEQ_REGISTER}", f"input_int_register_{STATE_REGISTER}", \
    f"output_int_register_{ACK_REGISTER}"


def target(x: float, y: float) -> SimpleNamespace:
    return SimpleNamespace(rank=0, class_id=1, position_mm=(x, y, 20.0), yaw_deg=0.0, score=0.9, low_confidence=False,
                           tilt_deg=0.0, tilt_low_confidence=False)


# --- pure parts ----------------------------------------------------------------------------------------------

def test_a_new_target_needs_a_frame_newer_than_the_last_targets_and_young_enough() -> None:
    hs = Handshake(max_age_s=0.5)
    first = hs.offer([target(0, 0), target(100, 0)], 1, captured_at=10.0, now=10.1)
    assert first is not None and hs.on_ack(first.seq) and hs.advance()
    assert hs.offer([target(100, 0)], 2, captured_at=10.0, now=10.2) is None  # the same frame again
    assert hs.detail == DETAIL_WAIT_FRAME
    assert hs.offer([target(100, 0)], 3, captured_at=10.3, now=10.9) is None  # a newer frame, 0.6 s old
    second = hs.offer([target(100, 0)], 4, captured_at=10.5, now=10.6)
    assert second is not None and second.x_mm == 100


def test_the_arbiter_gives_a_part_to_one_consumer_and_holds_it_after_the_pick() -> None:
    arbiter = Arbiter(same_object_mm=15.0, memory_cycles=3)
    plc, robot = Handshake(arbiter=arbiter, owner="plc"), Handshake(arbiter=arbiter, owner="robot")
    parts = [target(0, 0), target(100, 0)]
    a = plc.offer(parts, 1)
    b = robot.offer([target(5, 5), target(100, 0)], 1)  # (5, 5) is the PLC's part seen again
    assert a is not None and b is not None and (a.x_mm, b.x_mm) == (0, 100)
    assert plc.on_ack(a.seq) and plc.advance()
    assert robot.on_ack(b.seq) and robot.advance()
    assert robot.offer(parts, 3) is None  # the PLC's part is still held: being picked
    assert robot.offer(parts, 5) is not None  # the memory ran out (the part never left this test's bin)


# --- the daemon ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("publishers") / "rec"
    generate(out, 1, seed=77, preset="paper", progress=False)
    return out


class PluggableCamera(Camera):
    """A replay camera whose cable the test pulls (``unplugged.set()``) and plugs back."""

    def __init__(self, recording: Path, unplugged: threading.Event) -> None:
        self.inner = ReplayCamera(recording, fps=20)
        self.unplugged = unplugged

    def open(self) -> None:
        if self.unplugged.is_set():
            raise CameraError("no device")
        self.inner.open()

    def read(self, timeout_s: float = 1.0) -> Frame:
        if self.unplugged.is_set():
            raise CameraDisconnected("cable pulled")
        return self.inner.read(timeout_s)

    def close(self) -> None:
        self.inner.close()


def cell(tmp_path: Path, scene: Path, robot_host: str, *, modbus_port: int | None = None,
         t: tuple[float, float, float] = (100.0, 200.0, 0.0)) -> Path:
    """A configuration on ``scene`` with RTDE to ``robot_host`` (and Modbus on ``modbus_port``); every pen is
    pickable (no clearance check), so that a robot never runs out of parts in these tests."""
    cal = save_calibration(Calibration(robot=RobotTransform(R=FLIP, t=t)), tmp_path / "calibration.json")
    modbus = f"[modbus]\nenabled = true\nport = {modbus_port}\n" if modbus_port else ""
    cfg = tmp_path / "cell.toml"
    cfg.write_text(f'[camera.replay]\npath = "{scene}"\n[camera]\nreconnect_s = [0.2, 0.2]\n'
                   f'[detector]\nmodel = "{MODEL}"\n[picking]\ncheck_clearance = false\n[status]\nenabled = false\n'
                   f'[calibration]\npath = "{cal}"\n'
                   f'[rtde]\nenabled = true\nhost = "{robot_host}"\ntimeout_s = 1.0\nrestart_s = 0.2\n{modbus}')
    return cfg


@pytest.fixture
def running(tmp_path: Path) -> Iterator[Callable[..., Service]]:
    """Start Services in threads (``start(config, camera_factory)``); stop them all afterwards."""
    started: list[tuple[Service, threading.Thread]] = []

    def start(cfg: Path, factory: Callable[[], Camera] | None = None) -> Service:
        service = Service(load_config(cfg), camera_factory=factory)
        service.start_publishers()
        runner = threading.Thread(target=service.run, daemon=True)
        runner.start()
        started.append((service, runner))
        return service

    yield start
    for service, runner in started:
        service.stop()
        runner.join(10)


def until(condition: Callable[[], object], seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {seconds} s")
        time.sleep(0.02)


def test_during_a_camera_fault_the_robot_gets_no_new_target_and_sees_the_state(
        ur_rtde: None, scene: Path, tmp_path: Path, running: Callable[..., Service]) -> None:
    emu = Emulator("127.0.0.13", tmp_path / "state.json")
    unplugged = threading.Event()
    try:
        service = running(cell(tmp_path, scene, "127.0.0.13"), lambda: PluggableCamera(scene, unplugged))
        last = 0

        def robot_program() -> list[tuple[int, State]]:
            """Pick (acknowledge) every new target at once; the targets taken, with the daemon's state then."""
            nonlocal last
            inputs = emu.control.state()["inputs"]
            seq = inputs.get(SEQ, 0)
            if seq and seq != last:
                emu.control.set_outputs(**{ACK: seq})
                last = seq
                return [(seq, service.state)]
            return []

        taken: list[tuple[int, State]] = []
        until(lambda: taken.extend(robot_program()) or taken, 30, "a target picked while READY")
        assert emu.control.state()["inputs"][STATE] == State.READY
        assert service.latest is not None and len(service.latest.targets) >= 4  # parts left to hand out
        unplugged.set()
        until(lambda: service.state is State.CAMERA_FAULT, 5, "camera fault")
        until(lambda: emu.control.state()["inputs"].get(STATE) == State.CAMERA_FAULT, 5, "the state on the robot")
        during: list[tuple[int, State]] = []
        robot_program()  # a target handed out from a frame taken before the cable came out: picked now
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:  # the robot keeps acknowledging: nothing new comes
            during += robot_program()
            time.sleep(0.05)
        assert during == [], f"targets handed out during the camera fault: {during}"
        unplugged.clear()
        after: list[tuple[int, State]] = []
        until(lambda: after.extend(robot_program()) or after, 15, "a target after the camera came back")
        assert emu.control.state()["inputs"][STATE] == State.READY
    finally:
        emu.stop()


def read_modbus(port: int) -> dict[str, float]:
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=2)
    assert client.connect()
    try:
        return reg.decode_block(client.read_holding_registers(0, count=reg.MAP_SIZE, device_id=1).registers)
    finally:
        client.close()


def test_a_new_robot_calibration_reaches_modbus_and_rtde_together_and_a_bad_one_neither(
        ur_rtde: None, scene: Path, tmp_path: Path, running: Callable[..., Service]) -> None:
    emu = Emulator("127.0.0.14", tmp_path / "state.json")
    port = free_port()
    try:
        cfg = cell(tmp_path, scene, "127.0.0.14", modbus_port=port)
        service = running(cfg)
        until(lambda: emu.control.state()["inputs"].get(SEQ, 0) and read_modbus(port)["target_seq"], 30,
              "a target on both")

        rtde = next(p for p in service.publishers if isinstance(p, RtdePublisher))

        def poses() -> tuple[float, float]:
            """Robot-frame x minus board-frame x (mm) of the target on Modbus and of the one on RTDE: t's x."""
            m, inputs = read_modbus(port), emu.control.state()["inputs"]
            assert rtde.handshake.current is not None
            return m["robot_x"] - m["target_x"], inputs["input_double_register_42"] * 1000 - rtde.handshake.current.x_mm

        assert poses() == pytest.approx((100.0, 100.0), abs=0.2)
        new = Calibration(robot=RobotTransform(R=FLIP, t=(600.0, -400.0, 0.0)))
        save_calibration(new, tmp_path / "calibration.json")
        service.reload_calibration()
        until(lambda: poses() == pytest.approx((600.0, 600.0), abs=0.2), 5, "the new transform on both")
        (tmp_path / "calibration.json").write_text('{"format": "binpick-calibration/1", "robot": {"R": [[1, 0')
        service.reload_calibration()  # a truncated file
        time.sleep(0.5)
        assert poses() == pytest.approx((600.0, 600.0), abs=0.2)
        assert service.calibration is not None and service.calibration.robot.t == (600.0, -400.0, 0.0)  # type: ignore
        nan = json.loads((tmp_path / "calibration.json.bak").read_text())  # the first file, kept as .bak
        nan["robot"]["t"] = [float("nan"), 0.0, 0.0]
        (tmp_path / "calibration.json").write_text(json.dumps(nan))  # Python writes NaN, JSON readers take it
        service.reload_calibration()
        time.sleep(0.5)
        assert poses() == pytest.approx((600.0, 600.0), abs=0.2)
        no_robot = json.dumps({"format": "binpick-calibration/1"})
        (tmp_path / "calibration.json").write_text(no_robot)  # valid, but RTDE cannot work without the transform
        service.reload_calibration()
        time.sleep(0.5)
        assert poses() == pytest.approx((600.0, 600.0), abs=0.2) and read_modbus(port)["robot_frame"] == 1
    finally:
        emu.stop()


def test_with_modbus_and_rtde_on_no_part_goes_to_both(ur_rtde: None, tmp_path: Path) -> None:
    """A PLC and a robot pick from one bin through their own handshakes; picked parts leave the bin."""
    emu = Emulator("127.0.0.15", tmp_path / "state.json")
    arbiter = Arbiter()
    port = free_port()
    plc = ModbusPublisher(ModbusConfig(enabled=True, port=port), lambda action: None, arbiter=arbiter)
    robot = RtdePublisher(RtdeConfig(enabled=True, host="127.0.0.15", restart_s=0.2),
                          RobotTransform(R=FLIP, t=(0.0, 0.0, 0.0)), arbiter=arbiter)
    parts = [(50.0 + 30.0 * i, 100.0 + 40.0 * (i % 3), 20.0) for i in range(12)]
    picked: dict[tuple[float, float, float], list[str]] = {}
    lock = threading.Lock()

    def bin_now(n: int) -> SimpleNamespace:
        with lock:
            left = [p for p in parts if p not in picked]
        targets = [SimpleNamespace(rank=k, class_id=1, position_mm=p, yaw_deg=0.0, score=0.9, low_confidence=False,
                                   tilt_deg=0.0, tilt_low_confidence=False)
                   for k, p in enumerate(left)]
        return SimpleNamespace(state=State.READY, message="", targets=targets, number=n, captured_at=time.monotonic())

    def pick(who: str, x_mm: float, y_mm: float) -> None:
        with lock:
            part = min(parts, key=lambda p: abs(p[0] - x_mm) + abs(p[1] - y_mm))
            picked.setdefault(part, []).append(who)

    plc.start()
    robot.start()
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=2)
    assert client.connect()
    try:
        robot.publish(SimpleNamespace(state=State.STARTING, message="", targets=[], number=0, captured_at=0.0))
        until(lambda: robot.connected, 15, "the robot connected")  # both consumers pick from the first part on
        last_robot = counter = 0
        deadline = time.monotonic() + 60
        n = 0
        while len(picked) < len(parts) and time.monotonic() < deadline:
            n += 1
            cycle = bin_now(n)
            plc.publish(cycle)
            robot.publish(cycle)
            m = reg.decode_block(client.read_holding_registers(0, count=reg.MAP_SIZE, device_id=1).registers)
            if m["target_seq"] and m["target_status"] == 1:
                client.write_register(reg.FIELDS["ack_seq"].address, int(m["target_seq"]), device_id=1)
                pick("plc", m["target_x"], m["target_y"])
                counter += 1
                client.write_registers(reg.FIELDS["command_code"].address, [2, counter], device_id=1)  # next
            inputs = emu.control.state()["inputs"]
            seq = inputs.get(SEQ, 0)
            if seq and seq != last_robot:
                pick("robot", inputs["input_double_register_42"] * 1000, -inputs["input_double_register_43"] * 1000)
                emu.control.set_outputs(**{ACK: seq})
                last_robot = seq
            time.sleep(0.03)
    finally:
        client.close()
        plc.stop()
        robot.stop()
        emu.stop()
    assert len(picked) == len(parts), f"only {len(picked)} of {len(parts)} picked"
    assert {who for whom in picked.values() for who in whom} == {"plc", "robot"}
    assert all(len(whom) == 1 for whom in picked.values()), picked
