"""Modbus TCP connections bounded: the connection limit and idle timeout, as rules and on the real server."""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers.processes import free_port
from pymodbus.client import ModbusTcpClient

from daemon.config import ConfigError, load_config
from daemon.publish import registers as reg
from daemon.publish.config import ModbusConfig
from daemon.publish.connections import IN_USE_S, ConnectionTable
from daemon.publish.modbus import ModbusPublisher

UNIT = 1
FC3_REQUEST = bytes([0, 1, 0, 0, 0, 6, UNIT, 3, 0, 0, 0, 1])  # read one holding register


# --- the rules -------------------------------------------------------------------------------------

def test_below_the_limit_everyone_is_admitted() -> None:
    table: ConnectionTable[str] = ConnectionTable(limit=3, idle_timeout_s=60)
    assert [table.admit(c, 0.0) for c in "abc"] == [(True, None)] * 3
    assert len(table) == 3


def test_at_the_limit_the_connection_idle_longest_makes_room() -> None:
    table: ConnectionTable[str] = ConnectionTable(limit=3, idle_timeout_s=60)
    for t, c in enumerate("abc"):
        table.admit(c, float(t))
    table.seen("a", 5.0)  # a polls; b has been silent longest
    assert table.admit("d", 10.0) == (True, "b")
    assert table.admit("e", 10.5) == (True, "c")
    assert len(table) == 3


def test_when_every_connection_is_in_use_the_newcomer_is_refused() -> None:
    table: ConnectionTable[str] = ConnectionTable(limit=2, idle_timeout_s=60)
    table.admit("plc", 0.0)
    table.admit("hmi", 0.0)
    table.seen("plc", 10.0)
    table.seen("hmi", 10.0 + IN_USE_S / 2)
    assert table.admit("newcomer", 10.0 + IN_USE_S * 0.99) == (False, None)
    assert table.admit("newcomer", 10.0 + IN_USE_S) == (True, "plc")  # plc has now been idle for IN_USE_S


def test_silent_connections_expire_and_forgotten_ones_free_their_place() -> None:
    table: ConnectionTable[str] = ConnectionTable(limit=2, idle_timeout_s=60)
    table.admit("a", 0.0)
    table.admit("b", 0.0)
    table.seen("b", 30.0)
    assert table.expired(59.9) == []
    assert table.expired(60.0) == ["a"]
    assert table.expired(200.0) == ["b"]
    assert len(table) == 0
    table.admit("c", 200.0)
    table.forget("c")
    table.forget("never admitted")
    assert len(table) == 0


