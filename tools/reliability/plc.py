"""PLC clients for the reliability runs: poll register map v1 and take targets through the handshake.

K clients share one daemon as K PLCs would share a cell's map: every client polls the whole map, and the
target with sequence number N is handled (ack, ``pick_done``, ``next``) by client ``N mod K`` only, so each
target has exactly one owner and every client's handshake is exercised. The acknowledged sequence numbers,
merged in acknowledgement order, must then be 1, 2, 3, … (wrapping past 0): a gap is a lost pick, a repeat a
duplicated one (:func:`check_acks`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from pymodbus.client import ModbusTcpClient

from daemon.publish import registers as reg
from daemon.publish.handshake import STATUS_ACKED, STATUS_OFFERED, next_seq
from daemon.states import State

UNIT = 1
CMD_NEXT, CMD_PICK_DONE = 2, 3
F = reg.FIELDS


class ModbusReplyError(RuntimeError):
    """The server answered a request with an exception (or the client could not complete it)."""


def connect(port: int, host: str = "127.0.0.1", timeout_s: float = 2.0) -> ModbusTcpClient:
    """A connected pymodbus TCP client (raises ConnectionError when the server does not accept)."""
    client = ModbusTcpClient(host, port=port, timeout=timeout_s, retries=0)
    if not client.connect():
        raise ConnectionError(f"modbus {host}:{port}: connection refused")
    return client


def read_map(client: ModbusTcpClient) -> dict[str, float]:
    """The whole map in one FC3 request, decoded (raises ModbusReplyError on an exception reply)."""
    r = client.read_holding_registers(0, count=reg.MAP_SIZE, device_id=UNIT)
    if r.isError():
        raise ModbusReplyError(f"read map: {r}")
    return reg.decode_block(r.registers)


def acknowledge(client: ModbusTcpClient, seq: int) -> None:
    """Write ``seq`` to ack_seq."""
    r = client.write_register(F["ack_seq"].address, seq, device_id=UNIT)
    if r.isError():
        raise ModbusReplyError(f"ack {seq}: {r}")


def command(client: ModbusTcpClient, code: int, last_done: int) -> int:
    """Run command ``code`` once (FC16 code + the counter after ``last_done``); returns the counter used.

    Raises ModbusReplyError when the server refuses the write or did not execute the command with result ok.
    """
    counter = next_seq(int(last_done))
    r = client.write_registers(F["command_code"].address, [code, counter], device_id=UNIT)
    if r.isError():
        raise ModbusReplyError(f"command {code}: {r}")
    m = read_map(client)
    if m["command_done"] != counter or m["command_result"] != 1:
        raise ModbusReplyError(f"command {code} (counter {counter}): done {m['command_done']:.0f}, "
                               f"result {m['command_result']:.0f}")
    return counter


def finish_pick(client: ModbusTcpClient, last_done: int) -> None:
    """After an ack: report ``pick_done``, then ask for the ``next`` target."""
    command(client, CMD_NEXT, command(client, CMD_PICK_DONE, last_done))


def check_acks(seqs: Sequence[int], first: int | None = 1) -> dict[str, int]:
    """Acknowledged sequence numbers in acknowledgement order → counts of acknowledged, lost and duplicated.

    ``first``: the sequence number the first acknowledgement must have (None: any).
    """
    lost = duplicates = 0
    seen: set[int] = set()
    expected = first
    for seq in seqs:
        if seq in seen:
            duplicates += 1
            continue
        if expected is not None and seq != expected:
            lost += (seq - expected) % 0xFFFF  # targets handed out between expected and seq, never acknowledged
        seen.add(seq)
        expected = next_seq(seq)
    return {"acknowledged": len(seen), "lost": lost, "duplicates": duplicates}


@dataclass
class AckLog:
    """Acknowledged sequence numbers of all clients, in the order they were acknowledged."""

    seqs: list[int] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, seq: int) -> None:
        with self.lock:
            self.seqs.append(seq)


@dataclass
class ClientStats:
    """What one client saw."""

    reads: int = 0
    acks: int = 0
    errors: int = 0
    reconnects: int = 0
    epochs: set[int] = field(default_factory=set)
    first_errors: list[str] = field(default_factory=list)

    def error(self, message: str) -> None:
        self.errors += 1
        if len(self.first_errors) < 5:
            self.first_errors.append(message)


class PlcClient(threading.Thread):
    """Polls the map every ``period_s`` and handles the targets it owns (seq mod ``count`` == ``index``)."""

    def __init__(self, port: int, index: int, count: int, log: AckLog, stop: threading.Event,
                 period_s: float = 0.05) -> None:
        super().__init__(name=f"plc-{index}", daemon=True)
        self.port, self.index, self.count, self.log, self.stop_event = port, index, count, log, stop
        self.period_s = period_s
        self.stats = ClientStats()
        self._logged = 0

    def run(self) -> None:
        client: ModbusTcpClient | None = None
        while not self.stop_event.is_set():
            try:
                if client is None:
                    client = connect(self.port)
                self._poll(client)
            except Exception as e:  # a client-side failure is a figure of the run, not a crash of it
                self.stats.error(f"{type(e).__name__}: {e}")
                if client is not None:
                    client.close()
                    client = None
                    self.stats.reconnects += 1
            self.stop_event.wait(self.period_s)
        if client is not None:
            client.close()

    def _poll(self, client: ModbusTcpClient) -> None:
        m = read_map(client)
        self.stats.reads += 1
        self.stats.epochs.add(int(m["epoch"]))
        if m["protocol_version"] != reg.PROTOCOL_VERSION:
            raise ModbusReplyError(f"protocol_version {m['protocol_version']}")
        seq, status = int(m["target_seq"]), int(m["target_status"])
        if seq == 0 or seq % self.count != self.index:
            return
        if status == STATUS_OFFERED and m["state"] == State.READY:
            acknowledge(client, seq)
        elif status == STATUS_ACKED:
            if seq != self._logged:  # acknowledged by this client (only the owner acks), once per seq
                self.log.add(seq)
                self.stats.acks += 1
                self._logged = seq
            finish_pick(client, int(m["command_done"]))


def run_clients(port: int, count: int, stop: threading.Event, period_s: float = 0.05
                ) -> tuple[list[PlcClient], AckLog]:
    """Start ``count`` clients on ``port``; they run until ``stop`` is set."""
    log = AckLog()
    clients = [PlcClient(port, i, count, log, stop, period_s) for i in range(count)]
    for c in clients:
        c.start()
    return clients, log


def summarise(clients: Sequence[PlcClient], log: AckLog, first: int | None = 1) -> dict[str, Any]:
    """Join the clients and report their errors and the lost/duplicate check."""
    for c in clients:
        c.join(5.0)
    epochs = set().union(*(c.stats.epochs for c in clients)) if clients else set()
    return {"clients": len(clients), "reads": sum(c.stats.reads for c in clients),
            "errors": sum(c.stats.errors for c in clients), "reconnects": sum(c.stats.reconnects for c in clients),
            "first_errors": [e for c in clients for e in c.stats.first_errors][:5],
            "epochs_seen": len(epochs), **check_acks(log.seqs, first)}


def wait_acks(log: AckLog, n: int, timeout_s: float) -> bool:
    """True once ``n`` targets are acknowledged (False after ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if len(log.seqs) >= n:
            return True
        time.sleep(0.05)
    return False
