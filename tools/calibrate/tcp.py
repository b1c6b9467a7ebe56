"""The robot's TCP position, read with ur_rtde's ``RTDEReceiveInterface.getActualTCPPose()`` in a supervised
child process (daemon/publish/worker.py) like the daemon's RTDE publisher: every request has a timeout, and a
worker that does not answer is killed and started once more before the step gives up."""

from __future__ import annotations

from multiprocessing.connection import Connection

import numpy as np

from daemon.publish.worker import SupervisedWorker
from tools.calibrate.source import StepError

FRESH_S = 0.15
"""A pose counts only if the controller stamped it this long after the request (the arm has settled)."""
FRESH_WAIT_S = 2.0


def _worker(host: str, conn: Connection) -> None:
    """The child process: one receive interface, answering each request with a fresh TCP pose."""
    import os
    import time

    import rtde_receive

    try:
        receive = rtde_receive.RTDEReceiveInterface(host, 10.0)
    except RuntimeError as e:  # connection refused, wrong address
        conn.send(("error", str(e)))
        os._exit(1)
    conn.send(("ready", None))
    while True:
        try:
            conn.recv()
        except EOFError:
            os._exit(0)  # skip the destructors: with a vanished peer they can abort the process
        try:
            t0 = receive.getTimestamp()
            deadline = time.monotonic() + FRESH_WAIT_S
            while receive.getTimestamp() < t0 + FRESH_S and time.monotonic() < deadline:
                time.sleep(0.01)
            fresh = receive.getTimestamp() >= t0 + FRESH_S
            conn.send(("ok", {"connected": receive.isConnected() and fresh,
                              "pose": [float(v) for v in receive.getActualTCPPose()]}))
        except Exception as e:  # the library raises RuntimeError on a lost socket
            conn.send(("error", str(e)))


class TcpReader:
    """Reads the TCP position (base frame, mm) from the controller at ``host``."""

    def __init__(self, host: str, timeout_s: float = 2.0) -> None:
        self.host = host
        self.timeout_s = timeout_s
        self._worker = SupervisedWorker(_worker, host)

    def _once(self) -> np.ndarray:
        if not self._worker.running:
            self._worker.start(self.timeout_s * 3)
        value = self._worker.call("pose", timeout_s=self.timeout_s + FRESH_WAIT_S)
        if not value["connected"]:
            raise ConnectionError("controller closed the connection or sends no data")
        return np.asarray(value["pose"][:3], np.float64) * 1000.0

    def read_mm(self) -> np.ndarray:
        """The TCP position x, y, z in the robot base frame (mm); StepError if the robot cannot be read."""
        error: Exception | None = None
        for _ in range(2):
            try:
                return self._once()
            except (TimeoutError, ConnectionError, EOFError, OSError) as e:
                error = e
                self.close()
        raise StepError(f"cannot read the TCP pose from {self.host}: {error}; check the network, that the "
                        "controller is on and remote access is allowed, or type the coordinates")

    def close(self) -> None:
        self._worker.kill()