@pytest.mark.parametrize(("text", "key", "expected"), [
    ("idle_timeout_s = 0", "modbus.idle_timeout_s", "expected a number > 0, got 0.0"),
    ("idle_timeout_s = -1.5", "modbus.idle_timeout_s", "expected a number > 0, got -1.5"),
    ("idle_timeout_s = nan", "modbus.idle_timeout_s", "expected a finite number, got nan"),
    ("idle_timeout_s = inf", "modbus.idle_timeout_s", "expected a finite number, got inf"),
    ("max_connections = 0", "modbus.max_connections", "expected an integer >= 1 and <= 1000, got 0"),
    ("max_connections = 100000", "modbus.max_connections", "expected an integer >= 1 and <= 1000, got 100000"),
])
def test_config_refuses_unusable_bounds_naming_the_key(tmp_path: Path, text: str, key: str, expected: str) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(f"[modbus]\n{text}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert (info.value.key, info.value.message) == (key, expected)


def test_defaults() -> None:
    config = ModbusConfig()
    assert (config.idle_timeout_s, config.max_connections) == (60.0, 16)


# --- the real server -------------------------------------------------------------------------------

@pytest.fixture
def start() -> Iterator:
    """``start(**config)``: a started TCP publisher on a free loopback port (stopped after the test)."""
    started: list[ModbusPublisher] = []

    def run(**config: object) -> ModbusPublisher:
        pub = ModbusPublisher(ModbusConfig(enabled=True, port=free_port(), unit_id=UNIT, **config), lambda a: None)
        pub.start()
        started.append(pub)
        return pub

    yield run
    for pub in started:
        pub.stop()


def idle_socket(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=2)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")  # RST on close
    return s


def closed_by_server(s: socket.socket, within_s: float = 2.0) -> bool:
    """True when the server closed ``s`` (EOF or reset) within ``within_s``; False when it stays open."""
    s.settimeout(within_s)
    try:
        return s.recv(1) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def answered(s: socket.socket) -> bool:
    """True when an FC3 request on ``s`` gets its response."""
    try:
        s.sendall(FC3_REQUEST)
        s.settimeout(2)
        return len(s.recv(64)) >= 9
    except OSError:
        return False


def test_a_fresh_plc_gets_in_past_idle_connections_and_the_idle_longest_is_dropped(start, caplog) -> None:
    pub = start(max_connections=3)
    caplog.set_level(logging.INFO, logger="daemon.publish.modbus")
    held = [idle_socket(pub.port) for _ in range(3)]
    oldest = held[0].getsockname()[1]
    try:
        assert answered(held[2])  # the newest one has sent a request; the other two are silent
        time.sleep(IN_USE_S + 0.2)
        client = ModbusTcpClient("127.0.0.1", port=pub.port, timeout=2, retries=0)
        assert client.connect()
        r = client.read_holding_registers(0, count=1, device_id=UNIT)
        assert not r.isError() and r.registers == [reg.PROTOCOL_VERSION]
        client.close()
        assert closed_by_server(held[0])
        assert not closed_by_server(held[1], 0.3) and answered(held[2])
    finally:
        for s in held:
            s.close()
    drops = [r.getMessage() for r in caplog.records if "to admit new clients" in r.getMessage()]
    assert drops == [f"modbus: closed 1 idle connection(s) to admit new clients at the limit of 3 "
                     f"(max_connections; last: 127.0.0.1:{oldest})"]


def test_at_the_limit_with_every_connection_in_use_newcomers_are_refused_with_one_line(start, caplog) -> None:
    pub = start(max_connections=2)
    caplog.set_level(logging.INFO, logger="daemon.publish.modbus")
    plcs = [idle_socket(pub.port) for _ in range(2)]
    try:
        refused = 0
        for _ in range(20):
            assert all(answered(s) for s in plcs)  # both keep polling: in use
            newcomer = idle_socket(pub.port)
            refused += closed_by_server(newcomer) and not answered(newcomer)
            newcomer.close()
        assert refused == 20
        assert all(answered(s) for s in plcs)
    finally:
        for s in plcs:
            s.close()
        lines = [r.getMessage() for r in caplog.records if "connections in use" in r.getMessage()]
        assert len(lines) == 1 and lines[0].startswith("modbus: refused 1 client(s), all 2 connections in use")
        pub.stop()  # the 19 held back are reported at the end
    lines = [r.getMessage() for r in caplog.records if "connections in use" in r.getMessage()]
    assert len(lines) == 2 and lines[1].startswith("modbus: refused 19 client(s)"), lines


def test_a_silent_connection_is_closed_after_the_idle_timeout_a_polling_one_is_not(start, caplog) -> None:
    pub = start(idle_timeout_s=0.6)
    caplog.set_level(logging.INFO, logger="daemon.publish.modbus")
    silent, polling = idle_socket(pub.port), idle_socket(pub.port)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            assert answered(polling)
            time.sleep(0.2)
        assert closed_by_server(silent, 0.1)
        assert answered(polling)
    finally:
        silent.close()
        polling.close()
    assert any(r.getMessage().startswith("modbus: closed 1 connection(s) silent for 0.6 s") for r in caplog.records)


def test_the_server_holds_no_more_descriptors_than_its_limit(start) -> None:
    pub = start(max_connections=4)
    before = len(os.listdir("/proc/self/fd"))
    socks = [idle_socket(pub.port) for _ in range(100)]
    try:
        time.sleep(0.5)  # accepted and refused
        server_side = len(os.listdir("/proc/self/fd")) - before - len(socks)
    finally:
        for s in socks:
            s.close()
    assert server_side <= 4 + 2, server_side  # the limit, and a connection being refused
