"""sd_notify adapter: real AF_UNIX datagram sockets (path, abstract) get the exact messages; no-op outside systemd."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from daemon.sdnotify import Notifier


def receive(sock: socket.socket) -> str:
    """The next datagram on ``sock`` as text (the socket has a timeout, so a missing message fails the test)."""
    return sock.recv(4096).decode()


@pytest.fixture
def listener(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[socket.socket]:
    """A datagram socket in tmp_path standing in for systemd, with ``$NOTIFY_SOCKET`` pointing at it."""
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(2.0)
        monkeypatch.setenv("NOTIFY_SOCKET", str(path))
        yield sock


def test_messages_arrive_exactly(listener: socket.socket) -> None:
    notifier = Notifier()
    assert notifier.enabled
    assert notifier.ready()
    assert receive(listener) == "READY=1"
    assert notifier.status("cycle 12, 3 targets")
    assert receive(listener) == "STATUS=cycle 12, 3 targets"
    assert notifier.watchdog()
    assert receive(listener) == "WATCHDOG=1"
    assert notifier.stopping()
    assert receive(listener) == "STOPPING=1"


def test_status_is_one_line(listener: socket.socket) -> None:
    Notifier().status("camera fault\nreconnecting")
    assert receive(listener) == "STATUS=camera fault reconnecting"


def test_reloading_carries_monotonic_timestamp(listener: socket.socket) -> None:
    before = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    assert Notifier().reloading()
    after = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    first, second = receive(listener).split("\n")
    assert first == "RELOADING=1"
    key, value = second.split("=")
    assert key == "MONOTONIC_USEC"
    assert before <= int(value) <= after


def test_abstract_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    name = f"binpick-test-{os.getpid()}-{time.monotonic_ns()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(2.0)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert Notifier().ready()
        assert receive(sock) == "READY=1"


def test_unset_socket_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    notifier = Notifier()
    assert not notifier.enabled
    assert not notifier.ready()
    assert not notifier.status("x")
    assert not notifier.watchdog()
    assert not notifier.stopping()
    assert not notifier.reloading()


def test_send_error_does_not_raise(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens.sock"))
    assert not Notifier().ready()


@pytest.mark.parametrize(
    ("usec", "pid_offset", "expected"),
    [
        ("20000000", None, 20.0),
        ("500000", 0, 0.5),  # WATCHDOG_PID is this process
        ("20000000", 1, None),  # meant for another process (e.g. our parent)
        (None, None, None),
        ("0", None, None),
        ("-5", None, None),
        ("soon", None, None),
    ],
)
def test_watchdog_interval(monkeypatch: pytest.MonkeyPatch, usec: str | None, pid_offset: int | None,
                           expected: float | None) -> None:
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    if usec is not None:
        monkeypatch.setenv("WATCHDOG_USEC", usec)
    if pid_offset is not None:
        monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + pid_offset))
    assert Notifier.watchdog_interval_s() == expected
