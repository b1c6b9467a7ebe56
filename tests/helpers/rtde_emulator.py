"""Emulated UR controller (RTDE server side, port 30004) for testing the real ``ur_rtde`` 1.6.5 library.

Run it in its own process, never as a thread of the process that uses ``ur_rtde`` (its constructors hold the
GIL while connecting)::

    python tests/helpers/rtde_emulator.py --host 127.0.0.2 --port 30004 --control-port 30005 --state-file state.json

or ``multiprocessing.get_context("spawn").Process(target=run_emulator, args=("127.0.0.2",))``.

Side channel for tests and the "robot program": a JSON-lines TCP server on ``host:control_port``. Requests
``{"op": "state"}`` → ``{"inputs": {...}, "outputs": {...}, "clients": n, "packets": n}`` and
``{"op": "set", "outputs": {"output_int_register_36": 7}}`` → ``{"ok": true}``. With ``--state-file`` the
same state is also written atomically (JSON) whenever a client writes inputs.

Tests start it with :class:`Emulator` (its own process, bounded start-up and stop).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

PROTOCOL_VERSION = 2
CONTROLLER_VERSION = (5, 11, 0, 0)
HEADER = struct.Struct(">HB")

# struct format (without byte order) of each RTDE type.
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

# Output variables (controller → client) that ur_rtde 1.6.5's RTDEReceiveInterface requests, plus common extras.
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D",
    "target_qd": "VECTOR6D",
    "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D",
    "target_moment": "VECTOR6D",
    "actual_q": "VECTOR6D",
    "actual_qd": "VECTOR6D",
    "actual_current": "VECTOR6D",
    "joint_control_output": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D",
    "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D",
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "ft_raw_wrench": "VECTOR6D",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": "VECTOR6D",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
}

# Input variables (client → controller) that ur_rtde 1.6.5's RTDEIOInterface sets up, besides the registers.
INPUT_TYPES: dict[str, str] = {
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
}

# Non-zero defaults so the emulated robot looks powered on, in normal safety mode and at full speed.
OUTPUT_DEFAULTS: dict[str, Any] = {
    "robot_mode": 7,
    "safety_mode": 1,
    "safety_status": 1,
    "joint_mode": [253] * 6,
    "speed_scaling": 1.0,
    "target_speed_fraction": 1.0,
    "runtime_state": 1,
    "robot_status_bits": 0b11,
    "safety_status_bits": 0b1,
    "actual_main_voltage": 48.0,
    "actual_robot_voltage": 48.0,
}


def register_type(name: str) -> str | None:
    """RTDE type of a numbered register variable (``input_int_register_42`` → INT32), or None."""
    for prefix, kind in (("int_register_", "INT32"), ("double_register_", "DOUBLE"), ("bit_register_", "BOOL")):
        for side in ("input_", "output_"):
            head = side + prefix
            if name.startswith(head) and name[len(head) :].isdigit():
                return kind
    return None


def variable_type(name: str, inputs: bool) -> str:
    """RTDE type of a variable in an input (``inputs=True``) or output recipe; ``NOT_FOUND`` when unknown."""
    kind = register_type(name)
    if kind is not None and name.startswith("input_" if inputs else "output_"):
        return kind
    table = INPUT_TYPES if inputs else OUTPUT_TYPES
    return table.get(name, "NOT_FOUND")


def default_value(kind: str) -> Any:
    """Zero value of an RTDE type."""
    fmt = TYPE_FORMATS[kind]
    if fmt[0].isdigit():
        zero: Any = 0.0 if fmt[-1] == "d" else 0
        return [zero] * int(fmt[:-1])
    return {"?": False, "d": 0.0}.get(fmt, 0)


def pack_values(types: list[str], values: list[Any]) -> bytes:
    """Big-endian encoding of ``values`` by their RTDE ``types``."""
    out = bytearray()
    for kind, value in zip(types, values, strict=True):
        fmt = ">" + TYPE_FORMATS[kind]
        out += struct.pack(fmt, *value) if isinstance(value, list | tuple) else struct.pack(fmt, value)
    return bytes(out)


def unpack_values(types: list[str], payload: bytes) -> list[Any]:
    """Decode a data package payload (after the recipe id) by the recipe's RTDE ``types``."""
    values: list[Any] = []
    offset = 0
    for kind in types:
        fmt = ">" + TYPE_FORMATS[kind]
        items = struct.unpack_from(fmt, payload, offset)
        offset += struct.calcsize(fmt)
        values.append(list(items) if len(items) > 1 else items[0])
    return values


