"""Daemon subprocesses in tests: a free loopback port for each server, and stopping them as systemd does."""

from __future__ import annotations

import signal
import subprocess
import time

from tools.reliability.daemon_proc import free_port

__all__ = ["free_port", "sigterm"]


def sigterm(proc: subprocess.Popen[str], timeout_s: float = 10.0) -> tuple[int, float, str]:
    """Stop a daemon subprocess as systemd does: its exit code, how long it took (s) and its stderr."""
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(timeout=timeout_s)
    stopped_in = time.monotonic() - t0
    _, err = proc.communicate()
    return code, stopped_in, err or ""
