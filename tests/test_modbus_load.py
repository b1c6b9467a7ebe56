"""Load: 20 PLC clients polling the target record at 50 Hz for 30 s while targets change — no error, no torn
record (a benchmark-style test: bounded in time and requests, loopback only)."""

from __future__ import annotations

import threading
import time

import pytest
from helpers.modbus import UNIT, Cycle, Tgt
from helpers.processes import free_port
from pymodbus.client import ModbusTcpClient

from daemon.publish import registers as reg
from daemon.publish.config import ModbusConfig
from daemon.publish.modbus import ModbusPublisher

CLIENTS, RATE_HZ, SECONDS = 20, 50.0, 30.0
F = reg.FIELDS

pytestmark = pytest.mark.slow  # load


def test_twenty_clients_at_50_hz_for_30_s_see_no_errors_and_no_torn_records() -> None:
    # a cell with this many clients raises [modbus] max_connections above its default of 16
    pub = ModbusPublisher(ModbusConfig(enabled=True, port=free_port(), max_connections=CLIENTS), lambda action: None)
    pub.start()
    stop = threading.Event()
    results: list[tuple[int, int, int]] = []  # per client: reads, errors, torn
    lock = threading.Lock()

    def produce() -> None:
        i = 0
        while not stop.is_set():
            record = pub.publish(Cycle(i + 1, [Tgt((i * 20.5, -i * 30.0, i * 0.5), class_id=i % 50,
                                                   yaw_deg=(i * 0.25) % 180)]))
            if record is not None:  # the PLC side of the handshake: ack, then ask for the next target
                pub.store.write(UNIT, F["ack_seq"].address, [record.seq])
                pub.store.write(UNIT, F["command_code"].address, [2, i % 65535 + 1])
            i += 1
            stop.wait(0.02)

    def poll() -> None:
        client = ModbusTcpClient("127.0.0.1", port=pub.port, timeout=2)
        reads = errors = torn = 0
        if not client.connect():
            errors += 1
        deadline = time.monotonic() + SECONDS
        next_at = time.monotonic()
        while time.monotonic() < deadline:
            try:
                r = client.read_holding_registers(reg.RECORD_FIRST, count=reg.RECORD_LAST - reg.RECORD_FIRST + 1,
                                                  device_id=UNIT)
                if r.isError():
                    errors += 1
                else:
                    m = reg.decode_block(r.registers, first=reg.RECORD_FIRST)
                    x, y, h = m["target_x"], m["target_y"], m["target_h"]
                    # every published record has y = -x·30/20.5 and h = x/41: a mixed one breaks that
                    if m["target_seq"] and (abs(y + x * 30 / 20.5) > 0.2 or abs(h - x / 41) > 0.2):
                        torn += 1
                reads += 1
            except Exception:  # a client-side failure is an error to count, not a crash of the test
                errors += 1
            next_at += 1.0 / RATE_HZ
            time.sleep(max(0.0, next_at - time.monotonic()))
        client.close()
        with lock:
            results.append((reads, errors, torn))

    producer = threading.Thread(target=produce, daemon=True)
    producer.start()
    pollers = [threading.Thread(target=poll, daemon=True) for _ in range(CLIENTS)]
    for t in pollers:
        t.start()
    for t in pollers:
        t.join(SECONDS + 20)
    stop.set()
    producer.join(5)
    pub.stop()
    assert len(results) == CLIENTS
    reads = sum(r for r, _, _ in results)
    assert sum(e for _, e, _ in results) == 0 and sum(t for _, _, t in results) == 0
    assert reads >= 0.8 * CLIENTS * RATE_HZ * SECONDS, reads  # the clients really polled at ~50 Hz