def packet(kind: str, body: bytes = b"") -> bytes:
    """One RTDE packet: ``uint16 size, uint8 type`` then the body."""
    return HEADER.pack(HEADER.size + len(body), ord(kind)) + body


class EmulatedController:
    """RTDE server (protocol 2) with a register store, output data packages at ``rate_hz`` and a JSON side channel."""

    def __init__(
        self,
        host: str = "127.0.0.2",
        port: int = 30004,
        control_port: int = 30005,
        state_file: Path | None = None,
        rate_hz: float = 50.0,
    ) -> None:
        """Prepare (not yet bind) an emulator on ``host:port`` with its side channel on ``host:control_port``."""
        self.host = host
        self.port = port
        self.control_port = control_port
        self.state_file = state_file
        self.period = 1.0 / rate_hz
        self.lock = threading.RLock()
        self.inputs: dict[str, Any] = {}
        self.outputs: dict[str, Any] = dict(OUTPUT_DEFAULTS)
        self.clients = 0
        self.packets = 0
        self.started_at = time.monotonic()
        self.stop_event = threading.Event()
        self.servers: list[socket.socket] = []

    # ----- state -----
    def state(self) -> dict[str, Any]:
        """Snapshot of inputs written by clients, outputs served, and counters."""
        with self.lock:
            return {
                "inputs": dict(self.inputs),
                "outputs": dict(self.outputs),
                "clients": self.clients,
                "packets": self.packets,
            }

    def set_outputs(self, values: dict[str, Any]) -> None:
        """Set output variables (registers, ``actual_q``…), as a robot program would."""
        with self.lock:
            self.outputs.update(values)

    def _write_state_file(self) -> None:
        """Atomically dump the state to ``state_file`` (if configured)."""
        if self.state_file is None:
            return
        tmp = self.state_file.with_name(self.state_file.name + ".tmp")
        tmp.write_text(json.dumps(self.state()))
        os.replace(tmp, self.state_file)

    def output_value(self, name: str, kind: str) -> Any:
        """Current value of output variable ``name`` (caller holds the lock)."""
        if name == "timestamp":
            return time.monotonic() - self.started_at
        return self.outputs.get(name, default_value(kind))

    # ----- servers -----
    def _listen(self, port: int) -> socket.socket:
        """Bound, listening TCP socket on ``host:port``."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.host, port))
        sock.listen(8)
        sock.settimeout(0.2)
        self.servers.append(sock)
        return sock

    def serve_forever(self) -> None:
        """Bind both ports, print ``READY``, and serve until ``stop()`` (or the process is terminated)."""
        rtde = self._listen(self.port)
        control = self._listen(self.control_port)
        threading.Thread(target=self._accept_loop, args=(control, self._control_client), daemon=True).start()
        print(f"READY {self.host} {self.port} {self.control_port}", flush=True)
        self._accept_loop(rtde, self._rtde_client)

    def stop(self) -> None:
        """Ask the accept and client loops to end."""
        self.stop_event.set()

    def _accept_loop(self, server: socket.socket, handler: Any) -> None:
        """Accept connections until stopped, one daemon thread per client."""
        while not self.stop_event.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=handler, args=(conn,), daemon=True).start()
        server.close()

    def _control_client(self, conn: socket.socket) -> None:
        """Serve JSON-lines requests on the side channel."""
        with conn, conn.makefile("rwb") as stream:
            for line in stream:
                try:
                    request = json.loads(line)
                    if request.get("op") == "set":
                        self.set_outputs(request["outputs"])
                        reply: dict[str, Any] = {"ok": True}
                    elif request.get("op") == "state":
                        reply = self.state()
                    else:
                        reply = {"ok": False, "error": f"unknown op {request.get('op')!r}"}
                except (ValueError, KeyError, TypeError) as exc:
                    reply = {"ok": False, "error": str(exc)}
                stream.write(json.dumps(reply).encode() + b"\n")
                stream.flush()

    def _rtde_client(self, conn: socket.socket) -> None:
        """Serve one RTDE connection: handshake, recipes, start/pause and data packages both ways."""
        with self.lock:
            self.clients += 1
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        session = _Session(self, conn)
        try:
            session.run()
        except (OSError, struct.error, ValueError):
            pass
        finally:
            conn.close()
            with self.lock:
                self.clients -= 1


class _Session:
    """State of one RTDE client connection."""

    def __init__(self, controller: EmulatedController, conn: socket.socket) -> None:
        """Bind the session to its controller and socket."""
        self.ctl = controller
        self.conn = conn
        self.buffer = b""
        self.next_recipe = 1
        self.input_recipes: dict[int, tuple[list[str], list[str]]] = {}
        self.output_recipe: tuple[int, list[str], list[str]] | None = None
        self.output_period = controller.period
        self.running = False

    def run(self) -> None:
        """Event loop: read packets, and while started send an output package every period."""
        next_send = time.monotonic()
        while not self.ctl.stop_event.is_set():
            timeout = max(0.0, next_send - time.monotonic()) if self.running else 0.2
            readable, _, _ = select.select([self.conn], [], [], timeout)
            if readable:
                chunk = self.conn.recv(65536)
                if not chunk:
                    return
                self.buffer += chunk
                self._drain()
            if self.running and time.monotonic() >= next_send:
                self._send_outputs()
                next_send = max(next_send + self.output_period, time.monotonic() - self.output_period)

    def _drain(self) -> None:
        """Handle every complete packet in the buffer."""
        while len(self.buffer) >= HEADER.size:
            size, kind = HEADER.unpack_from(self.buffer)
            if size < HEADER.size:
                raise ValueError(f"bad RTDE packet size {size}")
            if len(self.buffer) < size:
                return
            body, self.buffer = self.buffer[HEADER.size : size], self.buffer[size:]
            self._handle(chr(kind), body)

    def _handle(self, kind: str, body: bytes) -> None:
        """Reply to one client packet."""
        if kind == "V":
            (version,) = struct.unpack(">H", body[:2])
            self.conn.sendall(packet("V", struct.pack(">B", int(version == PROTOCOL_VERSION))))
        elif kind == "v":
            self.conn.sendall(packet("v", struct.pack(">IIII", *CONTROLLER_VERSION)))
        elif kind == "O":
            (frequency,) = struct.unpack(">d", body[:8])
            names = _names(body[8:])
            types = [variable_type(name, inputs=False) for name in names]
            recipe = self._new_recipe()
            if "NOT_FOUND" not in types:
                self.output_recipe = (recipe, names, types)
                if frequency > 0:
                    self.output_period = 1.0 / min(frequency, 1.0 / self.ctl.period)
            self.conn.sendall(packet("O", struct.pack(">B", recipe) + ",".join(types).encode()))
        elif kind == "I":
            names = _names(body)
            types = [variable_type(name, inputs=True) for name in names]
            recipe = self._new_recipe() if "NOT_FOUND" not in types else 0
            if recipe:
                self.input_recipes[recipe] = (names, types)
            self.conn.sendall(packet("I", struct.pack(">B", recipe) + ",".join(types).encode()))
        elif kind == "S":
            self.running = self.output_recipe is not None
            self.conn.sendall(packet("S", b"\x01"))
        elif kind == "P":
            self.running = False
            self.conn.sendall(packet("P", b"\x01"))
        elif kind == "U":
            self._receive_inputs(body)
        # "M" (text message from the client) and anything else: ignored, as the controller logs them.

    def _new_recipe(self) -> int:
        """Next recipe id of this connection (1…255)."""
        recipe = self.next_recipe
        self.next_recipe = min(self.next_recipe + 1, 255)
        return recipe

    def _receive_inputs(self, body: bytes) -> None:
        """Store the values of an input data package in the register store."""
        recipe = body[0]
        if recipe not in self.input_recipes:
            return
        names, types = self.input_recipes[recipe]
        values = unpack_values(types, body[1:])
        with self.ctl.lock:
            self.ctl.inputs.update(zip(names, values, strict=True))
            self.ctl.packets += 1
            self.ctl._write_state_file()  # under the lock: the file is never behind the side channel

    def _send_outputs(self) -> None:
        """Send one output data package with the current values."""
        assert self.output_recipe is not None
        recipe, names, types = self.output_recipe
        with self.ctl.lock:
            values = [self.ctl.output_value(name, kind) for name, kind in zip(names, types, strict=True)]
        self.conn.sendall(packet("U", struct.pack(">B", recipe) + pack_values(types, values)))


def _names(raw: bytes) -> list[str]:
    """Variable names of a setup request (comma separated; ur_rtde leaves a trailing comma)."""
    return [name for name in raw.decode().split(",") if name]


def run_emulator(
    host: str = "127.0.0.2",
    port: int = 30004,
    control_port: int = 30005,
    state_file: str | None = None,
    rate_hz: float = 50.0,
) -> None:
    """Process entry point (also for ``multiprocessing`` with the 'spawn' context)."""
    controller = EmulatedController(host, port, control_port, Path(state_file) if state_file else None, rate_hz)
    controller.serve_forever()


class ControlClient:
    """Client of the emulator's JSON-lines side channel."""

    def __init__(self, host: str, port: int = 30005, timeout: float = 5.0) -> None:
        """Connect to ``host:port``."""
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.stream = self.sock.makefile("rwb")

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one request and return the reply."""
        self.stream.write(json.dumps(message).encode() + b"\n")
        self.stream.flush()
        line = self.stream.readline()
        if not line:
            raise ConnectionError("emulator closed the control connection")
        reply: dict[str, Any] = json.loads(line)
        return reply

    def state(self) -> dict[str, Any]:
        """The emulator's state (inputs, outputs, counters)."""
        return self.request({"op": "state"})

    def set_outputs(self, **values: Any) -> None:
        """Set output variables, e.g. ``set_outputs(output_int_register_36=5)``."""
        self.request({"op": "set", "outputs": values})

    def close(self) -> None:
        """Close the connection."""
        with contextlib.suppress(OSError):
            self.stream.close()
            self.sock.close()


