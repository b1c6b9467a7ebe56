"""Thin pymodbus 3.16 adapter: the register map served over Modbus TCP and/or RTU from its own thread and loop."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.datastore import ModbusServerContext
from pymodbus.exceptions import NoSuchIdException
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler

from daemon.calibration import RobotTransform
from daemon.log_limit import Throttle
from daemon.publish import registers as reg
from daemon.publish.arbiter import Arbiter
from daemon.publish.config import ModbusConfig, allows
from daemon.publish.connections import ConnectionTable
from daemon.publish.handshake import Action, Handshake, TargetRecord
from daemon.publish.publisher import CycleLike, NoCycle
from daemon.publish.robot_frame import grasp_pose, tcp_pose
from daemon.states import State

log = logging.getLogger(__name__)
HEARTBEAT_PERIOD_S = 0.5
REPORT_PERIOD_S = 60.0
"""Refused and closed connections are logged at most once per kind in this period (s), with their count."""
_READ_FCS = frozenset((3, 4, 23))
_WRITE_FCS = frozenset((6, 16, 22, 23))
_ADDR = {name: f.address for name, f in reg.FIELDS.items()}


def record_values(record: TargetRecord | None, status: int, robot: RobotTransform | None = None
                  ) -> dict[str, float]:
    """Map fields of the target record (all zero when there is no target), in the robot frame when calibrated: the
    top-down grasp in robot_rx … robot_rz, the grasp along the leaning part in robot_grasp_rx … robot_grasp_rz."""
    values: dict[str, float] = {"robot_frame": int(robot is not None)}
    if record is None:
        return {**values, "target_seq": 0, "target_status": 0}
    values.update({"target_seq": record.seq, "target_status": status, "target_class": record.class_id,
                   "target_rank": record.rank, "target_x": record.x_mm, "target_y": record.y_mm,
                   "target_h": record.h_mm, "target_yaw": record.yaw_deg, "target_score": record.score,
                   "target_low_confidence": int(record.low_confidence), "target_tilt": record.tilt_deg,
                   "target_tilt_low_confidence": int(record.tilt_low_confidence)})
    if robot is not None:
        pose = tcp_pose(robot, record.position_mm, record.yaw_deg)
        values.update(zip(("robot_x", "robot_y", "robot_z"), pose[:3] * 1000.0, strict=True))
        values.update(zip(("robot_rx", "robot_ry", "robot_rz"), pose[3:], strict=True))
        grasp = grasp_pose(robot, record.position_mm, record.yaw_deg, record.tilt_deg)
        values.update(zip(("robot_grasp_rx", "robot_grasp_ry", "robot_grasp_rz"), grasp[3:], strict=True))
    return values


class MapStore(ModbusServerContext):
    """The served register block: getValues/setValues and publishing all take one lock, so reads are consistent."""

    def __init__(self, unit_id: int, word_order: str, on_write: Callable[[int, list[int]], list[Action]]) -> None:
        """Hold the block for ``unit_id`` (0 = broadcast, not served); ``on_write`` runs under the lock."""
        self.old_simulator = True  # tells pymodbus to use this object as is (its own context protocol)
        self.simdevices = []
        self.unit_id = unit_id
        self.word_order = word_order
        self.lock = threading.Lock()
        self.block = [0] * reg.MAP_SIZE
        self.published_at: float | None = None
        self._on_write = on_write
        self._writable = reg.writable_addresses()
        self.actions: Callable[[list[Action]], None] = lambda actions: None

    def _check(self, device_id: int, address: int, count: int) -> ExcCodes | None:
        """Exception code for a request outside the map (or unit), else None."""
        if device_id != self.unit_id:
            raise NoSuchIdException(f"device id {device_id} not served")
        if count < 1 or address < 0 or address + count > reg.MAP_SIZE:
            return ExcCodes.ILLEGAL_ADDRESS
        return None

    def read(self, address: int, count: int) -> list[int]:
        """Registers ``address..address+count`` with the live target age (caller holds the lock)."""
        if self.published_at is not None:
            age = reg.encode_value(reg.FIELDS["target_age"], (time.monotonic() - self.published_at) * 1000,
                                   self.word_order)
            self.block[_ADDR["target_age"]: _ADDR["target_age"] + 2] = age
        return self.block[address: address + count]

    async def async_getValues(self, device_id: int, func_code: int, address: int,
                              count: int = 1) -> list[int] | list[bool] | ExcCodes:
        """Read registers (FC3/FC4, and the read half of FC23)."""
        if func_code not in _READ_FCS and func_code not in _WRITE_FCS:
            return ExcCodes.ILLEGAL_FUNCTION
        bad = self._check(device_id, address, count)
        if bad is not None:
            return bad
        with self.lock:
            return self.read(address, count)

    async def async_setValues(self, device_id: int, func_code: int, address: int,
                              values: Sequence[int] | Sequence[bool]) -> ExcCodes | None:
        """Write registers the PLC owns; any read-only address in the range rejects the whole write (code 2)."""
        if func_code not in _WRITE_FCS:
            return ExcCodes.ILLEGAL_FUNCTION
        return self.write(device_id, address, [int(v) for v in values])

    def write(self, device_id: int, address: int, values: list[int]) -> ExcCodes | None:
        """A PLC write, synchronously (the server's path; also usable in-process)."""
        bad = self._check(device_id, address, len(values))
        if bad is not None:
            return bad
        if any(a not in self._writable for a in range(address, address + len(values))):
            return ExcCodes.ILLEGAL_ADDRESS
        with self.lock:
            self.block[address: address + len(values)] = [v & 0xFFFF for v in values]
            actions = self._on_write(address, values)
        if actions:
            self.actions(actions)
        return None

    def device_ids(self) -> list[int]:
        """Unit ids served."""
        return [self.unit_id]


class _Reports:
    """One log line per kind of refused or closed connection per minute, counting those in between."""

    def __init__(self, lines: dict[str, tuple[int, str]]) -> None:
        """``lines``: kind → (level, format with %d for the count and %s for the last peer)."""
        self._lines = lines
        self._throttle = Throttle(REPORT_PERIOD_S)
        self._peer: dict[str, str] = {}

    def note(self, kind: str, peer: object) -> None:
        """One event of ``kind`` (peer: the client's address): logged now, or counted into the next line."""
        self._peer[kind] = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) and len(peer) >= 2 else str(peer)
        held = self._throttle.hit(kind)
        if held is not None:
            self._log(kind, held + 1)

    def flush(self, everything: bool = False) -> None:
        """Log the counts held back for a minute or more (called periodically), or all of them (at the end)."""
        for kind, count in self._throttle.due(everything):
            self._log(str(kind), count)

    def _log(self, kind: str, count: int) -> None:
        level, line = self._lines[kind]
        log.log(level, line, count, self._peer[kind])


