"""ArUco marker detection and the ROI homography (paper Eq. 1–2), with float centres and a board-pose fallback.

A marker hidden by the bin, a cable or the arm must not stop the cell: when fewer than four ROI markers are
detected, the missing centres are predicted from the board pose that ``solvePnP`` fits to the visible corners.
A false marker (a part's pattern decoded as a board id) must not move the ROI: of the candidates found for the
board's ids, the set kept is the one that lies as the board does (:func:`consistent_markers`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from itertools import product

import cv2
import numpy as np

from daemon.board import ROI_MARKER_IDS, Board


def detector_parameters() -> cv2.aruco.DetectorParameters:
    """Parameters tuned for small (~20 px) markers: sub-pixel corners, finer perspective removal.

    The search around a marker's last corners uses the same ones: the corners found in a window and in the
    whole image must be the same, so that a snapshot replayed alone gives the targets of its cycle.
    """
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    p.cornerRefinementWinSize = 3
    p.perspectiveRemovePixelPerCell = 8
    # four adaptive-threshold windows, 5 to 29 px: they find the markers as often as six windows from 3 to 33 px,
    # in fewer passes
    p.adaptiveThreshWinSizeMin = 5
    p.adaptiveThreshWinSizeMax = 29
    p.adaptiveThreshWinSizeStep = 8
    p.minMarkerPerimeterRate = 0.02
    return p


class MarkerDetector:
    """Finds the board's markers in a colour image; with a hint of where they were, looks there first."""

    def __init__(self, board: Board) -> None:
        self.board = board
        self._detector = cv2.aruco.ArucoDetector(board.aruco_dictionary(), detector_parameters())

    def detect(self, image: np.ndarray, near: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """Marker id → (4, 2) float corners (TL, TR, BR, BL) for the board's markers found in ``image``.

        ``near`` (id → corners from a previous frame) makes detection search a window around each of those
        markers only, ~10× faster; if any of them is not found there, the whole image is searched.
        """
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        found: dict[int, np.ndarray] = {}
        if near:
            for mid, quad in near.items():
                found.update(self._in_window(gray, quad, mid))
        if not near or not all(mid in found for mid in near):
            found = consistent_markers(self._search(gray, (0, 0)), self.board)
        return {mid: _refine_corners(gray, quad) for mid, quad in found.items()}

    def _in_window(self, gray: np.ndarray, quad: np.ndarray, marker_id: int) -> dict[int, np.ndarray]:
        side = float(np.max(np.ptp(quad, axis=0)))
        x0, y0 = np.maximum(np.floor(quad.min(axis=0) - side).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(quad.max(axis=0) + side).astype(int) + 1, gray.shape[::-1])
        if x0 >= x1 or y0 >= y1:
            return {}
        found = self._search(gray[y0:y1, x0:x1], (x0, y0)).get(marker_id, [])
        return {marker_id: found[0]} if found else {}

    def _search(self, gray: np.ndarray, offset: tuple[int, int]) -> dict[int, list[np.ndarray]]:
        """Every candidate (4, 2) corners of each board id found, in the detector's order."""
        corners, ids, _ = self._detector.detectMarkers(np.ascontiguousarray(gray))
        found: dict[int, list[np.ndarray]] = {}
        if ids is None:
            return found
        for c, i in zip(corners, ids.ravel(), strict=True):
            if int(i) in self.board.markers:
                found.setdefault(int(i), []).append(c.reshape(4, 2).astype(np.float64) + offset)
        return found


MAX_LAYOUT_RESIDUAL_PX = 3.0
"""Markers lying as the board does fit one homography to 0.2–0.5 px RMS (corners of generated and real frames);
a false marker among them puts it tens of pixels off."""


def layout_residual_px(corners: dict[int, np.ndarray], board: Board) -> float:
    """RMS distance (px) of the markers' corners from the one board → image homography that fits them all (0 for
    fewer than two markers: one marker fits any homography)."""
    if len(corners) < 2:
        return 0.0
    obj = np.concatenate([board.corners_mm(i) for i in corners]).astype(np.float64)
    img = np.concatenate(list(corners.values()))
    H, _ = cv2.findHomography(obj, img, 0)
    if H is None:
        return float("inf")
    fit = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((fit - img) ** 2, axis=1))))


def consistent_markers(candidates: dict[int, list[np.ndarray]], board: Board) -> dict[int, np.ndarray]:
    """One corner set per board id, chosen so that the markers lie as the board does: of every choice among an
    id's candidates, the one with the smallest :func:`layout_residual_px`; then, while that residual exceeds
    :data:`MAX_LAYOUT_RESIDUAL_PX`, the marker whose removal lowers it most is dropped (a false marker whose
    true one was not found; the ROI then predicts that one from the board pose)."""
    def best(sets: Iterable[dict[int, np.ndarray]]) -> tuple[float, dict[int, np.ndarray]]:
        """The set of smallest residual, with it (each residual fitted once)."""
        return min(((layout_residual_px(c, board), c) for c in sets), key=lambda rc: rc[0], default=(0.0, {}))

    ids = sorted(candidates)
    residual, chosen = best(dict(zip(ids, pick, strict=True)) for pick in product(*(candidates[i] for i in ids)))
    while len(chosen) > 2 and residual > MAX_LAYOUT_RESIDUAL_PX:
        residual, chosen = best({k: v for k, v in chosen.items() if k != drop} for drop in chosen)
    return chosen


