"""Targets to an (emulated) UR controller through the supervised ur_rtde worker: data then sequence, one
target per robot ack, a lost controller reported and reconnected — the pipeline never waits on it."""

from __future__ import annotations

import math
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from helpers.grasp import angle_between_deg, expected_tool_axes
from helpers.rtde_emulator import Emulator

from daemon.calibration import RobotTransform
from daemon.config import RtdeConfig
from daemon.publish.rtde import (
    CLASS_REGISTER,
    FLAG_REGISTER,
    FLAG_TILT_UNSURE,
    POSE_REGISTERS,
    SEQ_REGISTER,
    RtdePublisher,
)
from daemon.states import State

pytestmark = pytest.mark.timeout(60)
IDENTITY = RobotTransform(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), (100.0, -50.0, 0.0))


def cycle(n: int, *positions: tuple[float, float, float], class_id: int = 1) -> SimpleNamespace:
    targets = [SimpleNamespace(rank=k, class_id=class_id, position_mm=p, yaw_deg=30.0, score=0.9, low_confidence=False,
                               tilt_deg=0.0, tilt_low_confidence=False)
               for k, p in enumerate(positions)]
    return SimpleNamespace(state=State.READY, message="", targets=targets, number=n)


def publish_until(pub: RtdePublisher, make: object, done: object, seconds: float = 15.0) -> None:
    deadline = time.monotonic() + seconds
    n = 0
    while time.monotonic() < deadline:
        n += 1
        pub.step(make(n))  # type: ignore[operator]
        if done():  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError("condition not reached")


def test_one_target_per_ack_with_the_sequence_written_last(ur_rtde: None, tmp_path: Path) -> None:
    emu = Emulator("127.0.0.5", tmp_path / "state.json")
    pub = RtdePublisher(RtdeConfig(enabled=True, host="127.0.0.5", restart_s=0.2), IDENTITY)
    try:
        make = lambda n: cycle(n, (200.0, 100.0, 20.0), (300.0, 150.0, 40.0))  # noqa: E731
        publish_until(pub, make, lambda: emu.control.state()["inputs"].get("input_int_register_46", 0) != 0)
        first = emu.control.state()["inputs"]
        seq = first["input_int_register_46"]
        assert first["input_double_register_42"] == pytest.approx(0.3)  # (200 + 100) mm → 0.3 m
        assert first["input_double_register_43"] == pytest.approx(0.05)
        assert first["input_double_register_44"] == pytest.approx(-0.02)  # 20 mm up: z into the table is −
        assert first["input_int_register_44"] == pub.epoch
        for _ in range(10):  # no ack yet: the target stays, the sequence does not move
            pub.step(make(100))
        assert emu.control.state()["inputs"]["input_int_register_46"] == seq
        emu.control.set_outputs(output_int_register_36=seq)  # the robot program took it
        publish_until(pub, make, lambda: emu.control.state()["inputs"]["input_int_register_46"] != seq)
        second = emu.control.state()["inputs"]
        assert second["input_double_register_42"] == pytest.approx(0.4)  # the other pen
    finally:
        pub.stop()
        emu.stop()


def test_the_targets_class_id_is_on_its_register(ur_rtde: None, tmp_path: Path) -> None:
    """A model's second class (id 2, ``classes[1]`` of its card) reaches the robot as input int 42."""
    emu = Emulator("127.0.0.5", tmp_path / "state.json")
    pub = RtdePublisher(RtdeConfig(enabled=True, host="127.0.0.5", restart_s=0.2), IDENTITY)
    try:
        make = lambda n: cycle(n, (200.0, 100.0, 20.0), class_id=2)  # noqa: E731
        publish_until(pub, make, lambda: emu.control.state()["inputs"].get(f"input_int_register_{SEQ_REGISTER}", 0))
        assert emu.control.state()["inputs"][f"input_int_register_{CLASS_REGISTER}"] == 2
    finally:
        pub.stop()
        emu.stop()


