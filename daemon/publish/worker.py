"""A child process that owns a blocking library (ur_rtde) and answers requests over a pipe, with timeouts.

ur_rtde holds the GIL while it connects, a controller that accepts TCP but never answers freezes every thread,
and destroying an interface whose peer closed can abort the process (DESIGN.md). So the library lives in a
spawned child; the parent sends ``(op, arg)`` requests, waits at most a timeout for ``(status, value)``, and
kills the child when it does not answer. The child's first message is ``("ready", None)`` or
``("error", reason)``.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any


class SupervisedWorker:
    """One child process running ``target(*args, conn)``; ``call`` it, ``kill`` it, start it again."""

    def __init__(self, target: Callable[..., None], *args: Any) -> None:
        self._target = target
        self._args = args
        self._ctx = mp.get_context("spawn")
        self._proc: Any = None
        self._conn: Connection | None = None

    @property
    def running(self) -> bool:
        return self._proc is not None

    def start(self, ready_timeout_s: float) -> None:
        """Spawn the child and wait for its ready message; TimeoutError or ConnectionError (killed) if none."""
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=self._target, args=(*self._args, child), daemon=True)
        self._proc.start()
        self._conn = parent
        try:
            if not parent.poll(ready_timeout_s):
                raise TimeoutError("did not answer")
            status, value = parent.recv()
        except EOFError:
            status, value = "error", "exited"
        except BaseException:
            self.kill()
            raise
        if status != "ready":
            self.kill()
            raise ConnectionError(value)

    def call(self, op: str, arg: Any = None, *, timeout_s: float) -> Any:
        """The child's answer to one request; TimeoutError / ConnectionError / EOFError when it fails."""
        if self._conn is None:
            raise ConnectionError("worker not running")
        self._conn.send((op, arg))
        if not self._conn.poll(timeout_s):
            raise TimeoutError("did not answer")
        status, value = self._conn.recv()
        if status != "ok":
            raise ConnectionError(value)
        return value

    def kill(self) -> None:
        """Stop the child at once (no destructors run in it) and forget it."""
        if self._proc is not None:
            self._proc.kill()
            self._proc.join(1.0)
        self._proc, self._conn = None, None
