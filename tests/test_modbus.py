"""Modbus publisher: the register map, the PLC handshake, and real clients against the real server on loopback."""

from __future__ import annotations

import dataclasses
import math
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from helpers.env import PROJECT_ROOT
from helpers.grasp import angle_between_deg, expected_tool_axes
from helpers.modbus import UNIT, Cycle, Tgt
from helpers.processes import free_port
from pymodbus.client import ModbusSerialClient, ModbusTcpClient

from daemon.calibration import RobotTransform
from daemon.publish import registers as reg
from daemon.publish.config import ModbusConfig
from daemon.publish.handshake import Action, Handshake, next_seq
from daemon.publish.modbus import ModbusPublisher
from daemon.publish.robot_frame import base_yaw_rad, grasp_pose, tcp_pose
from daemon.states import State

F = reg.FIELDS


@pytest.fixture
def publisher() -> Iterator[tuple[ModbusPublisher, list[Action]]]:
    """A started TCP publisher on a free loopback port and the list its commands land in."""
    actions: list[Action] = []
    pub = ModbusPublisher(ModbusConfig(enabled=True, port=free_port(), unit_id=UNIT), actions.append)
    pub.start()
    yield pub, actions
    pub.stop()


@pytest.fixture
def client(publisher: tuple[ModbusPublisher, list[Action]]) -> Iterator[ModbusTcpClient]:
    """A connected sync pymodbus TCP client."""
    c = ModbusTcpClient("127.0.0.1", port=publisher[0].port, timeout=2, retries=0)
    assert c.connect()
    yield c
    c.close()


def read_map(c: ModbusTcpClient) -> dict[str, float]:
    """The whole map in one FC3 request, decoded."""
    r = c.read_holding_registers(0, count=reg.MAP_SIZE, device_id=UNIT)
    assert not r.isError(), r
    return reg.decode_block(r.registers)


def command(c: ModbusTcpClient, code: int, counter: int) -> None:
    """Write code and counter in one FC16 request."""
    assert not c.write_registers(F["command_code"].address, [code, counter], device_id=UNIT).isError()


# --- pure parts ------------------------------------------------------------------------------------

def test_docs_are_generated_from_the_map() -> None:
    """docs/modbus.md must equal render_markdown(); regenerate it instead of editing it."""
    doc = PROJECT_ROOT / "docs" / "modbus.md"
    assert doc.read_text() == reg.render_markdown(), "run: python -c 'from daemon.publish.registers import *;" \
        " open(\"docs/modbus.md\",\"w\").write(render_markdown())'"


def test_map_has_no_overlaps_and_fits_one_request() -> None:
    used: set[int] = set()
    for f in reg.MAP:
        span = set(range(f.address, f.address + f.count))
        assert not span & used, f.name
        used |= span
    assert reg.MAP_SIZE <= 125
    assert reg.writable_addresses() == {40, 41, 42}


def test_v1_addresses_are_unchanged_and_the_reason_registers_follow_them() -> None:
    """The v1 map is the PLCs' contract: every field keeps its address and type; new fields only come after it."""
    v1 = {"protocol_version": 0, "heartbeat": 1, "epoch": 2, "state": 4, "detail": 5, "cycle": 6, "seen": 8,
          "pickable": 9, "remaining": 10, "robot_frame": 11, "target_seq": 12, "target_status": 13, "target_age": 14,
          "target_class": 16, "target_rank": 17, "target_x": 18, "target_y": 20, "target_h": 22, "target_yaw": 24,
          "target_score": 26, "target_low_confidence": 27, "robot_x": 28, "robot_y": 30, "robot_z": 32,
          "robot_rx": 34, "robot_ry": 36, "robot_rz": 38, "command_code": 40, "command_counter": 41, "ack_seq": 42,
          "command_done": 43, "command_result": 44}
    assert {f.name: f.address for f in reg.MAP_V1} == v1 and reg.MAP[:len(v1)] == reg.MAP_V1
    assert [(f.name, f.address, f.type, f.since) for f in reg.APPENDED] == [
        ("not_pickable", 45, "uint16", 1), ("not_pickable_reason", 46, "uint16", 1), ("target_tilt", 47, "int16", 2),
        ("target_tilt_low_confidence", 48, "uint16", 2), ("robot_grasp_rx", 49, "int32", 2),
        ("robot_grasp_ry", 51, "int32", 2), ("robot_grasp_rz", 53, "int32", 2)]


