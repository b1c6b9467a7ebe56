"""3D pick pose of a detected box (paper Eq. 8–10 and our metric method), pure functions.

``metric`` (default): robust depth (median of valid depth over the inner half of the box, never one pixel),
back-projection with K, and the board pose from the marker corners, so raised parts get no parallax error and
the camera need not look straight down. ``paper``: x, y from the ROI pixel scale, h = h_c − d with d the depth
at the box centre; kept to reproduce the reference method.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from daemon.geometry.rbox import rbox_to_corners
from daemon.markers import BoardPose

INNER_WIDTH = 0.5
INNER_LENGTH = 0.8
"""Share of the box's width and length whose depth is used (the rim of a box sees the floor behind it)."""
MIN_DEPTH_PIXELS = 12
EXCLUSIVE_SHARE = 0.3
"""Pixels shared with other detections are left out only if this share of the object's valid depth remains."""


@dataclass(frozen=True)
class Pose:
    """Pick point (board frame, h above the table) and yaw of one object."""

    position_mm: tuple[float, float, float]
    yaw_deg: float
    valid_depth_share: float
    low_confidence: bool
    """True when the depth over the object was missing and h comes from the floor plane + part height."""


def _homogeneous(pts: np.ndarray) -> np.ndarray:
    """Points (N, 2) with a column of ones appended (np.c_ costs ten times more on small arrays)."""
    return np.column_stack([pts, np.ones(len(pts))])


