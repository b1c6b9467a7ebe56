"""The emulated UR controller (tests/helpers/rtde_emulator.py) against raw RTDE packets and the real ur_rtde 1.6.5.

The emulator always runs in its own process (ur_rtde holds the GIL while connecting) and every ur_rtde call
runs in a child interpreter with a timeout (a silent controller can freeze the caller; destroying an interface
whose peer closed can abort the process), so no test can hang. Port 30004 is fixed: each emulator gets its
own loopback address.
"""

from __future__ import annotations

import json
import multiprocessing
import select
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers.rtde_emulator import HEADER, ControlClient, Emulator, packet, run_emulator

CHILD_TIMEOUT = 15.0

pytestmark = pytest.mark.timeout(20)


def start_emulator(host: str, tmp_path: Path) -> Iterator[Emulator]:
    """Yield a running emulator on ``host`` and stop it afterwards."""
    emulator = Emulator(host, tmp_path / f"state-{host}.json")
    try:
        yield emulator
    finally:
        emulator.stop()


@pytest.fixture
def emulator2(tmp_path: Path) -> Iterator[Emulator]:
    """Emulator on 127.0.0.2."""
    yield from start_emulator("127.0.0.2", tmp_path)


@pytest.fixture
def emulator3(tmp_path: Path) -> Iterator[Emulator]:
    """Emulator on 127.0.0.3."""
    yield from start_emulator("127.0.0.3", tmp_path)


CHILD_PRELUDE = """
import json, os, sys, time
import rtde_io, rtde_receive
HOST = sys.argv[1]
def done(result):
    print(json.dumps(result), flush=True)
    os._exit(0)  # skip the interfaces' destructors: with a vanished peer they can abort (exit 134)
"""


