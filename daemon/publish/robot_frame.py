"""A target in the robot base frame: the TCP position and the UR rotation vector of a top-down grasp.

The board frame has z into the table, so a tool pointing down has its z along board +z; its x lies along the
part's axis (yaw in the board plane). The board → base transform comes from commissioning
(``binpick calibrate robot``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from daemon.calibration import RobotTransform


def grasp_axes_board(yaw_deg: float) -> np.ndarray:
    """Tool axes (columns x, y, z) of a top-down grasp along a part at ``yaw_deg``, in the board frame."""
    a = math.radians(yaw_deg)
    x = np.array([math.cos(a), math.sin(a), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    return np.column_stack([x, np.cross(z, x), z])


def tcp_pose(robot: RobotTransform, position_mm: tuple[float, float, float], yaw_deg: float) -> np.ndarray:
    """``[x, y, z, rx, ry, rz]`` (m, rad) in the robot base for the pick point ``(x, y, h)`` (board mm, h up)."""
    x, y, h = position_mm
    p = robot.apply(np.array([[x, y, -h]]))[0] / 1000.0
    rvec, _ = cv2.Rodrigues(np.asarray(robot.R) @ grasp_axes_board(yaw_deg))
    return np.concatenate([p, rvec.ravel()])


def base_yaw_rad(robot: RobotTransform, yaw_deg: float) -> float:
    """The part's axis as an angle about the base z axis (what the example URScript turns the tool by)."""
    d = np.asarray(robot.R) @ grasp_axes_board(yaw_deg)[:, 0]
    return math.atan2(d[1], d[0])
