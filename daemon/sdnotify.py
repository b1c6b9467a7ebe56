"""systemd service notification (``sd_notify`` protocol) without a dependency: datagrams to ``$NOTIFY_SOCKET``.

Under ``Type=notify`` systemd waits for ``READY=1``; with ``WatchdogSec=`` it restarts the service unless
``WATCHDOG=1`` arrives in time (ping at half of :meth:`Notifier.watchdog_interval_s`). Outside systemd
(``NOTIFY_SOCKET`` unset) every call is a no-op, so the daemon calls it unconditionally.
"""

from __future__ import annotations

import logging
import os
import socket
import time

logger = logging.getLogger(__name__)


class Notifier:
    """Sends ``KEY=value`` notifications to the service manager; never raises, because notifying is best effort."""

    def __init__(self) -> None:
        """Read ``$NOTIFY_SOCKET`` once: a filesystem path, or an abstract socket name starting with ``@``."""
        address = os.environ.get("NOTIFY_SOCKET", "")
        self._address = "\0" + address[1:] if address.startswith("@") else address

    @property
    def enabled(self) -> bool:
        """True when a service manager listens (``$NOTIFY_SOCKET`` was set)."""
        return bool(self._address)

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=value`` lines in one datagram; True if sent, False when disabled or the send failed."""
        if not self._address:
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
                sock.sendto("\n".join(assignments).encode(), self._address)
        except OSError as exc:
            logger.debug("sd_notify to %r failed: %s", self._address, exc)
            return False
        return True

    def ready(self) -> bool:
        """Startup (or a reload) finished: systemd marks the unit active."""
        return self.notify("READY=1")

    def status(self, text: str) -> bool:
        """One-line free-form status shown by ``systemctl status`` (newlines would end the value, so flattened)."""
        return self.notify("STATUS=" + " ".join(text.splitlines()))

    def watchdog(self) -> bool:
        """Watchdog keep-alive: the main loop is still making progress."""
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        """Shutdown has begun, so systemd does not take a slow stop for a hang."""
        return self.notify("STOPPING=1")

    def reloading(self) -> bool:
        """A configuration reload has begun (send :meth:`ready` when done); systemd ≥ 253 wants the timestamp."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={usec}")

    @staticmethod
    def watchdog_interval_s() -> float | None:
        """The watchdog timeout from ``$WATCHDOG_USEC`` in seconds, or None if unset, invalid or for another PID."""
        pid = os.environ.get("WATCHDOG_PID")
        if pid is not None and pid.strip() != str(os.getpid()):
            return None
        try:
            usec = int(os.environ.get("WATCHDOG_USEC", ""))
        except ValueError:
            return None
        return usec / 1e6 if usec > 0 else None
