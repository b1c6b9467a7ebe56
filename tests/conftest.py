"""Shared fixtures: the real recording in ``../shared/real`` and local tools, both skipped locally, required in CI.

In a user's own clone ``../shared`` or a Debian tool may be missing: those tests skip and say why. Under
``CI=true`` the same absence is a failure, so a CI run can never turn green by skipping them.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tools.reliability.daemon_proc import free_port  # noqa: F401  (the tests' one way to pick a port)

PROJECT_ROOT = Path(__file__).resolve().parent.parent
SHARED_REAL = PROJECT_ROOT.parent / "shared" / "real"


def in_ci() -> bool:
    """True when running under CI (``CI=true``, as CI runs ``.ci/run``)."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def skip_or_fail(reason: str) -> None:
    """Skip the test locally; fail it under CI, where everything it needs must be present."""
    if in_ci():
        pytest.fail(f"{reason} (required under CI=true)", pytrace=False)
    pytest.skip(reason)


def real_recording(name: str) -> Path:
    """Path of ``../shared/real/<name>``, skipping (or failing under CI) when it is absent."""
    path = SHARED_REAL / name
    if not (path / "recording.json").is_file():
        skip_or_fail(f"real recording {path} not found (../shared/real beside the project root)")
    return path


@pytest.fixture
def real_scene() -> Path:
    """The labelled real D455 frame of the paper's cell, ``../shared/real/paper_scene_1``."""
    return real_recording("paper_scene_1")


@pytest.fixture
def require_tool() -> Callable[[str], str]:
    """``require_tool("mbpoll")`` → the tool's path; skips when missing locally, fails under CI."""

    def require(name: str) -> str:
        found = shutil.which(name)
        if found is None:
            skip_or_fail(f"tool {name!r} not found on PATH (Debian package; .ci/run installs it)")
        return str(found)

    return require


def sigterm(proc: subprocess.Popen[str], timeout_s: float = 10.0) -> tuple[int, float, str]:
    """Stop a daemon subprocess as systemd does: its exit code, how long it took (s) and its stderr."""
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(timeout=timeout_s)
    stopped_in = time.monotonic() - t0
    _, err = proc.communicate()
    return code, stopped_in, err or ""