class _AllowHandler(ServerRequestHandler):
    """Connection handler: drops clients whose address is not allowed, then applies the server's connection limit
    and notes when the client last sent something (for the idle timeout)."""

    server: _TcpServer
    peer: object = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        """Accept the connection, then abort it at once when the peer is not in the allowlist or not admitted."""
        super().connection_made(transport)
        peer = self.peer = transport.get_extra_info("peername")
        allow = self.server.allow
        if allow and (not peer or not allows(allow, peer[0])):
            self.server.reports.note("not_allowed", peer)
            transport.abort()  # type: ignore[attr-defined]
            return
        if not self.server.admit(self):
            transport.abort()  # type: ignore[attr-defined]

    def callback_data(self, data: bytes, addr: tuple[Any, ...] | None = None) -> int:
        """Bytes from the client: it is in use (not idle), then pymodbus decodes them."""
        self.server.table.seen(self, time.monotonic())
        return super().callback_data(data, addr)

    def connection_lost(self, exc: Exception | None) -> None:
        """Closed by either side: the connection no longer counts against the limit."""
        self.server.table.forget(self)
        super().connection_lost(exc)


class _TcpServer(ModbusTcpServer):
    """ModbusTcpServer with a client allowlist, a connection limit (the idle-longest connection makes room for a
    newcomer) and an idle timeout; refusals and closes are logged once a minute per kind, with counts."""

    allow: tuple[str, ...] = ()

    def __init__(self, context: ModbusServerContext, address: tuple[str, int], max_connections: int,
                 idle_timeout_s: float) -> None:
        """Serve ``context`` on ``address`` (not yet listening: serve_forever does that)."""
        super().__init__(context, address=address)
        self.table: ConnectionTable[_AllowHandler] = ConnectionTable(max_connections, idle_timeout_s)
        self.reports = _Reports({
            "not_allowed": (logging.WARNING, "modbus: refused %d client(s) not in the allow list (last: %s)"),
            "full": (logging.WARNING, f"modbus: refused %d client(s), all {max_connections} connections in use "
                                      f"(max_connections; last: %s)"),
            "dropped": (logging.WARNING, f"modbus: closed %d idle connection(s) to admit new clients at the limit of "
                                         f"{max_connections} (max_connections; last: %s)"),
            "idle": (logging.INFO, f"modbus: closed %d connection(s) silent for {idle_timeout_s:g} s "
                                   f"(idle_timeout_s; last: %s)"),
        })

    def callback_new_connection(self) -> ServerRequestHandler:
        """Hand each connection to the handler that checks the allowlist and the limit."""
        return _AllowHandler(self, self.trace_packet, self.trace_pdu, self.trace_connect)

    def admit(self, handler: _AllowHandler) -> bool:
        """Count ``handler`` against the limit, closing the idle-longest connection to make room; False: refused."""
        admitted, victim = self.table.admit(handler, time.monotonic())
        if victim is not None:
            self.reports.note("dropped", victim.peer)
            victim.close()
        if not admitted:
            self.reports.note("full", handler.peer)
        return admitted

    def sweep(self) -> None:
        """Close the connections silent for the idle timeout; log the counts held back (called periodically)."""
        for handler in self.table.expired(time.monotonic()):
            self.reports.note("idle", handler.peer)
            handler.close()
        self.reports.flush()