class Emulator:
    """A running emulator process on one loopback address, with its side channel."""

    def __init__(self, host: str, state_file: Path) -> None:
        """Start this emulator on ``host`` and wait (bounded) for its READY line."""
        self.host = host
        self.state_file = state_file
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--host", host, "--state-file", str(state_file),
             "--rate", "50"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], 5.0)
        line = self.proc.stdout.readline() if ready else ""
        if not line.startswith("READY"):
            self.stop()
            raise RuntimeError(f"emulator on {host} did not start: {line!r} {self.proc.stderr.read()!r}")
        self.control = ControlClient(host)

    def wait_inputs(self, ready: Callable[[dict[str, Any]], bool], timeout: float = 5.0) -> dict[str, Any]:
        """Poll the emulator's input store (bounded) until ``ready(inputs)``; return the last inputs seen."""
        deadline = time.monotonic() + timeout
        inputs: dict[str, Any] = self.control.state()["inputs"]
        while not ready(inputs) and time.monotonic() < deadline:
            time.sleep(0.02)
            inputs = self.control.state()["inputs"]
        return inputs

    def stop(self) -> None:
        """Terminate the emulator process (kill it if it does not exit within 3 s)."""
        if hasattr(self, "control"):
            self.control.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=3)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=3)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python tests/helpers/rtde_emulator.py --host 127.0.0.2``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.2")
    parser.add_argument("--port", type=int, default=30004)
    parser.add_argument("--control-port", type=int, default=30005)
    parser.add_argument("--state-file", default=None)
    parser.add_argument("--rate", type=float, default=50.0, help="output data packages per second (max)")
    args = parser.parse_args(argv)
    run_emulator(args.host, args.port, args.control_port, args.state_file, args.rate)
    return 0


if __name__ == "__main__":
    sys.exit(main())
