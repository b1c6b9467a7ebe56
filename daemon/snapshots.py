"""Snapshots for field debugging: a cycle's frame saved as a one-frame recording, with what the daemon made of it.

Taken on request (PLC command, API), when the state turns to a failure (drift, no markers, nothing
pickable…), or every N cycles; the oldest are deleted beyond ``keep``. A snapshot is a ``binpick-recording/1``
folder, so it replays through the ``replay`` camera and gives the same targets. A full disk loses the
snapshot, never the cycle.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from daemon.board import Board
from daemon.config import SnapshotConfig
from daemon.recording import CameraInfo, RecordingInfo, RecordingWriter

log = logging.getLogger("binpick.snapshots")


class Snapshots:
    """Decides when to snapshot and writes them; failures are logged and counted, never raised."""

    def __init__(self, config: SnapshotConfig, board: Board, roi_size_px: int) -> None:
        self.config = config
        self.board = board
        self.roi_size_px = roi_size_px
        self.requested = False
        self.failures = 0
        self._last_state: str | None = None

    @property
    def enabled(self) -> bool:
        return self.config.dir is not None

    def request(self) -> None:
        """Save the next cycle."""
        self.requested = True

    def after_cycle(self, number: int, state: str, color: np.ndarray, depth: np.ndarray, K: np.ndarray,
                    report: dict[str, Any]) -> Path | None:
        """Save this cycle if asked, on entering a failure state, or on schedule; returns the folder written."""
        entered = state != self._last_state and state in self.config.on_states
        self._last_state = state
        scheduled = self.config.every_n_cycles > 0 and number % self.config.every_n_cycles == 0
        if not self.enabled or not (self.requested or entered or scheduled):
            return None
        reason = "request" if self.requested else ("state" if entered else "schedule")
        self.requested = False
        try:
            return self._write(number, reason, color, depth, K, report)
        except OSError as e:
            self.failures += 1
            log.error("snapshot of cycle %d not saved: %s", number, e)
            return None

    def _write(self, number: int, reason: str, color: np.ndarray, depth: np.ndarray, K: np.ndarray,
               report: dict[str, Any]) -> Path:
        assert self.config.dir is not None
        root = self.config.dir
        root.mkdir(parents=True, exist_ok=True)
        folder = root / f"{time.strftime('%Y%m%d-%H%M%S')}-cycle{number:08d}"
        h, w = depth.shape
        info = RecordingInfo("snapshot", CameraInfo(w, h, np.asarray(K, float)), self.board, self.roi_size_px)
        RecordingWriter(folder, info).write(0, color, depth, timestamp_s=time.time(), K=K,
                                            extra={"binpick_snapshot": {"cycle": number, "reason": reason,
                                                                        **report}})
        log.info("snapshot of cycle %d (%s): %s", number, reason, folder)
        self._prune(root)
        return folder

    def _prune(self, root: Path) -> None:
        snaps = sorted(p for p in root.iterdir() if p.is_dir() and "-cycle" in p.name)
        for old in snaps[: max(0, len(snaps) - self.config.keep)]:
            shutil.rmtree(old, ignore_errors=True)