class ModbusPublisher:
    """Serves the register map; ``publish`` is called by the pipeline, ``on_command`` gets the PLC's actions."""

    name = "modbus"
    faults = 0
    """A Modbus server has no link of its own to lose: PLCs come and go."""

    def __init__(self, config: ModbusConfig, on_command: Callable[[Action], None],
                 robot: RobotTransform | None = None, *, arbiter: Arbiter | None = None,
                 max_age_s: float = math.inf) -> None:
        """Prepare (not start) the server; ``on_command`` runs on the server thread and must not block.

        With ``robot`` (the board → base calibration) the target is also published in the robot frame; a new
        target comes only from a frame at most ``max_age_s`` old and never a part ``arbiter`` gave another consumer.
        """
        self.config = config
        self.on_command = on_command
        self.robot = robot
        self.handshake = Handshake(max_age_s=max_age_s, arbiter=arbiter, owner=self.name)
        self.epoch = secrets.randbelow(0xFFFFFFFF) + 1
        self.store = MapStore(config.unit_id, config.word_order, self._on_write)
        self.store.actions = self._dispatch
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._servers: list[ModbusTcpServer | ModbusSerialServer] = []
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._heartbeat = 0
        self._status: dict[str, float] = {"state": int(State.STARTING)}
        with self.store.lock:
            self._rebuild()

    # --- register block (caller holds the lock) -------------------------------------------------
    def _rebuild(self) -> None:
        """Re-encode the whole read-only part of the block from the handshake and the last cycle."""
        hs = self.handshake
        values: dict[str, float] = {"protocol_version": reg.PROTOCOL_VERSION, "heartbeat": self._heartbeat,
                                    "epoch": self.epoch, "detail": hs.detail, "remaining": hs.remaining,
                                    "command_done": hs.last_counter, "command_result": hs.last_result}
        values.update(self._status)
        values.update(record_values(hs.current, hs.status, self.robot))
        new = reg.encode_block(values, self.config.word_order)
        for a in reg.writable_addresses():
            new[a] = self.store.block[a]
        self.store.block = new

    def _on_write(self, address: int, values: list[int]) -> list[Action]:
        """A PLC write landed in the block: feed the handshake (lock held)."""
        span = range(address, address + len(values))
        before = self.handshake.current
        actions: list[Action] = []
        if _ADDR["ack_seq"] in span:
            self.handshake.on_ack(self.store.block[_ADDR["ack_seq"]])
        if _ADDR["command_counter"] in span:
            actions = self.handshake.on_command(self.store.block[_ADDR["command_code"]],
                                                self.store.block[_ADDR["command_counter"]])
        if self.handshake.current is not before:
            self.store.published_at = None if self.handshake.current is None else time.monotonic()
        self._rebuild()
        return actions

    def _dispatch(self, actions: list[Action]) -> None:
        """Hand actions to the service, never letting its errors reach pymodbus."""
        for action in actions:
            try:
                self.on_command(action)
            except Exception:
                log.exception("modbus: on_command(%s) failed", action)

    def set_robot(self, robot: RobotTransform | None) -> None:
        """A new robot calibration (SIGHUP): the robot-frame registers follow at once."""
        with self.store.lock:
            self.robot = robot
            self._rebuild()

    # --- pipeline side ---------------------------------------------------------------------------
    def publish(self, cycle: CycleLike) -> TargetRecord | None:
        """Publish one cycle: state, counts and (handshake permitting) a new target, swapped in atomically."""
        state = State(cycle.state)
        targets = list(cycle.targets)
        with self.store.lock:
            before = self.handshake.current
            record = self.handshake.offer(targets, int(cycle.number), ready=state.publishes_picks,
                                          captured_at=getattr(cycle, "captured_at", None))
            if record is not before:
                self.store.published_at = None if record is None else time.monotonic()
            self._status = {"state": int(state), "cycle": int(cycle.number) & 0xFFFFFFFF,
                            "seen": int(getattr(cycle, "seen", len(targets))),
                            "pickable": int(getattr(cycle, "pickable", len(targets))),
                            "not_pickable": int(getattr(cycle, "not_pickable", 0)),
                            "not_pickable_reason": int(getattr(cycle, "not_pickable_reason", 0))}
            self._rebuild()
        return record

    def state(self, state: State, message: str) -> None:
        """A state reached without a cycle (camera lost, stopping): published with no targets."""
        self.publish(NoCycle(state, message, self._cycle_number()))

    def _cycle_number(self) -> int:
        """The last cycle published (0 before the first)."""
        with self.store.lock:
            return int(self._status.get("cycle", 0))

    def link_problem(self) -> str | None:
        """Always None: PLCs poll; a PLC that went away is not the daemon's fault."""
        return None

    # --- server thread ---------------------------------------------------------------------------
    def start(self, timeout_s: float = 5.0) -> None:
        """Start the server thread and wait until every configured server listens (raises on failure)."""
        if self._thread is not None:
            return
        self._ready.clear()
        self._error = None
        self._thread = threading.Thread(target=self._run, name="modbus", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise TimeoutError("modbus server did not start")
        if self._error is not None:
            err = self._error
            self.stop()
            raise RuntimeError(f"modbus server failed to start: {err}") from err

    def _run(self) -> None:
        """Thread body: own event loop until stop()."""
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # reported to start(); the thread must end quietly
            self._error = self._error or exc
        finally:
            self._ready.set()
            loop.close()

    async def _serve(self) -> None:
        """Open the servers, beat the heartbeat (and close idle connections) until cancelled, close the servers."""
        cfg = self.config
        try:
            if cfg.tcp_enabled:
                tcp = _TcpServer(self.store, (cfg.bind, cfg.port), cfg.max_connections, cfg.idle_timeout_s)
                tcp.allow = cfg.allow
                self._servers.append(tcp)
                await tcp.serve_forever(background=True)
            if cfg.rtu_enabled:
                rtu = ModbusSerialServer(self.store, port=cfg.rtu_device, baudrate=cfg.baud, parity=cfg.parity,
                                         stopbits=cfg.stop_bits, reconnect_delay=1.0)
                self._servers.append(rtu)
                await rtu.serve_forever(background=True)
        except BaseException as exc:
            self._error = exc
            await self._close()
            return
        self._ready.set()
        try:
            while True:
                await asyncio.sleep(HEARTBEAT_PERIOD_S)
                with self.store.lock:
                    self._heartbeat = (self._heartbeat + 1) & 0xFFFF
                    self.store.block[_ADDR["heartbeat"]] = self._heartbeat
                for server in self._servers:
                    if isinstance(server, _TcpServer):
                        server.sweep()
        except asyncio.CancelledError:
            pass
        finally:
            await self._close()

    async def _close(self) -> None:
        """Shut every server down (bounded), logging the connection counts not yet reported."""
        for server in self._servers:
            if isinstance(server, _TcpServer):
                server.reports.flush(everything=True)
            try:
                await asyncio.wait_for(server.shutdown(), 0.5)
            except Exception:
                log.exception("modbus: shutdown failed")
        self._servers.clear()

    def stop(self) -> None:
        """Stop the servers and the thread; returns within about 1 s."""
        loop, thread = self._loop, self._thread
        if loop is not None and thread is not None and thread.is_alive():
            def cancel() -> None:
                for task in asyncio.all_tasks(loop):
                    task.cancel()
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(cancel)
        if thread is not None:
            thread.join(0.9)
        self._thread, self._loop = None, None

    @property
    def port(self) -> int:
        """The configured TCP port."""
        return self.config.port
