"""Log storms rate-limited: the counting rule (with an injected clock), the filter, and the daemon's logging."""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator

import pytest

from daemon import log_limit
from daemon.log_limit import RepeatFilter, Throttle
from daemon.log_setup import setup_logging


class Clock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def record(msg: str, *args: object, name: str = "binpick.camera", level: int = logging.WARNING) -> logging.LogRecord:
    return logging.LogRecord(name, level, __file__, 1, msg, args, None)


def test_throttle_passes_once_per_period_and_counts_the_rest() -> None:
    clock = Clock()
    throttle = Throttle(1.0, clock)
    assert throttle.hit("a") == 0
    assert [throttle.hit("a") for _ in range(5)] == [None] * 5
    assert throttle.hit("b") == 0  # keys are independent
    clock.now += 0.999
    assert throttle.hit("a") is None
    clock.now += 0.001
    assert throttle.hit("a") == 6  # the six held back since the last pass
    assert throttle.hit("a") is None
    clock.now += 5.0
    assert throttle.hit("a") == 1
    assert throttle.hit("b") == 0


def test_throttle_due_reports_what_was_held_back_once_the_period_is_over() -> None:
    clock = Clock()
    throttle = Throttle(60.0, clock)
    throttle.hit("full")
    for _ in range(3):
        throttle.hit("full")
    throttle.hit("idle")  # passed, nothing held back
    clock.now += 30.0
    assert throttle.due() == []
    assert throttle.due(everything=True) == [("full", 3)]
    throttle.hit("full")
    clock.now += 60.0
    assert throttle.due() == [("full", 1)]
    assert throttle.due() == []  # reported: the count starts again
    assert throttle.hit("full") is None  # and the report counts as this minute's line


def test_throttle_memory_is_bounded_by_forgetting_expired_keys() -> None:
    clock = Clock()
    throttle = Throttle(1.0, clock)
    for i in range(log_limit.MAX_KEYS):  # messages built with f-strings: a new key each
        throttle.hit(f"frame {i}")
    throttle.hit("frame 0")  # held back
    clock.now += 2.0
    throttle.hit("one key too many")
    assert throttle.hit("frame 0") == 0  # forgotten (with its count), not 1


def test_filter_keys_on_logger_level_and_template_not_on_arguments() -> None:
    clock = Clock()
    f = RepeatFilter(1.0, clock)
    assert f.filter(record("cannot open %s", "frame_0001.png"))
    assert not any(f.filter(record("cannot open %s", f"frame_{i:04d}.png")) for i in range(2, 500))
    assert f.filter(record("cannot open %s", "x", name="binpick.modbus"))  # another logger
    assert f.filter(record("cannot open %s", "x", level=logging.ERROR))  # another level
    assert f.filter(record("camera connected"))  # another message
    clock.now += 1.0
    passed = record("cannot open %s", "frame_0500.png")
    assert f.filter(passed)
    assert passed.getMessage() == "cannot open frame_0500.png (498 similar suppressed)"


def test_filter_keeps_the_traceback_and_survives_bad_arguments() -> None:
    clock = Clock()
    f = RepeatFilter(1.0, clock)
    try:
        raise OSError("too many open files")
    except OSError:
        exc = sys.exc_info()
    first = logging.LogRecord("asyncio", logging.ERROR, __file__, 1, "accept failed", None, exc)
    assert f.filter(first)
    assert not f.filter(logging.LogRecord("asyncio", logging.ERROR, __file__, 1, "accept failed", None, exc))
    clock.now += 1.0
    second = logging.LogRecord("asyncio", logging.ERROR, __file__, 1, "accept failed", None, exc)
    assert f.filter(second) and second.exc_info is exc and "(1 similar suppressed)" in second.getMessage()
    f.filter(record("%d frames", "not a number"))
    assert not f.filter(record("%d frames", "still not"))
    clock.now += 1.0
    assert f.filter(record("%d frames", "again"))  # passes as is: the handler reports the bad call


@pytest.fixture
def restore_root_logging() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.mark.usefixtures("restore_root_logging")
def test_the_daemons_logging_writes_a_repeated_message_once(capfd: pytest.CaptureFixture[str]) -> None:
    setup_logging(json_lines=False, level="info")
    log = logging.getLogger("binpick.test")
    for i in range(1000):
        log.warning("frame %d failed", i)
    log.info("something else")
    lines = capfd.readouterr().err.splitlines()
    assert lines == ["WARNING binpick.test: frame 0 failed", "INFO binpick.test: something else"]