def test_protocol_version_is_the_newest_map_and_each_version_only_appends() -> None:
    assert reg.PROTOCOL_VERSION == max(f.since for f in reg.MAP) == 2
    for older, newer in zip(reg.MAP, reg.MAP[1:], strict=False):
        assert older.since <= newer.since, newer.name  # a version's registers all come after the previous map's
    assert "| 2 | adds 47–54 |" in reg.render_markdown()


@pytest.mark.parametrize("order", ["big", "little"])
@pytest.mark.parametrize(("name", "value"), [("target_x", -1234.5), ("target_yaw", 179.99), ("epoch", 0xDEADBEEF),
                                             ("target_score", 0.873), ("heartbeat", 65535)])
def test_encoding_round_trips(order: str, name: str, value: float) -> None:
    regs = reg.encode_value(F[name], value, order)
    assert len(regs) == F[name].count and all(0 <= r <= 0xFFFF for r in regs)
    assert reg.decode_value(F[name], regs, order) == pytest.approx(value, abs=1 / F[name].scale)


def test_word_order_high_word_first_by_default() -> None:
    assert reg.encode_value(F["epoch"], 0x12345678) == [0x1234, 0x5678]
    assert reg.encode_value(F["epoch"], 0x12345678, "little") == [0x5678, 0x1234]
    assert reg.encode_value(F["target_x"], -0.1) == [0xFFFF, 0xFFFF]


def test_handshake_never_overwrites_unacked_nor_reissues_acked() -> None:
    hs = Handshake()
    a, b = Tgt((0, 0, 10)), Tgt((100, 0, 10))
    r1 = hs.offer([a, b], 1)
    assert r1 is not None and r1.seq == 1 and r1.x_mm == 0
    assert hs.offer([b], 2) is r1  # unacked: kept although it is gone
    assert not hs.on_ack(7) and hs.on_ack(1) and not hs.on_ack(1)
    assert hs.offer([a, b], 3) is r1  # acked, no "next" yet
    assert hs.on_command(2, 1) == [Action("next")]
    r2 = hs.offer([Tgt((2, 1, 10)), b], 4)  # the acked object (moved 2 mm) is skipped
    assert r2 is not None and r2.seq == 2 and r2.x_mm == 100


def test_handshake_commands_act_once_per_counter_change() -> None:
    hs = Handshake()
    assert hs.on_command(1, 0) == []  # counter starts at 0
    assert hs.on_command(1, 1) == [Action("trigger")]
    assert hs.on_command(1, 1) == [] and hs.on_command(6, 1) == []
    assert hs.on_command(6, 2) == [Action("snapshot")]
    assert hs.on_command(3, 3) == [] and hs.last_result == 3  # pick_done without an acked target
    r = hs.offer([Tgt((5, 6, 7))], 1)
    assert r is not None
    assert hs.on_command(2, 4) == [] and hs.last_result == 3  # next before ack
    hs.on_ack(r.seq)
    assert hs.on_command(4, 5) == [Action("pick_failed", (5.0, 6.0, 7.0))]
    assert hs.on_command(99, 6) == [] and hs.last_result == 2
    assert hs.on_command(5, 7) == [Action("reset")] and hs.current is None
    assert hs.offer([Tgt((5, 6, 7))], 2) is not None  # reset forgets the acknowledged position


def test_sequence_numbers_wrap_and_skip_zero() -> None:
    assert next_seq(0) == 1 and next_seq(65534) == 65535 and next_seq(65535) == 1


def test_not_ready_withholds_new_targets() -> None:
    hs = Handshake()
    assert hs.offer([Tgt((1, 2, 3))], 1, ready=False) is None
    assert hs.detail == 4


# --- real server, real clients -------------------------------------------------------------------

