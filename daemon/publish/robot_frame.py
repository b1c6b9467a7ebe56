"""A target in the robot base frame: the TCP position and the UR rotation vector of the grasp.

The grasp convention (:func:`grasp_rotvec`): tool x along the part's axis, tool y level and across it (the
fingers close along tool y), tool z along the part's normal, into it. For a part lying flat this is the top-down
grasp ``rpy2rotvec([π, 0, yaw])``; a leaning part turns it by the tilt about the tool's own y axis. The example
URScript program (tools/urscript/binpick_pick.script) composes the same pose from the RTDE registers. The board →
base transform comes from commissioning (``binpick calibrate robot``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from daemon.calibration import RobotTransform


def part_axis(yaw_deg: float, tilt_deg: float) -> np.ndarray:
    """Unit vector along the part's axis in the right-handed board frame (z into the table), toward ``yaw_deg``:
    it rises (board −z) when ``tilt_deg`` is positive (FORMATS.md §2)."""
    a, t = math.radians(yaw_deg), math.radians(tilt_deg)
    return np.array([math.cos(t) * math.cos(a), math.cos(t) * math.sin(a), -math.sin(t)])


def base_axis_rad(robot: RobotTransform, yaw_deg: float, tilt_deg: float) -> tuple[float, float]:
    """The part's axis in the robot base: ``(yaw about base z, tilt above the base xy plane)`` in rad."""
    d = np.asarray(robot.R) @ part_axis(yaw_deg, tilt_deg)
    return math.atan2(d[1], d[0]), math.asin(float(np.clip(d[2], -1.0, 1.0)))


def base_yaw_rad(robot: RobotTransform, yaw_deg: float) -> float:
    """The part's axis (board yaw, lying flat) as an angle about the base z axis."""
    return base_axis_rad(robot, yaw_deg, 0.0)[0]


def grasp_rotvec(yaw_rad: float, tilt_rad: float = 0.0) -> np.ndarray:
    """UR rotation vector of the grasp: the top-down grasp ``Rz(yaw)·Rx(π)`` (tool z down, tool x along base
    direction ``yaw``) turned by ``tilt_rad`` about the tool's own y axis, so that tool x rises with the part."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    ct, st = math.cos(tilt_rad), math.sin(tilt_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[ct, 0.0, st], [0.0, 1.0, 0.0], [-st, 0.0, ct]])
    return cv2.Rodrigues(Rz @ np.diag([1.0, -1.0, -1.0]) @ Ry)[0].ravel()


def base_point_mm(robot: RobotTransform, position_mm: Sequence[float]) -> np.ndarray:
    """The pick point ``(x, y, h)`` (board mm, h up; the board frame's z points into the table) in the robot base."""
    x, y, h = position_mm[:3]
    return robot.apply(np.array([[x, y, -h]]))[0]


def tcp_pose(robot: RobotTransform, position_mm: tuple[float, float, float], yaw_deg: float) -> np.ndarray:
    """``[x, y, z, rx, ry, rz]`` (m, rad) in the robot base of the top-down grasp (the part taken as lying flat)
    at the pick point ``(x, y, h)`` (board mm, h up)."""
    p = base_point_mm(robot, position_mm) / 1000.0
    return np.concatenate([p, grasp_rotvec(base_yaw_rad(robot, yaw_deg))])


def grasp_pose(robot: RobotTransform, position_mm: tuple[float, float, float], yaw_deg: float,
               tilt_deg: float) -> np.ndarray:
    """``[x, y, z, rx, ry, rz]`` (m, rad) in the robot base of the grasp along the part: tool x along its axis as
    it leans by ``tilt_deg``, at the pick point ``(x, y, h)`` (board mm, h up)."""
    p = base_point_mm(robot, position_mm) / 1000.0
    return np.concatenate([p, grasp_rotvec(*base_axis_rad(robot, yaw_deg, tilt_deg))])
