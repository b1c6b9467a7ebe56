"""The grasp a leaning part should get, built from geometry alone (not from daemon.publish.robot_frame): tool x
along the part's axis in the robot base, tool y level and across it, tool z completing the right-handed frame."""

from __future__ import annotations

import math

import cv2
import numpy as np


def expected_tool_axes(robot_R: np.ndarray, yaw_deg: float, tilt_deg: float) -> np.ndarray:
    """Columns: tool x, y, z in the base for a part whose axis points along ``yaw_deg`` and rises by ``tilt_deg``
    there (board frame right-handed, z into the table, so rising is board −z)."""
    a, t = math.radians(yaw_deg), math.radians(tilt_deg)
    x = np.asarray(robot_R, float) @ [math.cos(t) * math.cos(a), math.cos(t) * math.sin(a), -math.sin(t)]
    y = np.cross(x, [0.0, 0.0, 1.0])
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def angle_between_deg(rotvec: np.ndarray, axes: np.ndarray) -> float:
    """The angle (°) of the rotation between the pose's rotation vector and the frame ``axes``."""
    R = cv2.Rodrigues(np.asarray(rotvec, float))[0]
    return math.degrees(float(np.linalg.norm(cv2.Rodrigues(R.T @ axes)[0])))
