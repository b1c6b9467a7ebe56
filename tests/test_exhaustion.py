"""Connection exhaustion, end to end: the daemon under a 1024-file limit with 1100 idle Modbus connections open.

A fresh PLC is still answered, the status page too, the camera keeps its frames, the log stays short, and 200
concurrent status requests are all served. Loopback only; the daemon is a subprocess stopped with SIGTERM.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import os
import re
import resource
import selectors
import socket
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers.env import PROJECT_ROOT, skip_or_fail
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from daemon.publish import registers as reg
from daemon.publish.connections import IN_USE_S
from tools.reliability.daemon_proc import Daemon, derive_config

DAEMON_FILES = 1024
IDLE_CONNECTIONS = 1100
HTTP_CLIENTS = 200

pytestmark = pytest.mark.slow  # exhaustion, end to end


@contextlib.contextmanager
def file_limit(soft: int) -> Iterator[None]:
    """This process's soft RLIMIT_NOFILE set to ``soft`` (children started meanwhile inherit it), then restored."""
    before = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(soft, before[1]), before[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, before)


def idle_connections(port: int, count: int, batch: int = 100, wait_s: float = 2.0) -> tuple[list[socket.socket], int]:
    """``count`` TCP connects to 127.0.0.1:port that never send a byte, and how many of them reached the server.

    Non-blocking, in batches, each given ``wait_s`` to complete (a connect the server's full backlog leaves
    hanging does not stall the test); epoll, because the descriptors go beyond select()'s 1024.
    """
    socks: list[socket.socket] = []
    reached = 0
    with selectors.DefaultSelector() as sel:
        for first in range(0, count, batch):
            pending: set[socket.socket] = set()
            for _ in range(min(batch, count - first)):
                s = socket.socket()
                s.setblocking(False)
                s.connect_ex(("127.0.0.1", port))
                socks.append(s)
                sel.register(s, selectors.EVENT_WRITE)
                pending.add(s)
            deadline = time.monotonic() + wait_s
            while pending and (left := deadline - time.monotonic()) > 0:
                for key, _ in sel.select(left):
                    s = key.fileobj  # type: ignore[assignment]
                    sel.unregister(s)
                    pending.discard(s)
                    reached += s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) != errno.ECONNREFUSED
            for s in pending:
                sel.unregister(s)
    return socks, reached


def fresh_plc_read(port: int) -> tuple[float, list[int] | str]:
    """(seconds, registers or the error) of a new PLC connection reading the whole map once.

    pymodbus's asyncio client: its sync one select()s, which cannot take this process's descriptors beyond 1024.
    """
    async def read() -> list[int] | str:
        client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
        try:
            if not await client.connect():
                return "cannot connect"
            reply = await client.read_holding_registers(0, count=reg.MAP_SIZE, device_id=1)
            return repr(reply) if reply.isError() else list(reply.registers)
        except (ModbusException, OSError) as e:
            return repr(e)
        finally:
            client.close()

    t0 = time.monotonic()
    try:
        result = asyncio.run(asyncio.wait_for(read(), 5.0))
    except TimeoutError:
        result = "no answer within 5 s"
    return time.monotonic() - t0, result


def timed_status(port: int, timeout_s: float) -> tuple[float, dict]:
    """(seconds, body) of one ``/api/status`` request."""
    t0 = time.monotonic()
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/status", timeout=timeout_s) as r:
        body = json.loads(r.read())
    return time.monotonic() - t0, body


def concurrent_status(port: int, clients: int) -> list[float | str]:
    """Each client's time (s) for ``/api/status``, all started together on their own threads (or its error)."""
    results: list[float | str] = ["not run"] * clients
    start = threading.Barrier(clients)

    def one(i: int) -> None:
        start.wait(10)
        try:
            results[i] = timed_status(port, 10.0)[0]
        except OSError as e:
            results[i] = repr(e)

    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    return results


def test_idle_connections_under_a_file_limit_starve_nothing(tmp_path: Path) -> None:
    if resource.getrlimit(resource.RLIMIT_NOFILE)[1] < IDLE_CONNECTIONS + HTTP_CLIENTS + 100:
        skip_or_fail(f"the hard file limit {resource.getrlimit(resource.RLIMIT_NOFILE)[1]} is too low for the test")
    cfg, status_port, modbus_port = derive_config(PROJECT_ROOT / "config" / "demo.toml", tmp_path,
                                                  {"camera": {"replay": {"fps": 4.0}}})
    with file_limit(DAEMON_FILES):
        daemon = Daemon(cfg, status_port)
    socks: list[socket.socket] = []
    with daemon, file_limit(8192):
        before = daemon.wait_for("ready", timeout_s=90)
        limits = Path(f"/proc/{daemon.pid}/limits").read_text()
        assert re.search(rf"^Max open files\s+{DAEMON_FILES}\s", limits, re.M), limits
        try:
            socks, reached = idle_connections(modbus_port, IDLE_CONNECTIONS)
            time.sleep(IN_USE_S + 0.5)  # the flood's connections are now idle ones, not just-opened ones
            daemon_files = len(os.listdir(f"/proc/{daemon.pid}/fd"))

            status_s, status = timed_status(status_port, 5.0)
            assert status_s < 1.0, f"/api/status took {status_s:.2f} s"
            plc_s, registers = fresh_plc_read(modbus_port)
            assert not isinstance(registers, str), f"a fresh PLC got no registers: {registers}"
            assert reg.decode_block(registers)["protocol_version"] == reg.PROTOCOL_VERSION
            assert plc_s < 1.0, f"a fresh PLC was answered in {plc_s:.2f} s"

            times = concurrent_status(status_port, HTTP_CLIENTS)
            failed = [t for t in times if isinstance(t, str)]
            assert not failed, f"{len(failed)} of {HTTP_CLIENTS} status requests failed, e.g. {failed[0]}"
            assert max(times) < 2.0, f"slowest of {HTTP_CLIENTS} concurrent status requests: {max(times):.2f} s"

            after = daemon.wait_cycles(2, timeout_s=10)
        finally:
            for s in socks:
                s.close()
        assert daemon.stop() == 0, daemon.tail()
    print(f"{reached} connects, the daemon holding {daemon_files} files; /api/status {status_s:.3f} s, fresh PLC "
          f"{plc_s:.3f} s, slowest of {HTTP_CLIENTS} concurrent requests {max(times):.3f} s; "
          f"{len(daemon.lines)} log lines")
    assert after["state"] == "ready", after
    assert after["faults"]["camera"] == before["faults"]["camera"] == 0, (before["faults"], after["faults"])
    assert status["cycle"] > before["cycle"], "no cycle while the connections were held"
    assert reached == IDLE_CONNECTIONS, f"{IDLE_CONNECTIONS - reached} connects were left hanging"
    assert daemon_files < DAEMON_FILES // 4, f"the daemon holds {daemon_files} files"
    assert len(daemon.lines) < 100, f"{len(daemon.lines)} log lines, e.g. {daemon.lines[-3:]}"
