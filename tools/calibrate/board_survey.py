"""The board as one frame shows it: every marker found, the table plane from the depth around the markers,
and the marker centres and corners in millimetres where the colour rays meet that plane.

Commissioning is not time-critical, so markers the daemon's detector misses are searched again in the
max-channel image, where a coloured bin touching a marker's white quiet zone looks as light as the board
(marker ID1 of the real frame ``../shared/real/paper_scene_1``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np

from daemon.board import ROI_MARKER_IDS, Board
from daemon.camera import Frame
from daemon.markers import BoardPose, MarkerDetector, estimate_board_pose, marker_centres
from tools.calibrate.geometry import Plane, back_project, fit_plane_ransac

WINDOW_SIDES = 1.5
"""Depth is sampled in a square of ± this many marker sides around each marker centre."""
MAX_PLANE_POINTS = 20000


def detect_markers(detector: MarkerDetector, image: np.ndarray) -> dict[int, np.ndarray]:
    """Marker id → corners: from the grey image, then from the max-channel image for markers still missing."""
    found = detector.detect(image)
    if any(i not in found for i in detector.board.markers):
        for i, quad in detector.detect(np.ascontiguousarray(image.max(axis=2))).items():
            found.setdefault(i, quad)
    return found


def table_points(depth: np.ndarray, K: np.ndarray, corners: dict[int, np.ndarray]) -> np.ndarray:
    """Camera-frame points (N, 3) mm of the valid depth in a window around each marker."""
    h, w = depth.shape
    pts = []
    for quad in corners.values():
        side = float(np.mean(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1)))
        c = quad.mean(axis=0)
        x0, y0 = np.maximum(np.floor(c - WINDOW_SIDES * side).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(c + WINDOW_SIDES * side).astype(int) + 1, (w, h))
        v, u = np.nonzero(depth[y0:y1, x0:x1])
        z = depth[y0:y1, x0:x1][v, u].astype(np.float64)
        pts.append(back_project(np.c_[u + x0, v + y0], z, K))
    out = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(out) > MAX_PLANE_POINTS:
        out = out[np.random.default_rng(0).choice(len(out), MAX_PLANE_POINTS, replace=False)]
    return out


def edge_sharpness(gray: np.ndarray, quad: np.ndarray) -> float:
    """How crisp a marker's outline is: the steepest grey-level step across its edges per pixel, as a share
    of the marker's black-to-white contrast (about 0.5 in focus, below 0.15 blurred or smeared)."""
    g = gray.astype(np.float32)
    grad = cv2.magnitude(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
    h, w = gray.shape
    steps = []
    for a, b in zip(quad, np.roll(quad, -1, axis=0), strict=True):
        for s in (0.25, 0.5, 0.75):
            x, y = np.rint(a + s * (b - a)).astype(int)
            steps.append(float(grad[max(y - 1, 0):min(y + 2, h), max(x - 1, 0):min(x + 2, w)].max()))
    side = float(np.max(np.ptp(quad, axis=0)))
    x0, y0 = np.maximum(np.floor(quad.min(axis=0) - side / 4).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(quad.max(axis=0) + side / 4).astype(int) + 1, (w, h))
    lo, hi = np.percentile(g[y0:y1, x0:x1], (5, 95))
    return float(np.median(steps) / max(hi - lo, 1.0))


@dataclass(frozen=True)
class Survey:
    """One frame's view of the board, in image pixels and in camera millimetres."""

    corners_px: dict[int, np.ndarray]
    centres_px: dict[int, np.ndarray]
    plane: Plane | None
    centres_mm: dict[int, np.ndarray]
    corners_mm: dict[int, np.ndarray]
    pose: BoardPose | None
    sharpness: dict[int, float]

    def side_mm(self, marker_id: int) -> float:
        """Mean side length of one marker on the table plane."""
        q = self.corners_mm[marker_id]
        return float(np.mean(np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1)))

    def distance_mm(self, a: int, b: int) -> float:
        return float(np.linalg.norm(self.centres_mm[a] - self.centres_mm[b]))


def survey(frame: Frame, detector: MarkerDetector) -> Survey:
    """Find the markers, fit the table plane to the depth around them, measure them on that plane."""
    corners = detect_markers(detector, frame.color)
    centres = marker_centres(corners)
    plane = None
    centres_mm: dict[int, np.ndarray] = {}
    corners_mm: dict[int, np.ndarray] = {}
    pts = table_points(frame.depth, frame.K, corners)
    if len(pts) >= 100:
        plane = fit_plane_ransac(pts)
        for i, quad in corners.items():
            corners_mm[i] = plane.intersect_rays(quad, frame.K)
            centres_mm[i] = plane.intersect_rays(centres[i].reshape(1, 2), frame.K)[0]
    gray = cv2.cvtColor(frame.color, cv2.COLOR_BGR2GRAY)
    sharp = {i: edge_sharpness(gray, q) for i, q in corners.items()}
    return Survey(corners, centres, plane, centres_mm, corners_mm,
                  estimate_board_pose(corners, detector.board, frame.K), sharp)


def spacing_pairs(board: Board) -> list[tuple[int, int]]:
    """The marker pairs whose centre distance is checked: every pair of the ROI markers (sides, diagonals)."""
    return list(itertools.combinations([i for i in ROI_MARKER_IDS if i in board.markers], 2))