def run_child(body: str, host: str) -> dict[str, Any]:
    """Run ur_rtde code in a child interpreter (bounded) and return the JSON it printed last."""
    proc = subprocess.run(
        [sys.executable, "-c", CHILD_PRELUDE + body, host],
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT,
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert proc.returncode == 0 and lines, f"child failed rc={proc.returncode}: {proc.stdout!r} {proc.stderr!r}"
    result: dict[str, Any] = json.loads(lines[-1])
    return result


def recv_packet(sock: socket.socket) -> tuple[str, bytes]:
    """Read one RTDE packet (type, body) from a raw socket."""

    def exact(n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("emulator closed the connection")
            data += chunk
        return data

    size, kind = HEADER.unpack(exact(HEADER.size))
    return chr(kind), exact(size - HEADER.size)


def test_raw_protocol_with_spawned_emulator() -> None:
    """Handshake, recipes, inputs and outputs over raw packets; emulator started via multiprocessing 'spawn'."""
    host = "127.0.0.4"
    ctx = multiprocessing.get_context("spawn")
    proc = ctx.Process(target=run_emulator, args=(host, 30004, 30005, None, 50.0), daemon=True)
    proc.start()
    try:
        sock = None
        for _ in range(100):
            try:
                sock = socket.create_connection((host, 30004), timeout=5)
                break
            except OSError:
                time.sleep(0.05)
        assert sock is not None, "spawned emulator did not listen within 5 s"
        with sock:
            sock.sendall(packet("V", struct.pack(">H", 1)))
            assert recv_packet(sock) == ("V", b"\x00")
            sock.sendall(packet("V", struct.pack(">H", 2)))
            assert recv_packet(sock) == ("V", b"\x01")
            sock.sendall(packet("v"))
            assert struct.unpack(">IIII", recv_packet(sock)[1]) == (5, 11, 0, 0)

            sock.sendall(packet("I", b"input_int_register_24,no_such_input,"))
            assert recv_packet(sock) == ("I", b"\x00INT32,NOT_FOUND")
            sock.sendall(packet("I", b"input_int_register_24,input_double_register_25,"))
            kind, body = recv_packet(sock)
            assert (kind, body[1:]) == ("I", b"INT32,DOUBLE")
            sock.sendall(packet("U", bytes([body[0]]) + struct.pack(">id", -7, 2.25)))

            names = b"timestamp,actual_q,robot_mode,output_int_register_24,"
            sock.sendall(packet("O", struct.pack(">d", 25.0) + names))
            kind, body = recv_packet(sock)
            assert (kind, body[1:]) == ("O", b"DOUBLE,VECTOR6D,INT32,INT32")
            recipe = body[0]
            control = ControlClient(host)
            control.set_outputs(output_int_register_24=99, actual_q=[0.5] * 6)
            assert control.state()["inputs"] == {"input_int_register_24": -7, "input_double_register_25": 2.25}
            control.close()
            sock.sendall(packet("S"))
            assert recv_packet(sock) == ("S", b"\x01")
            kind, body = recv_packet(sock)
            assert kind == "U" and body[0] == recipe
            timestamp, *q, mode, reg = struct.unpack(">d6dii", body[1:])
            assert timestamp >= 0 and q == [0.5] * 6 and mode == 7 and reg == 99
            sock.sendall(packet("P"))
            for _ in range(20):  # data packages already in flight may precede the pause reply
                kind, body = recv_packet(sock)
                if kind == "P":
                    break
            assert (kind, body) == ("P", b"\x01")
    finally:
        proc.terminate()
        proc.join(timeout=3)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=3)


IO_WRITE = """
io = rtde_io.RTDEIOInterface(HOST, use_upper_range_registers=True)
ints = [io.setInputIntRegister(i, 1000 + i) for i in range(42, 47)]
doubles = [io.setInputDoubleRegister(i, i + 0.25) for i in range(42, 47)]
errors = {}
for bad in (41, 47):
    try:
        errors[bad] = str(io.setInputIntRegister(bad, 1))
    except Exception as exc:
        errors[bad] = type(exc).__name__
done({"ints": ints, "doubles": doubles, "errors": errors})
"""


def test_io_interface_writes_input_registers(ur_rtde: None, emulator2: Emulator) -> None:
    """RTDEIOInterface (upper range) writes input int/double registers 42–46; the emulator stores them."""
    result = run_child(IO_WRITE, emulator2.host)
    assert result["ints"] == [True] * 5 and result["doubles"] == [True] * 5
    assert all(value != "True" for value in result["errors"].values()), result["errors"]
    expected = {f"input_double_register_{i}" for i in range(42, 47)}
    inputs = emulator2.wait_inputs(lambda got: expected <= got.keys())  # the emulator may lag the client's exit
    for i in range(42, 47):
        assert inputs[f"input_int_register_{i}"] == 1000 + i
        assert inputs[f"input_double_register_{i}"] == i + 0.25
    assert "input_int_register_47" in inputs  # ur_rtde's own command register
    saved = json.loads(emulator2.state_file.read_text())["inputs"]
    assert saved["input_int_register_46"] == 1046 and saved["input_double_register_42"] == 42.25


RECEIVE_READ = """
r = rtde_receive.RTDEReceiveInterface(HOST, 10.0, use_upper_range_registers=True)
deadline = time.monotonic() + 5
while time.monotonic() < deadline and r.getOutputIntRegister(36) != 136:
    time.sleep(0.02)
done({
    "connected": r.isConnected(),
    "ints": [r.getOutputIntRegister(i) for i in range(36, 44)],
    "doubles": [r.getOutputDoubleRegister(i) for i in range(36, 44)],
    "robot_mode": r.getRobotMode(),
    "q": r.getActualQ(),
})
"""


def test_receive_interface_reads_output_registers(ur_rtde: None, emulator2: Emulator) -> None:
    """Output int/double registers 36–43 set by the "robot program" are read by RTDEReceiveInterface."""
    values = {f"output_int_register_{i}": 100 + i for i in range(36, 44)}
    values |= {f"output_double_register_{i}": -i / 8 for i in range(36, 44)}
    emulator2.control.set_outputs(**values, actual_q=[0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    result = run_child(RECEIVE_READ, emulator2.host)
    assert result["connected"] is True
    assert result["ints"] == [100 + i for i in range(36, 44)]
    assert result["doubles"] == [-i / 8 for i in range(36, 44)]
    assert result["robot_mode"] == 7
    assert result["q"] == [0.1, -0.2, 0.3, -0.4, 0.5, -0.6]


HANDSHAKE = """
io = rtde_io.RTDEIOInterface(HOST, use_upper_range_registers=True)
r = rtde_receive.RTDEReceiveInterface(HOST, 10.0, use_upper_range_registers=True)
acks = []
for seq in (5, 6, 2**31 - 1):
    io.setInputDoubleRegister(43, seq * 0.5)  # data first, the sequence number last
    io.setInputIntRegister(42, seq)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and r.getOutputIntRegister(36) != seq:
        time.sleep(0.01)
    acks.append(r.getOutputIntRegister(36))
done({"acks": acks})
"""


def test_sequence_ack_handshake(ur_rtde: None, emulator2: Emulator) -> None:
    """PC writes data then a sequence; the emulated robot program acks it in output register 36."""
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD_PRELUDE + HANDSHAKE, emulator2.host], stdout=subprocess.PIPE, text=True
    )
    try:
        acked: list[int] = []
        deadline = time.monotonic() + CHILD_TIMEOUT
        while time.monotonic() < deadline and child.poll() is None:  # the "robot program", at ~50 Hz
            inputs = emulator2.control.state()["inputs"]
            seq = inputs.get("input_int_register_42")
            if seq is not None and (not acked or acked[-1] != seq):
                assert inputs["input_double_register_43"] == seq * 0.5
                emulator2.control.set_outputs(output_int_register_36=seq)
                acked.append(seq)
            time.sleep(0.02)
        out, _ = child.communicate(timeout=CHILD_TIMEOUT)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=3)
    assert json.loads(out.splitlines()[-1]) == {"acks": [5, 6, 2**31 - 1]}
    assert acked == [5, 6, 2**31 - 1]