def urscript_pick(inputs: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """The pick pose the example URScript program builds from the registers: the point (m) and the rotation,
    ``pose_trans(p[x, y, z, rpy2rotvec([π, 0, yaw])], p[0, 0, 0, 0, tilt, 0])``, in numpy."""
    x, y, z, yaw, tilt = (inputs[f"input_double_register_{i}"] for i in POSE_REGISTERS)
    c, s, ct, st = math.cos(yaw), math.sin(yaw), math.cos(tilt), math.sin(tilt)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    rx_pi = np.diag([1.0, -1.0, -1.0])
    ry = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
    return np.array([x, y, z]), rz @ rx_pi @ ry


def test_a_leaning_part_is_handed_over_as_the_grasp_along_it(ur_rtde: None, tmp_path: Path) -> None:
    """The controller receives the pose of the grasp along the part: tool x along the leaning axis in the robot
    base, the fingers (tool y) level across it; an unsure tilt arrives as 0 with its flag."""
    robot = RobotTransform(((0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0)), (400.0, 120.0, -15.0))
    emu = Emulator("127.0.0.21", tmp_path / "state.json")
    pub = RtdePublisher(RtdeConfig(enabled=True, host="127.0.0.21", restart_s=0.2), robot)
    parts = [SimpleNamespace(rank=0, class_id=1, position_mm=(210.5, -40.25, 35.5), yaw_deg=30.0, score=0.9,
                             low_confidence=False, tilt_deg=-14.37, tilt_low_confidence=False),
             SimpleNamespace(rank=1, class_id=1, position_mm=(20.0, 30.0, 12.0), yaw_deg=120.0, score=0.8,
                             low_confidence=False, tilt_deg=0.0, tilt_low_confidence=True)]

    def make(n: int) -> SimpleNamespace:
        return SimpleNamespace(state=State.READY, message="", targets=parts[:], number=n)

    seq = f"input_int_register_{SEQ_REGISTER}"
    try:
        publish_until(pub, make, lambda: emu.control.state()["inputs"].get(seq, 0) != 0)
        first = emu.control.state()["inputs"]
        point, rotation = urscript_pick(first)
        np.testing.assert_allclose(point, [(400.0 + 40.25) / 1000, (120.0 - 210.5) / 1000, (-15.0 + 35.5) / 1000],
                                   atol=1e-9)
        axes = expected_tool_axes(np.asarray(robot.R), 30.0, -14.37)
        assert angle_between_deg(cv2.Rodrigues(rotation)[0].ravel(), axes) < 0.1
        assert first[f"input_int_register_{FLAG_REGISTER}"] == 0
        parts.pop(0)  # picked
        emu.control.set_outputs(output_int_register_36=first[seq])
        publish_until(pub, make, lambda: emu.control.state()["inputs"][seq] != first[seq])
        second = emu.control.state()["inputs"]
        _, rotation = urscript_pick(second)
        assert angle_between_deg(cv2.Rodrigues(rotation)[0].ravel(), expected_tool_axes(np.asarray(robot.R), 120.0,
                                                                                        0.0)) < 0.1
        assert second[f"input_int_register_{FLAG_REGISTER}"] == FLAG_TILT_UNSURE
    finally:
        pub.stop()
        emu.stop()


def test_a_lost_controller_is_reported_and_reconnected(ur_rtde: None, tmp_path: Path) -> None:
    emu = Emulator("127.0.0.6", tmp_path / "state.json")
    pub = RtdePublisher(RtdeConfig(enabled=True, host="127.0.0.6", timeout_s=1.0, restart_s=0.5), IDENTITY)
    make = lambda n: cycle(n, (200.0, 100.0, 20.0))  # noqa: E731
    try:
        publish_until(pub, make, lambda: pub.connected and pub._written is not None)
        emu.stop()
        t0 = time.monotonic()
        publish_until(pub, make, lambda: not pub.connected, seconds=10)
        assert pub.faults >= 1
        emu = Emulator("127.0.0.6", tmp_path / "state2.json")
        publish_until(pub, make, lambda: pub.connected and "input_int_register_46" in emu.control.state()["inputs"],
                      seconds=20)
        assert time.monotonic() - t0 < 30
    finally:
        pub.stop()
        emu.stop()


def test_the_pipeline_never_waits_for_the_robot(ur_rtde: None) -> None:
    """No controller at all on this address: publish() returns at once while the robot thread retries."""
    pub = RtdePublisher(RtdeConfig(enabled=True, host="127.0.0.7", timeout_s=0.5, restart_s=0.2), IDENTITY)
    pub.start()
    try:
        slowest = 0.0
        deadline = time.monotonic() + 3
        n = 0
        while time.monotonic() < deadline:
            n += 1
            s = time.monotonic()
            pub.publish(cycle(n, (200.0, 100.0, 20.0)))
            slowest = max(slowest, time.monotonic() - s)
            time.sleep(0.01)
        assert slowest < 0.05 and not pub.connected and pub.faults >= 1
    finally:
        pub.stop()


def test_a_controller_that_accepts_but_never_answers_is_given_up_on(ur_rtde: None) -> None:
    """The freeze case of DESIGN.md: the worker hangs in ur_rtde's constructor; it is killed, not waited on."""
    import socket

    silent = socket.socket()
    silent.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    silent.bind(("127.0.0.8", 30004))
    silent.listen(8)  # accepts connections (the kernel does) and never says a word
    pub = RtdePublisher(RtdeConfig(enabled=True, host="127.0.0.8", timeout_s=0.5, restart_s=0.2), IDENTITY)
    pub.start()
    try:
        slowest = 0.0
        deadline = time.monotonic() + 4
        while time.monotonic() < deadline:
            s = time.monotonic()
            pub.publish(cycle(1, (200.0, 100.0, 20.0)))
            slowest = max(slowest, time.monotonic() - s)
            time.sleep(0.01)
        assert slowest < 0.05 and not pub.connected and pub.faults >= 1
    finally:
        pub.stop()
        silent.close()


@pytest.mark.slow
def test_100_targets_across_a_controller_and_a_daemon_restart_are_each_picked_once_in_order(
        ur_rtde: None, tmp_path: Path) -> None:
    """The robot program (this test) picks what the daemon publishes; picked parts leave the bin."""
    bin_ = [(100.0 + 4 * i, 50.0 + 40 * (i % 5), 20.0) for i in range(100)]  # 100 parts, ≥ 20 mm apart
    picked: list[tuple[float, float, float]] = []
    config = RtdeConfig(enabled=True, host="127.0.0.9", timeout_s=1.0, restart_s=0.2)

    def current_cycle(n: int) -> SimpleNamespace:
        return cycle(n, *[p for p in bin_ if p not in picked][:3])

    def robot_program(emu: Emulator, pub: RtdePublisher, until: int, seconds: float = 40.0) -> None:
        deadline = time.monotonic() + seconds
        last = emu.control.state()["outputs"].get("output_int_register_36", 0)
        n = 0
        while len(picked) < until and time.monotonic() < deadline:
            n += 1
            pub.publish(current_cycle(n))
            inputs = emu.control.state()["inputs"]
            seq = inputs.get("input_int_register_46", 0)
            if seq and seq != last:
                x_mm = inputs["input_double_register_42"] * 1000 - 100.0  # base → board (the test transform)
                part = min((p for p in bin_ if p not in picked), key=lambda p: abs(p[0] - x_mm))
                picked.append(part)
                emu.control.set_outputs(output_int_register_36=seq)
                last = seq
            time.sleep(0.02)
        assert len(picked) >= until, f"only {len(picked)} picked"

    emu = Emulator("127.0.0.9", tmp_path / "a.json")
    pub = RtdePublisher(config, IDENTITY)
    pub.start()
    try:
        robot_program(emu, pub, 35)
        emu.stop()  # the controller restarts
        emu = Emulator("127.0.0.9", tmp_path / "b.json")
        robot_program(emu, pub, 70)
        pub.stop()  # the daemon restarts: a new publisher, a new epoch
        epoch = pub.epoch
        pub = RtdePublisher(config, IDENTITY)
        pub.start()
        assert pub.epoch != epoch
        robot_program(emu, pub, 100)
    finally:
        pub.stop()
        emu.stop()
    assert picked == bin_  # every part once, in the daemon's order
