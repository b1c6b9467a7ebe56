"""The capture thread: freshest frame, reconnect with backoff after a disconnect, end of a replay."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from daemon.camera.replay import ReplayCamera, ReplayFaults
from daemon.grabber import FrameGrabber
from tools.synth.generate import generate


@pytest.fixture(scope="module")
def rec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("grab") / "rec"
    generate(out, 3, seed=2, preset="paper", progress=False)
    return out


def test_reconnects_after_a_disconnect_and_frames_resume(rec: Path) -> None:
    opened = []

    def factory() -> ReplayCamera:
        opened.append(1)
        return ReplayCamera(rec, loop=True, fps=50, faults=ReplayFaults(disconnect_after=4))

    g = FrameGrabber(factory, backoff_s=(0.05, 0.2))
    g.start()
    try:
        count = 0
        deadline = time.monotonic() + 10
        while count < 12 and time.monotonic() < deadline:
            got = g.latest(newer_than=count, timeout_s=2.0)
            assert got is not None
            count = got[0]
        assert count >= 12 and len(opened) >= 3 and g.faults >= 2
        assert "injected disconnect" in g.last_error
    finally:
        g.stop()


def test_after_time_waits_for_a_frame_taken_later(rec: Path) -> None:
    g = FrameGrabber(lambda: ReplayCamera(rec, loop=True, fps=20))
    g.start()
    try:
        first = g.latest(timeout_s=3.0)
        assert first is not None
        trigger = time.monotonic()
        later = g.latest(after_time=trigger, timeout_s=3.0)
        assert later is not None and later[0] > first[0]
    finally:
        g.stop()


def test_a_replay_played_once_finishes(rec: Path) -> None:
    g = FrameGrabber(lambda: ReplayCamera(rec, loop=False))
    g.start()
    deadline = time.monotonic() + 5
    while not g.finished and time.monotonic() < deadline:
        time.sleep(0.02)
    assert g.finished and g.latest(newer_than=10**6, timeout_s=0.1) is None
    g.stop()


def test_open_failures_are_counted_not_raised(tmp_path: Path) -> None:
    g = FrameGrabber(lambda: ReplayCamera(tmp_path / "missing"), backoff_s=(0.01, 0.05))
    g.start()
    time.sleep(0.3)
    g.stop()
    assert g.faults >= 2 and not g.connected and "missing" in g.last_error