def roi_to_image(H_inv: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """ROI points (N, 2) → camera pixels through the inverse ROI homography (paper Eq. 8)."""
    q = _homogeneous(pts) @ H_inv.T
    return q[:, :2] / q[:, 2:3]


def outlines_px(H_inv: np.ndarray, boxes: np.ndarray) -> list[np.ndarray]:
    """Each ROI box's corners (4, 2) in camera pixels, one homography product for all of them."""
    corners = rbox_to_corners(np.asarray(boxes, dtype=np.float64).reshape(-1, 5))
    return list(roi_to_image(H_inv, corners.reshape(-1, 2)).reshape(-1, 4, 2))


def _quad_mask(shape: tuple[int, int], quads_px: list[np.ndarray], box: tuple[int, int, int, int]) -> np.ndarray:
    """Mask over ``box`` = (x0, y0, x1, y1) of the union of pixel quadrilaterals."""
    x0, y0, x1, y1 = box
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    for q in quads_px:
        cv2.fillConvexPoly(mask, np.rint((q - (x0, y0)) * 16).astype(np.int32), 1, cv2.LINE_8, shift=4)
    return mask > 0


def object_depth_pixels(depth_mm: np.ndarray, quad_px: np.ndarray, exclude_px: list[np.ndarray]
                        ) -> tuple[np.ndarray, np.ndarray, float]:
    """Pixels (N, 2) and valid depths (N,) inside ``quad_px`` and outside every ``exclude_px`` quad.

    Also returns the share of valid depth over the object's own pixels. Pixels shared with another detected
    object are left out: whichever of the two lies on top, they would mix two surfaces.
    """
    h, w = depth_mm.shape
    x0, y0 = np.maximum(np.floor(quad_px.min(axis=0)).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(quad_px.max(axis=0)).astype(int) + 1, (w, h))
    if x0 >= x1 or y0 >= y1:
        return np.zeros((0, 2)), np.zeros(0), 0.0
    box = (int(x0), int(y0), int(x1), int(y1))
    values = depth_mm[y0:y1, x0:x1]
    own = _quad_mask(depth_mm.shape, [quad_px], box)
    region = own
    if exclude_px:
        exclusive = own & ~_quad_mask(depth_mm.shape, exclude_px, box)
        # only when enough of the object's own depth is left: a pen buried in a pile keeps its whole box
        enough = max(MIN_DEPTH_PIXELS, EXCLUSIVE_SHARE * np.count_nonzero(own & (values > 0)))
        if np.count_nonzero(exclusive & (values > 0)) >= enough:
            region = exclusive
    valid = region & (values > 0)
    share = float(np.count_nonzero(valid)) / max(1, int(np.count_nonzero(region)))
    ys, xs = np.nonzero(valid)
    return np.column_stack([xs + x0, ys + y0]).astype(np.float64), values[valid].astype(np.float64), share


def fit_height_along_axis(s_mm: np.ndarray, h_mm: np.ndarray) -> float:
    """Height at s = 0 of a robust straight-line fit h(s) along the object's axis (tilted parts, one end hidden)."""
    med = float(np.median(h_mm))
    mad = float(np.median(np.abs(h_mm - med)))
    keep = np.abs(h_mm - med) <= max(3.0, 3.0 * 1.4826 * mad)
    s, h = s_mm[keep], h_mm[keep]
    if len(s) < MIN_DEPTH_PIXELS or np.ptp(s) < 15.0:
        return float(np.median(h))
    slope, intercept = np.polyfit(s, h, 1)
    if abs(slope) > np.tan(np.deg2rad(35)):
        return float(np.median(h))
    return float(intercept)


def _ray_to_board(pose: BoardPose, K_inv: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and ray directions (N, 3) of pixels, in the board frame (z into the table)."""
    dirs_cam = _homogeneous(px) @ K_inv.T
    return -pose.R.T @ pose.t, dirs_cam @ pose.R


def _on_height(origin: np.ndarray, dirs: np.ndarray, h_mm: float) -> np.ndarray:
    """Intersections of board-frame rays with the plane at height h above the table (z = −h)."""
    s = (-h_mm - origin[2]) / dirs[:, 2]
    return origin + dirs * s[:, None]


def _yaw_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(b[1] - a[1], b[0] - a[0]))) % 180.0


def metric_pose(rbox: np.ndarray, H_inv: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, pose: BoardPose,
                *, exclude_px: Sequence[np.ndarray] = (), fallback_height_mm: float,
                min_valid_share: float = 0.2) -> Pose:
    """Pose from robust depth + back-projection; falls back to a known top height when depth is missing.

    ``exclude_px`` are the frame's other detections as image quads (:func:`outlines_px`): their pixels are
    kept out of this one's depth.
    """
    rbox = np.asarray(rbox, dtype=np.float64)
    inner = rbox.copy()
    inner[2] *= INNER_LENGTH
    inner[3] *= INNER_WIDTH
    px, z, share = object_depth_pixels(depth_mm, roi_to_image(H_inv, rbox_to_corners(inner)), list(exclude_px))
    K_inv = np.linalg.inv(K)
    origin, centre_dir = _ray_to_board(pose, K_inv, roi_to_image(H_inv, rbox[None, :2]))
    # the long axis: two points on it, back-projected onto the board plane first to get its direction
    a = np.deg2rad(rbox[4])
    half = rbox[2] / 2 * np.array([np.cos(a), -np.sin(a)])
    _, end_dirs = _ray_to_board(pose, K_inv, roi_to_image(H_inv, np.stack([rbox[:2] - half, rbox[:2] + half])))
    low = len(z) < MIN_DEPTH_PIXELS or share < min_valid_share
    if low:
        h = fallback_height_mm
    else:
        points = (z[:, None] * (_homogeneous(px) @ K_inv.T) - pose.t) @ pose.R  # board frame
        guess = _on_height(origin, centre_dir, float(np.median(-points[:, 2])))[0]
        ends = _on_height(origin, end_dirs, float(-guess[2]))
        axis = (ends[1] - ends[0])[:2] / max(np.linalg.norm((ends[1] - ends[0])[:2]), 1e-9)
        h = fit_height_along_axis((points[:, :2] - guess[:2]) @ axis, -points[:, 2])
    top = _on_height(origin, centre_dir, h)[0]
    ends = _on_height(origin, end_dirs, h)
    return Pose((float(top[0]), float(top[1]), float(h)), _yaw_deg(ends[0], ends[1]), share, low)


def paper_pose(rbox: np.ndarray, H_inv: np.ndarray, depth_mm: np.ndarray, mm_per_px: float,
               camera_height_mm: float) -> Pose:
    """The reference method: x = s·kx, y = s·ky, h = h_c − d(centre pixel), yaw from the box angle."""
    rbox = np.asarray(rbox, dtype=np.float64)
    u, v = np.rint(roi_to_image(H_inv, rbox[None, :2])[0]).astype(int)
    inside = 0 <= v < depth_mm.shape[0] and 0 <= u < depth_mm.shape[1]
    d = float(depth_mm[v, u]) if inside else 0.0
    h = camera_height_mm - d if d > 0 else 0.0
    return Pose((float(rbox[0] * mm_per_px), float(rbox[1] * mm_per_px), h), float(-rbox[4]) % 180.0,
                1.0 if d > 0 else 0.0, d == 0)


def camera_height_mm(pose: BoardPose) -> float:
    """Distance of the camera centre from the table plane (the paper's h_c), from the board pose."""
    return float(-(-pose.R.T @ pose.t)[2])