def test_client_reads_map_sees_target_acks_and_commands(publisher, client) -> None:
    pub, actions = publisher
    m = read_map(client)
    assert m["protocol_version"] == reg.PROTOCOL_VERSION and m["epoch"] == pub.epoch != 0
    assert m["state"] == State.STARTING and m["target_seq"] == 0
    pub.publish(Cycle(5, [Tgt((123.4, -56.7, 30.2), class_id=2, yaw_deg=-33.25, score=0.875, low_confidence=True)]))
    m = read_map(client)
    assert m["state"] == State.READY and m["cycle"] == 5 and m["seen"] == 1
    assert (m["target_seq"], m["target_status"], m["target_class"]) == (1, 1, 2)
    assert (m["target_x"], m["target_y"], m["target_h"]) == (123.4, -56.7, 30.2)
    assert (m["target_yaw"], m["target_score"], m["target_low_confidence"]) == (-33.25, 0.875, 1)
    assert 0 <= m["target_age"] < 5000 and m["detail"] == 1
    assert not client.write_register(F["ack_seq"].address, 1, device_id=UNIT).isError()
    m = read_map(client)
    assert m["target_status"] == 2 and m["detail"] == 2
    for _ in range(5):  # the same counter, re-written: acts once
        command(client, 3, 1)
    assert actions == [Action("pick_done", (123.4, -56.7, 30.2))]
    command(client, 2, 2)
    assert actions[-1] == Action("next") and len(actions) == 2
    m = read_map(client)
    assert (m["command_done"], m["command_result"], m["target_seq"]) == (2, 1, 0)
    pub.publish(Cycle(6, [Tgt((123.4, -56.7, 30.2)), Tgt((200, 0, 0))]))  # acked object is not re-issued
    m = read_map(client)
    assert (m["target_seq"], m["target_x"]) == (2, 200.0)


def test_the_plc_reads_how_many_objects_are_not_pickable_and_why(publisher, client) -> None:
    """A cycle's not-pickable count and most common reason code land in the appended registers; a state published
    without a cycle (camera fault) clears them."""
    pub, _ = publisher
    pub.publish(Cycle(3, state=State.NONE_PICKABLE, not_pickable=4, not_pickable_reason=8))
    m = read_map(client)
    assert (m["state"], m["pickable"], m["not_pickable"], m["not_pickable_reason"]) == (State.NONE_PICKABLE, 0, 4, 8)
    pub.publish(SimpleNamespace(state=State.CAMERA_FAULT, message="camera lost", targets=[], number=4))
    m = read_map(client)
    assert (m["state"], m["not_pickable"], m["not_pickable_reason"]) == (State.CAMERA_FAULT, 0, 0)


LEANING = Tgt((210.5, -40.25, 35.5), class_id=1, yaw_deg=30.0, score=0.912, tilt_deg=-14.37)
"""A pen leaning 14.37° down toward its yaw direction (its far end on the table, the near one on another pen)."""
TILTED_ROBOT = RobotTransform(R=((0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0)), t=(400.0, 120.0, -15.0))
"""Board → base: x and y swapped and negated, z up (a proper rotation), the board 15 mm below the base."""


def v1_registers(target: Tgt, robot: RobotTransform, read: list[int]) -> list[int]:
    """Addresses 0–44 as the v1 map lays them out (its own table, not registers.py) for one offered ``target``;
    heartbeat, epoch and target age are taken from ``read`` (they change on their own); protocol_version is 2."""
    R, t = np.asarray(robot.R, float), np.asarray(robot.t, float)
    x, y, h = target.position_mm
    base = R @ [x, y, -h] + t
    a = math.radians(target.yaw_deg)
    d = R @ [math.cos(a), math.sin(a), 0.0]
    yaw_b = math.atan2(d[1], d[0])
    top_down = np.array([[math.cos(yaw_b), math.sin(yaw_b), 0], [math.sin(yaw_b), -math.cos(yaw_b), 0], [0, 0, -1]])
    rotvec = cv2.Rodrigues(top_down)[0].ravel()  # rpy2rotvec([π, 0, yaw]), the v1 grasp

    def i32(v: float) -> list[int]:
        raw = round(v) & 0xFFFFFFFF
        return [raw >> 16, raw & 0xFFFF]

    out = [2, read[1], *read[2:4], int(State.READY), 1, *i32(1), 1, 1, 0, 1, 1, 1, *read[14:16],
           target.class_id, 0, *i32(x * 10), *i32(y * 10), *i32(h * 10), *i32(target.yaw_deg * 100),
           round(target.score * 1000), int(target.low_confidence), *i32(base[0] * 10), *i32(base[1] * 10),
           *i32(base[2] * 10), *(w for v in rotvec for w in i32(v * 10000)), 0, 0, 0, 0, 0]
    assert len(out) == 45
    return out