DISCONNECT = """
r = rtde_receive.RTDEReceiveInterface(HOST, 10.0, use_upper_range_registers=True)
io = rtde_io.RTDEIOInterface(HOST, use_upper_range_registers=True)
print("CONNECTED", r.isConnected(), io.setInputIntRegister(42, 1), flush=True)
sys.stdin.readline()  # the parent stops the emulator, then writes a line
deadline = time.monotonic() + 5
while time.monotonic() < deadline and r.isConnected():
    time.sleep(0.02)
writes = []
for _ in range(5):  # the first write after the peer closed may still return True (it only reaches the buffer)
    try:
        writes.append(str(io.setInputIntRegister(42, 2)))
    except Exception as exc:
        writes.append(type(exc).__name__)
        break
    time.sleep(0.1)
done({"connected": r.isConnected(), "writes": writes})
"""


def test_client_notices_stopped_controller(ur_rtde: None, emulator3: Emulator) -> None:
    """After the controller process dies, isConnected() turns False and IO writes fail, without hanging."""
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD_PRELUDE + DISCONNECT, emulator3.host],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert child.stdin is not None and child.stdout is not None
    try:
        ready, _, _ = select.select([child.stdout], [], [], CHILD_TIMEOUT)
        line = child.stdout.readline() if ready else ""
        assert line.split() == ["CONNECTED", "True", "True"], line
        emulator3.stop()
        child.stdin.write("go\n")
        child.stdin.flush()
        out, _ = child.communicate(timeout=CHILD_TIMEOUT)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=3)
    result = json.loads(out.splitlines()[-1])
    assert result["connected"] is False
    assert result["writes"][-1] != "True", result  # 1.6.5 raises RuntimeError ("write: Broken pipe")
