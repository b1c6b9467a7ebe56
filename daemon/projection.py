"""Between the three frames the pipeline works in: camera pixels, ROI pixels and the board frame.

The ROI homography ``H`` maps camera pixels to ROI pixels (:mod:`daemon.markers`); the board pose maps board
millimetres into the camera frame, X_cam = R · X_board + t, with the board's z axis pointing into the table, so a
point h above the table has z = −h. The pose (:mod:`daemon.pose`) and pick selection's finger check
(:mod:`daemon.picking`) both move points between these frames with the functions here.
"""

from __future__ import annotations

import numpy as np

from daemon.geometry.rbox import rbox_to_corners
from daemon.markers import BoardPose


def homogeneous(pts: np.ndarray) -> np.ndarray:
    """Points (N, 2) with a column of ones appended (``np.c_`` costs ten times more on small arrays)."""
    return np.column_stack([pts, np.ones(len(pts))])


def roi_to_image(H_inv: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """ROI points (N, 2) → camera pixels through the inverse ROI homography (paper Eq. 8)."""
    q = homogeneous(pts) @ H_inv.T
    return q[:, :2] / q[:, 2:3]


def box_quads_px(H_inv: np.ndarray, boxes: np.ndarray, length: float | np.ndarray = 1.0,
                 width: float | np.ndarray = 1.0) -> np.ndarray:
    """Camera-pixel quads (N, 4, 2) of ROI boxes (N, 5), their lengths and widths scaled by ``length`` and
    ``width`` (one share for all boxes, or one per box)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    scale = np.ones_like(boxes)
    scale[:, 2], scale[:, 3] = length, width
    return roi_to_image(H_inv, rbox_to_corners(boxes * scale).reshape(-1, 2)).reshape(-1, 4, 2)


def outlines_px(H_inv: np.ndarray, boxes: np.ndarray) -> list[np.ndarray]:
    """Each ROI box's corners (4, 2) in camera pixels, one homography product for all of them."""
    return list(box_quads_px(H_inv, boxes))


def board_to_image(points: np.ndarray, K: np.ndarray, pose: BoardPose) -> np.ndarray:
    """Board-frame points (N, 3, z into the table) → camera pixels (N, 2)."""
    cam = points @ pose.R.T + pose.t
    return (cam @ K.T)[:, :2] / cam[:, 2:3]


def board_to_roi(points: np.ndarray, H: np.ndarray, K: np.ndarray, pose: BoardPose) -> np.ndarray:
    """Board-frame points (N, 3, z into the table) → ROI pixels (N, 2)."""
    roi = homogeneous(board_to_image(points, K, pose)) @ H.T
    return roi[:, :2] / roi[:, 2:3]


def pixel_rays(pose: BoardPose, K_inv: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The camera centre and the ray directions (N, 3) of camera pixels, in the board frame (z into the table)."""
    dirs_cam = homogeneous(px) @ K_inv.T
    return -pose.R.T @ pose.t, dirs_cam @ pose.R


def on_height(origin: np.ndarray, dirs: np.ndarray, h_mm: float | np.ndarray) -> np.ndarray:
    """Where board-frame rays from ``origin`` meet the plane h above the table (z = −h; one h, or one per ray)."""
    s = (-h_mm - origin[2]) / dirs[:, 2]
    return origin + dirs * s[:, None]


def board_points(px: np.ndarray, z_mm: np.ndarray, K_inv: np.ndarray, pose: BoardPose) -> np.ndarray:
    """Camera pixels (N, 2) with their depths (N,) back-projected into the board frame (N, 3), z into the table."""
    return (z_mm[:, None] * (homogeneous(px) @ K_inv.T) - pose.t) @ pose.R


def camera_height_mm(pose: BoardPose) -> float:
    """Distance of the camera centre from the table plane (the paper's h_c), from the board pose."""
    return float(-(-pose.R.T @ pose.t)[2])
