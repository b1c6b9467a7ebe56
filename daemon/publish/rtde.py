"""Targets for a UR robot over RTDE, through ur_rtde running in a supervised child process.

ur_rtde holds the GIL while it connects, a controller that accepts TCP but never answers freezes every thread,
and destroying an interface whose peer closed can abort the process (DESIGN.md). So the library lives in a
worker process (daemon/publish/worker.py); a thread of the daemon talks to it with a timeout, kills and
restarts it when it does not answer, and reports ``robot disconnected`` meanwhile. The pipeline only hands
over its latest cycle, so nothing here can stall it.

Registers (upper range, clear of 47 that ur_rtde uses itself; its IO interface writes 42–46 only): input doubles
42–46 = x, y, z (m, robot base), yaw (rad about base z) and tilt (rad about the tool's y) of the grasp along the part
(daemon/publish/robot_frame.py): the TCP pose is ``pose_trans(p[x, y, z, rpy2rotvec([π, 0, yaw])], p[0, 0, 0,
0, tilt, 0])``. Input ints 42 = class id, 43 = flags (FLAG_*), 44 = daemon epoch, 45 = daemon state code (the
robot program waits while it is not READY), 46 = sequence number, written last; the robot program acks in
output int 36.
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from daemon.calibration import RobotTransform
from daemon.config import RtdeConfig
from daemon.publish.arbiter import Arbiter
from daemon.publish.handshake import Handshake, TargetRecord
from daemon.publish.publisher import CycleLike, NoCycle
from daemon.publish.robot_frame import base_axis_rad, base_point_mm
from daemon.publish.worker import SupervisedWorker
from daemon.states import State

log = logging.getLogger("binpick.rtde")

POSE_REGISTERS = (42, 43, 44, 45, 46)
"""Input doubles: x, y, z (m, robot base), yaw (rad about base z) and tilt (rad about the tool's y) of the grasp."""
CLASS_REGISTER, FLAG_REGISTER, EPOCH_REGISTER, STATE_REGISTER, SEQ_REGISTER = 42, 43, 44, 45, 46
"""Input ints: class id, flags, daemon epoch, daemon state code, sequence number (written last)."""
FLAG_LOW_CONFIDENCE, FLAG_TILT_UNSURE = 1, 2
"""Bits of the flags register: the height came from the configured part height (depth missing); the depth could
not say how the part leans (the tilt is 0)."""
ACK_REGISTER = 36
"""Output int the robot program writes the picked sequence number to."""


def _worker(host: str, conn: Connection) -> None:
    """The child process: ur_rtde interfaces, serving 'write' and 'read' requests until the pipe closes."""
    import os

    import rtde_io
    import rtde_receive

    receive = rtde_receive.RTDEReceiveInterface(host, 10.0, use_upper_range_registers=True)
    io = rtde_io.RTDEIOInterface(host, use_upper_range_registers=True)
    conn.send(("ready", None))
    while True:
        try:
            op, arg = conn.recv()
        except EOFError:
            os._exit(0)  # skip the destructors: with a vanished peer they can abort the process
        try:
            if op == "write":
                ok = all(io.setInputDoubleRegister(int(i), float(v)) for i, v in arg["double"])
                ok = ok and all(io.setInputIntRegister(int(i), int(v)) for i, v in arg["int"])
                conn.send(("ok", bool(ok and receive.isConnected())))
            else:
                conn.send(("ok", {"connected": receive.isConnected(),
                                  "ack": receive.getOutputIntRegister(ACK_REGISTER)}))
        except Exception as e:  # the library raises RuntimeError on a lost socket
            conn.send(("error", str(e)))


class RtdePublisher:
    """Publishes one target at a time to the robot; a new one only after the robot acknowledged the last, from a
    READY frame at most ``max_age_s`` old, never a part ``arbiter`` gave another consumer; and the daemon's state."""

    name = "rtde"

    def __init__(self, config: RtdeConfig, robot: RobotTransform, *, arbiter: Arbiter | None = None,
                 max_age_s: float = math.inf) -> None:
        self.config = config
        self.robot = robot
        self.handshake = Handshake(max_age_s=max_age_s, arbiter=arbiter, owner=self.name)
        self.epoch = secrets.randbits(31)
        self.connected = False
        self.faults = 0
        self._worker = SupervisedWorker(_worker, config.host)
        self._retry_at = 0.0
        self._written: int | None = None
        """Sequence number of the target in the robot's registers (None: rewrite it)."""
        self._state_written: int | None = None
        """State code in the robot's state register (None: rewrite it)."""
        self._lock = threading.Lock()
        self._latest: CycleLike | None = None
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    def _start(self) -> None:
        try:
            self._worker.start(self.config.timeout_s * 3)
        except TimeoutError:
            raise TimeoutError(f"robot controller {self.config.host} did not answer") from None
        self._written = self._state_written = None

    def _call(self, op: str, arg: Any = None) -> Any:
        try:
            return self._worker.call(op, arg, timeout_s=self.config.timeout_s)
        except TimeoutError:
            raise TimeoutError("robot interface did not answer") from None

    def _fail(self, reason: str) -> None:
        if self.connected or self._worker.running:
            log.warning("robot disconnected: %s", reason)
        self.faults += 1
        self.connected = False
        self._worker.kill()
        self._retry_at = time.monotonic() + self.config.restart_s

    def to_robot(self, record: TargetRecord) -> tuple[list[tuple[int, float]], list[tuple[int, int]]]:
        """Register writes for one target (board mm → robot base m, the grasp along the part), the sequence number
        last."""
        p = base_point_mm(self.robot, record.position_mm) / 1000.0
        yaw, tilt = base_axis_rad(self.robot, record.yaw_deg, record.tilt_deg)
        doubles = list(zip(POSE_REGISTERS, (p[0], p[1], p[2], yaw, tilt), strict=True))
        flags = ((FLAG_LOW_CONFIDENCE if record.low_confidence else 0)
                 | (FLAG_TILT_UNSURE if record.tilt_low_confidence else 0))
        ints = [(CLASS_REGISTER, record.class_id), (FLAG_REGISTER, flags), (EPOCH_REGISTER, self.epoch),
                (SEQ_REGISTER, record.seq)]
        return doubles, ints

    def start(self) -> None:
        """Run the robot side in a thread of its own: ``publish`` only hands it the latest cycle."""
        self._thread = threading.Thread(target=self._run, name="rtde", daemon=True)
        self._thread.start()

    def publish(self, cycle: CycleLike) -> None:
        """Called by the pipeline after each cycle; returns at once (the robot thread picks it up)."""
        with self._lock:
            self._latest = cycle

    def state(self, state: State, message: str) -> None:
        """A state without a cycle (camera lost, stopping): the robot thread goes on with no targets."""
        with self._lock:
            number = self._latest.number if self._latest is not None else 0
            self._latest = NoCycle(state, message, number)

    def set_robot(self, robot: RobotTransform | None) -> None:
        """A new board → robot transform: the target in the registers is rewritten with it (same sequence)."""
        if robot is None:
            raise ValueError("RTDE needs a board → robot transform")
        with self._lock:
            self.robot = robot
            self._written = None

    def link_problem(self) -> str | None:
        """Why the robot cannot be reached, or None while connected."""
        return None if self.connected else f"robot {self.config.host} not connected"

    def _run(self) -> None:
        while not self._stopping.is_set():
            with self._lock:
                cycle = self._latest
            if cycle is not None:
                self.step(cycle)
            self._stopping.wait(0.05)

    def step(self, cycle: CycleLike) -> TargetRecord | None:
        """One round: keep the worker alive, read the robot's ack, write the state and a new target when it is
        time."""
        if not self._worker.running:
            if time.monotonic() < self._retry_at:
                return None
            try:
                self._start()
                self.connected = True
                log.info("robot connected: %s", self.config.host)
                if self.handshake.current is None:  # never reuse the number the robot acked last
                    self.handshake.seq = int(self._call("read")["ack"]) & 0xFFFF
            except (TimeoutError, EOFError, OSError) as e:
                self._fail(str(e))
                return None
        try:
            state = self._call("read")
            if not state["connected"]:
                raise ConnectionError("controller closed the connection")
            if self.handshake.on_ack(int(state["ack"])):
                self.handshake.advance()
            daemon_state = State(cycle.state)
            if int(daemon_state) != self._state_written:
                self._write([], [(STATE_REGISTER, int(daemon_state))])
                self._state_written = int(daemon_state)
            with self._lock:
                record = self.handshake.offer(list(cycle.targets), int(cycle.number),
                                              ready=daemon_state.publishes_picks,
                                              captured_at=getattr(cycle, "captured_at", None))
                write = record is not None and record.seq != self._written
                doubles, ints = self.to_robot(record) if write and record is not None else ([], [])
            if write and record is not None:
                self._write(doubles, ints)
                self._written = record.seq
            return record
        except (TimeoutError, ConnectionError, EOFError, OSError) as e:
            self._fail(str(e))
            return None

    def _write(self, doubles: list[tuple[int, float]], ints: list[tuple[int, int]]) -> None:
        """Register writes through the worker, in order; raises when the controller did not take them."""
        if not self._call("write", {"double": doubles, "int": ints}):
            raise ConnectionError("write not accepted")

    def stop(self) -> None:
        """Stop the robot thread, tell a connected robot the daemon is stopping, end the worker."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(self.config.timeout_s * 4)
        if self.connected and self._worker.running:
            try:
                self._write([], [(STATE_REGISTER, int(State.STOPPING))])
            except (TimeoutError, ConnectionError, EOFError, OSError) as e:
                log.info("robot not told of the stop: %s", e)
        self._worker.kill()