def test_a_v1_read_of_addresses_0_to_44_is_unchanged_for_a_leaning_part(publisher, client) -> None:
    """A PLC program written for the v1 map reads 0–44: the same values as v1 gave (the top-down grasp in
    robot_rx … robot_rz), whatever the tilt; only protocol_version says the map has grown."""
    pub, _ = publisher
    pub.set_robot(TILTED_ROBOT)
    pub.publish(Cycle(1, [LEANING]))
    r = client.read_holding_registers(0, count=45, device_id=UNIT)
    assert not r.isError(), r
    assert r.registers == v1_registers(LEANING, TILTED_ROBOT, r.registers)


def test_a_plc_reads_the_tilt_and_the_grasp_along_a_leaning_part(publisher, client) -> None:
    pub, _ = publisher
    pub.set_robot(TILTED_ROBOT)
    pub.publish(Cycle(1, [LEANING]))
    m = read_map(client)
    assert (m["target_seq"], m["target_tilt"], m["target_tilt_low_confidence"]) == (1, -14.37, 0)
    grasp = [m["robot_grasp_rx"], m["robot_grasp_ry"], m["robot_grasp_rz"]]
    axes = expected_tool_axes(np.asarray(TILTED_ROBOT.R), LEANING.yaw_deg, LEANING.tilt_deg)
    assert angle_between_deg(grasp, axes) < 0.02  # 0.0001 rad steps
    assert angle_between_deg([m["robot_rx"], m["robot_ry"], m["robot_rz"]], axes) > 14  # v1: the top-down grasp
    pub.publish(Cycle(2, [dataclasses.replace(LEANING, tilt_deg=-9.0)]))  # measured anew: the offer stays as it was
    m = read_map(client)
    assert (m["target_seq"], m["target_tilt"]) == (1, -14.37)
    assert angle_between_deg([m["robot_grasp_rx"], m["robot_grasp_ry"], m["robot_grasp_rz"]], axes) < 0.02
    assert not client.write_register(F["ack_seq"].address, 1, device_id=UNIT).isError()
    command(client, 2, 1)  # next: a part whose tilt the depth could not measure
    pub.publish(Cycle(3, [Tgt((20.0, 30.0, 12.0), yaw_deg=30.0, tilt_low_confidence=True)]))
    m = read_map(client)
    assert (m["target_seq"], m["target_tilt"], m["target_tilt_low_confidence"]) == (2, 0, 1)
    flat = [m["robot_grasp_rx"], m["robot_grasp_ry"], m["robot_grasp_rz"]]
    assert angle_between_deg(flat, expected_tool_axes(np.asarray(TILTED_ROBOT.R), 30.0, 0.0)) < 0.02
    pub.set_robot(None)
    m = read_map(client)
    assert m["robot_frame"] == m["robot_grasp_rx"] == m["robot_grasp_ry"] == m["robot_grasp_rz"] == 0


def test_robot_frame_registers_carry_the_ur_pose_when_calibrated() -> None:
    """Board → base: base x = board x + 100, base y = −board y, base z = −board z (up): yaw 0 grasps at (π, 0, 0)."""
    robot = RobotTransform(R=((1, 0, 0), (0, -1, 0), (0, 0, -1)), t=(100.0, 0.0, 0.0))
    pub = ModbusPublisher(ModbusConfig(enabled=True, port=free_port(), unit_id=UNIT), lambda a: None)
    pub.start()
    c = ModbusTcpClient("127.0.0.1", port=pub.port, timeout=2, retries=0)
    try:
        assert c.connect()
        pub.publish(Cycle(1, [Tgt((200.0, 50.0, 30.0), yaw_deg=0.0)]))
        m = read_map(c)
        assert m["robot_frame"] == 0 and m["robot_x"] == m["robot_rx"] == 0
        pub.set_robot(robot)  # SIGHUP with a robot calibration: the offered record gains its robot pose
        m = read_map(c)
        assert m["robot_frame"] == 1 and m["target_seq"] == 1
        assert (m["robot_x"], m["robot_y"], m["robot_z"]) == (300.0, -50.0, 30.0)
        assert abs(abs(m["robot_rx"]) - math.pi) < 1e-4 and m["robot_ry"] == m["robot_rz"] == 0
    finally:
        c.close()
        pub.stop()