_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)


def _refine_corners(gray: np.ndarray, quad: np.ndarray) -> np.ndarray:
    """Sub-pixel corners refined on the whole image, so that the result does not depend on where the search
    ran (a window or the full frame) and replays of a frame give the same ROI."""
    pts = np.ascontiguousarray(quad, dtype=np.float32).reshape(-1, 1, 2)
    cv2.cornerSubPix(gray, pts, (3, 3), (-1, -1), _SUBPIX_CRITERIA)
    return pts.reshape(4, 2).astype(np.float64)


def marker_centres(corners: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Float centre of each marker (intersection of its diagonals; the mean would be biased by perspective)."""
    return {i: _diagonal_intersection(c) for i, c in corners.items()}


def _diagonal_intersection(c: np.ndarray) -> np.ndarray:
    p, r = c[0], c[2] - c[0]
    q, s = c[1], c[3] - c[1]
    denom = r[0] * s[1] - r[1] * s[0]
    if abs(denom) < 1e-12:
        return c.mean(axis=0)
    t = ((q[0] - p[0]) * s[1] - (q[1] - p[1]) * s[0]) / denom
    return p + t * r


@dataclass(frozen=True)
class BoardPose:
    """Board → camera transform: X_cam = R · X_board + t (mm), board z pointing into the table."""

    R: np.ndarray
    t: np.ndarray
    reprojection_px: float


def estimate_board_pose(corners: dict[int, np.ndarray], board: Board, K: np.ndarray,
                        dist: np.ndarray | None = None) -> BoardPose | None:
    """Fit the board pose to all visible marker corners (needs at least one marker); None if it fails."""
    ids = [i for i in sorted(corners) if i in board.markers]
    if not ids:
        return None
    obj = np.concatenate([np.c_[board.corners_mm(i), np.zeros(4)] for i in ids])
    img = np.concatenate([corners[i] for i in ids])
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    # the board is planar: IPPE's closed form (half the cost of the iterative solver), then refined
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    if len(ids) > 1:
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return BoardPose(cv2.Rodrigues(rvec)[0], tvec.ravel(), err)


def project_board_points(pose: BoardPose, points_mm: np.ndarray, K: np.ndarray,
                         dist: np.ndarray | None = None) -> np.ndarray:
    """Image pixels of board points (N, 2) mm on the table plane, or (N, 3) with z (into the table)."""
    pts = np.asarray(points_mm, dtype=np.float64)
    if pts.shape[1] == 2:
        pts = np.c_[pts, np.zeros(len(pts))]
    rvec = cv2.Rodrigues(pose.R)[0]
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    proj, _ = cv2.projectPoints(pts, rvec, pose.t.reshape(3, 1), K, dist)
    return proj.reshape(-1, 2)


def roi_centres(corners: dict[int, np.ndarray], board: Board, K: np.ndarray,
                dist: np.ndarray | None = None) -> np.ndarray | None:
    """Image centres of markers 0..3 (4, 2): detected ones as measured, missing ones from the board pose."""
    centres = marker_centres(corners)
    if all(i in centres for i in ROI_MARKER_IDS):
        return np.stack([centres[i] for i in ROI_MARKER_IDS])
    pose = estimate_board_pose(corners, board, K, dist)
    if pose is None:
        return None
    predicted = project_board_points(pose, board.roi_centres_mm(), K, dist)
    return np.stack([centres.get(i, predicted[k]) for k, i in enumerate(ROI_MARKER_IDS)])


def roi_homography(centres_px: np.ndarray, size_px: int) -> np.ndarray:
    """Homography mapping image centres of markers 0, 1, 2, 3 to (0,0), (S,0), (0,S), (S,S)."""
    s = float(size_px)
    dst = np.array([[0, 0], [s, 0], [0, s], [s, s]], dtype=np.float64)
    return cv2.getPerspectiveTransform(np.asarray(centres_px, np.float32), dst.astype(np.float32)).astype(np.float64)


def warp_roi(image: np.ndarray, H: np.ndarray, size_px: int) -> np.ndarray:
    """The ROI image: ``image`` warped by ``H`` to ``size_px`` × ``size_px`` (bilinear)."""
    return cv2.warpPerspective(image, H, (size_px, size_px), flags=cv2.INTER_LINEAR)


@dataclass(frozen=True)
class RoiView:
    """Where the ROI is in one camera image: homography, marker centres, detected corners, board pose."""

    H: np.ndarray
    """Image pixels → ROI pixels."""
    centres_px: np.ndarray
    corners: dict[int, np.ndarray]
    pose: BoardPose | None
    predicted: tuple[int, ...]
    """ROI marker IDs not detected, whose centres come from the board pose."""


def locate_roi(detector: MarkerDetector, image: np.ndarray, K: np.ndarray, dist: np.ndarray | None,
               size_px: int, near: dict[int, np.ndarray] | None = None) -> RoiView | None:
    """Detect the markers (first ``near`` their last corners, if given) and resolve the ROI (board-pose
    fallback for hidden markers); None if impossible."""
    corners = detector.detect(image, near)
    centres = roi_centres(corners, detector.board, K, dist)
    if centres is None:
        return None
    pose = estimate_board_pose(corners, detector.board, K, dist)
    predicted = tuple(i for i in ROI_MARKER_IDS if i not in corners)
    return RoiView(roi_homography(centres, size_px), centres, corners, pose, predicted)
