"""The daemon's own perception on calibration frames: each detected part's board-frame pose and score."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from daemon.calibration import Calibration
from daemon.camera import Frame
from daemon.drift import MarkerCheck
from daemon.perception import Perception
from tools.calibrate.source import Cell


@dataclass(frozen=True)
class Part:
    """One detection with its pick pose (board frame: x, y mm, h above the table, yaw deg)."""

    position_mm: np.ndarray
    yaw_deg: float
    score: float
    class_id: int
    low_confidence: bool


def perception(cell: Cell, calibration: Calibration | None) -> Perception:
    """The perception the daemon would run with this configuration and calibration."""
    return Perception.from_config(cell.config, board=cell.board, baseline=calibration.baseline if calibration else None)


def find_parts(per: Perception, frame: Frame) -> tuple[list[Part], bool, MarkerCheck | None]:
    """Parts in one frame (highest first), whether the ROI was found, and the drift check."""
    result = per.process(frame.color, frame.depth, frame.K, frame.dist)
    parts = [Part(np.asarray(q.position_mm, np.float64), q.yaw_deg, float(s), int(c), q.low_confidence)
             for q, s, c in zip(result.poses, result.detections.scores, result.detections.class_ids, strict=True)]
    parts.sort(key=lambda q: -q.position_mm[2])
    return parts, result.view is not None and result.view.pose is not None, result.markers