def test_tcp_pose_turns_the_tool_about_its_own_axis_with_the_part() -> None:
    robot = RobotTransform(R=((0, 1, 0), (1, 0, 0), (0, 0, -1)), t=(0.0, 0.0, 0.0))  # x, y swapped, z up
    for yaw in (0.0, 30.0, 90.0, 145.0):
        pose = tcp_pose(robot, (10.0, 20.0, 5.0), yaw)
        np.testing.assert_allclose(pose[:3], [0.020, 0.010, 0.005])
        R, _ = cv2.Rodrigues(pose[3:])
        np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # tool z straight down
        a = math.radians(yaw)
        np.testing.assert_allclose(R[:, 0], np.asarray(robot.R) @ [math.cos(a), math.sin(a), 0], atol=1e-12)
        assert math.isclose(base_yaw_rad(robot, yaw), math.atan2(R[1, 0], R[0, 0]), abs_tol=1e-12)


def test_the_grasp_follows_a_leaning_part_turned_about_the_tools_y() -> None:
    """Tool x along the part's axis as it rises, tool y (the fingers' closing direction) level across it, tool z along
    the part's normal; the tool's turn from the top-down grasp is a rotation about its own y by the tilt."""
    robot = RobotTransform(R=((0, 1, 0), (1, 0, 0), (0, 0, -1)), t=(0.0, 0.0, 0.0))  # x, y swapped, z up
    for yaw, tilt in ((0.0, 12.0), (30.0, -8.5), (90.0, 20.0), (145.0, 5.0), (60.0, 0.0)):
        pose = grasp_pose(robot, (10.0, 20.0, 5.0), yaw, tilt)
        np.testing.assert_allclose(pose[:3], [0.020, 0.010, 0.005])
        assert angle_between_deg(pose[3:], expected_tool_axes(np.asarray(robot.R), yaw, tilt)) < 1e-6
        top_down = cv2.Rodrigues(tcp_pose(robot, (10.0, 20.0, 5.0), yaw)[3:])[0]
        turn = cv2.Rodrigues(top_down.T @ cv2.Rodrigues(pose[3:])[0])[0].ravel()  # in the tool's own frame
        np.testing.assert_allclose(turn, [0.0, math.radians(tilt), 0.0], atol=1e-9)


def test_reconnect_leaves_state_unchanged(publisher) -> None:
    pub, _ = publisher
    pub.publish(Cycle(1, [Tgt((1, 2, 3))]))
    first = []
    for _ in range(2):
        c = ModbusTcpClient("127.0.0.1", port=pub.port, timeout=2, retries=0)
        assert c.connect()
        m = read_map(c)
        first.append((m["epoch"], m["target_seq"], m["target_status"]))
        c.close()
    assert first[0] == first[1] == (pub.epoch, 1, 1)


def test_illegal_address_and_read_only_writes_are_exceptions(publisher, client) -> None:
    r = client.read_holding_registers(reg.MAP_SIZE, count=1, device_id=UNIT)
    assert r.isError() and r.exception_code == 2
    r = client.read_holding_registers(reg.MAP_SIZE - 2, count=5, device_id=UNIT)
    assert r.isError() and r.exception_code == 2
    r = client.write_register(F["state"].address, 3, device_id=UNIT)
    assert r.isError() and r.exception_code == 2
    r = client.write_registers(F["command_done"].address - 1, [1, 1], device_id=UNIT)  # ack_seq + read-only
    assert r.isError() and r.exception_code == 2
    assert read_map(client)["protocol_version"] == reg.PROTOCOL_VERSION
    assert read_map(client)["ack_seq"] == 0  # the rejected write wrote nothing


def test_garbage_bytes_do_not_hurt_other_clients(publisher, client) -> None:
    pub, _ = publisher
    for junk in (b"\x00" * 7, bytes(range(256)), b"\xff\xff\x00\x00\x00\x02\x01\x99", b"GET / HTTP/1.0\r\n\r\n"):
        with socket.create_connection(("127.0.0.1", pub.port), timeout=2) as raw:
            raw.sendall(junk)
            time.sleep(0.05)
    assert read_map(client)["protocol_version"] == reg.PROTOCOL_VERSION
    fresh = ModbusTcpClient("127.0.0.1", port=pub.port, timeout=2, retries=0)
    assert fresh.connect()
    assert read_map(fresh)["epoch"] == pub.epoch
    fresh.close()


def test_heartbeat_increases(publisher, client) -> None:
    first = read_map(client)["heartbeat"]
    time.sleep(1.2)
    assert read_map(client)["heartbeat"] != first


def test_record_is_consistent_under_concurrent_publishing(publisher, client) -> None:
    pub, _ = publisher
    done = threading.Event()

    def produce() -> None:
        for i in range(500):
            record = pub.publish(Cycle(i + 1, [Tgt((i * 20.5, -i * 30.0, i * 0.5), class_id=i % 50, yaw_deg=i * 0.25,
                                                   tilt_deg=(i % 41) * 0.5 - 10, tilt_low_confidence=i % 2 == 1)]))
            assert record is not None
            time.sleep(0.0005)  # interleave with the reader instead of finishing before it starts
            pub.store.write(UNIT, F["ack_seq"].address, [record.seq])
            pub.store.write(UNIT, F["command_code"].address, [2, i % 65535 + 1])
        done.set()

    thread = threading.Thread(target=produce)
    thread.start()
    seen = set()
    try:
        for _ in range(500):
            r = client.read_holding_registers(reg.RECORD_FIRST, count=reg.RECORD_LAST - reg.RECORD_FIRST + 1,
                                              device_id=UNIT)
            m = reg.decode_block(r.registers, first=reg.RECORD_FIRST)
            if m["target_seq"] == 0:
                assert m["target_x"] == m["target_y"] == m["target_class"] == m["target_tilt"] == 0
                continue
            i = int(m["target_seq"]) - 1
            assert (m["target_x"], m["target_y"], m["target_h"]) == pytest.approx((i * 20.5, -i * 30.0, i * 0.5))
            assert (m["target_class"], m["target_yaw"]) == (i % 50, pytest.approx(i * 0.25))
            assert (m["target_tilt"], m["target_tilt_low_confidence"]) == (pytest.approx((i % 41) * 0.5 - 10), i % 2)
            seen.add(i)
    finally:
        thread.join(30)
    assert done.is_set() and len(seen) > 10, len(seen)


def test_allowlist_refuses_other_clients() -> None:
    pub = ModbusPublisher(ModbusConfig(enabled=True, port=free_port(), allow=("127.0.0.2",)), lambda a: None)
    pub.start()
    try:
        with socket.create_connection(("127.0.0.1", pub.port), timeout=2) as raw:
            raw.sendall(bytes([0, 1, 0, 0, 0, 6, UNIT, 3, 0, 0, 0, 1]))  # a valid FC3 request
            try:
                reply = raw.recv(64)
            except ConnectionResetError:
                reply = b""
        assert reply == b""  # closed without an answer
    finally:
        pub.stop()


def test_restart_changes_epoch_and_stop_is_quick() -> None:
    port = free_port()
    epochs = []
    for _ in range(2):
        pub = ModbusPublisher(ModbusConfig(enabled=True, port=port), lambda a: None)
        pub.start()
        c = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
        assert c.connect()
        epochs.append(read_map(c)["epoch"])
        c.close()
        t0 = time.monotonic()
        pub.stop()
        assert time.monotonic() - t0 < 1.0
        assert not any(t.name == "modbus" and t.is_alive() for t in threading.enumerate())
    assert epochs[0] != epochs[1]


def test_mbpoll_reads_protocol_version(publisher, require_tool: Callable[[str], str]) -> None:
    mbpoll = require_tool("mbpoll")
    pub, _ = publisher
    out = subprocess.run([mbpoll, "-m", "tcp", "-a", str(UNIT), "-r", "1", "-c", "10", "-t", "4", "-1", "-o", "2",
                          "-p", str(pub.port), "127.0.0.1"], capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stdout + out.stderr
    line = next(ln for ln in out.stdout.splitlines() if ln.strip().startswith("[1]:"))
    assert int(line.split(":")[1].split()[0]) == reg.PROTOCOL_VERSION


def test_mbpoll_reads_the_tilt_and_the_grasp_of_a_leaning_part(publisher, require_tool: Callable[[str], str]) -> None:
    mbpoll = require_tool("mbpoll")
    pub, _ = publisher
    pub.set_robot(TILTED_ROBOT)
    pub.publish(Cycle(1, [LEANING]))

    def poll(first: int, count: int, kind: str) -> list[int]:
        """``count`` values from the 0-based ``first`` address (mbpoll counts registers from 1)."""
        out = subprocess.run([mbpoll, "-m", "tcp", "-a", str(UNIT), "-r", str(first + 1), "-c", str(count), "-t",
                              kind, "-B", "-1", "-o", "2", "-p", str(pub.port), "127.0.0.1"],
                             capture_output=True, text=True, timeout=20)
        assert out.returncode == 0, out.stdout + out.stderr
        return [int(ln.split(":")[1].split()[0]) for ln in out.stdout.splitlines() if ln.strip().startswith("[")]

    tilt, unsure = poll(F["target_tilt"].address, 2, "4")  # mbpoll shows 16-bit registers unsigned
    assert (tilt - 0x10000 if tilt >= 0x8000 else tilt, unsure) == (-1437, 0)
    grasp = np.array(poll(F["robot_grasp_rx"].address, 3, "4:int")) / 10000
    axes = expected_tool_axes(np.asarray(TILTED_ROBOT.R), LEANING.yaw_deg, LEANING.tilt_deg)
    assert angle_between_deg(grasp, axes) < 0.02


def test_rtu_over_a_pseudo_terminal_pair(tmp_path: Path, require_tool: Callable[[str], str]) -> None:
    socat = require_tool("socat")
    a, b = tmp_path / "a", tmp_path / "b"
    proc = subprocess.Popen([socat, f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pub = None
    try:
        deadline = time.monotonic() + 5
        while not (a.exists() and b.exists()) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert a.exists() and b.exists(), "socat did not create the pty pair"
        cfg = ModbusConfig(enabled=True, tcp_enabled=False, rtu_enabled=True, rtu_device=str(a), baud=19200,
                           parity="N")
        pub = ModbusPublisher(cfg, lambda a: None)
        pub.start()
        pub.publish(Cycle(3, [Tgt((10.0, 20.0, 30.0))]))
        c = ModbusSerialClient(str(b), baudrate=19200, parity="N", stopbits=1, bytesize=8, timeout=2, retries=1)
        assert c.connect()
        try:
            r = c.read_holding_registers(0, count=reg.MAP_SIZE, device_id=UNIT)
            assert not r.isError(), r
            m = reg.decode_block(r.registers)
            assert m["protocol_version"] == reg.PROTOCOL_VERSION and (m["target_seq"], m["target_x"]) == (1, 10.0)
            r = c.read_holding_registers(reg.MAP_SIZE, count=1, device_id=UNIT)
            assert r.isError() and r.exception_code == 2
        finally:
            c.close()
    finally:
        if pub is not None:
            pub.stop()
        proc.terminate()
        proc.wait(5)


def test_handshake_memory_expires_after_memory_cycles() -> None:
    hs = Handshake(memory_cycles=2)
    r = hs.offer([Tgt((0, 0, 0))], 1)
    assert r is not None and hs.on_ack(r.seq) and hs.on_command(2, 1) == [Action("next")]
    assert hs.offer([Tgt((0, 0, 0))], 3) is None and hs.remaining == 0
    again = hs.offer([Tgt((0, 0, 0))], 4)
    assert again is not None and again.seq == 2


def test_config_rejects_bad_values() -> None:
    for bad in ({"parity": "X"}, {"word_order": "middle"}, {"unit_id": 0}, {"stop_bits": 3},
                {"rtu_enabled": True}):
        with pytest.raises(ValueError):
            ModbusConfig(**bad)  # type: ignore[arg-type]


def test_other_unit_ids_get_gateway_exception(publisher, client) -> None:
    r = client.read_holding_registers(0, count=1, device_id=UNIT + 1)
    assert r.isError() and r.exception_code == 0x0B
    assert read_map(client)["protocol_version"] == reg.PROTOCOL_VERSION


def test_start_fails_cleanly_when_the_port_is_taken(publisher) -> None:
    other = ModbusPublisher(ModbusConfig(enabled=True, port=publisher[0].port), lambda a: None)
    with pytest.raises(RuntimeError):
        other.start(timeout_s=3)
    assert read_map_port(publisher[0].port)["epoch"] == publisher[0].epoch


def read_map_port(port: int) -> dict[str, float]:
    """The map read by a fresh client on ``port``."""
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
    assert c.connect()
    try:
        return read_map(c)
    finally:
        c.close()
