"""The hand-written geometry of commissioning: back-projection, robust plane fit, Kabsch rigid fit, UR poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def back_project(uv: np.ndarray, z_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) mm of pixels (N, 2) with depth along the optical axis (N,) mm."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    z = np.asarray(z_mm, np.float64).ravel()
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * z, y * z, z], axis=1)


@dataclass(frozen=True)
class Plane:
    """n · X = d in the camera frame (mm), n a unit vector pointing away from the camera (d > 0)."""

    normal: np.ndarray
    d: float
    rms_mm: float
    inliers: int

    @property
    def tilt_deg(self) -> float:
        """Angle between the optical axis and the plane normal: 0 when the camera looks straight down."""
        return float(np.degrees(np.arccos(np.clip(abs(self.normal[2]), 0.0, 1.0))))

    def intersect_rays(self, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
        """Where the camera rays through pixels (N, 2) meet the plane: (N, 3) mm."""
        rays = back_project(uv, np.ones(len(np.asarray(uv).reshape(-1, 2))), K)
        return rays * (self.d / (rays @ self.normal))[:, None]


def fit_plane_lsq(points: np.ndarray) -> Plane:
    """Total-least-squares plane through (N, 3) points: the normal is the smallest singular direction."""
    pts = np.asarray(points, np.float64)
    centroid = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - centroid, full_matrices=False)
    n = vt[2]
    d = float(n @ centroid)
    if d < 0:
        n, d = -n, -d
    rms = float(np.sqrt(np.mean((pts @ n - d) ** 2)))
    return Plane(n, d, rms, len(pts))


def fit_plane_ransac(points: np.ndarray, threshold_mm: float = 4.0, iterations: int = 200,
                     seed: int = 0) -> Plane:
    """Plane robust to outliers (a bin wall, a hand): RANSAC on 3-point samples, then least squares on the
    inliers of the best sample, refitted once more on the inliers of that fit."""
    pts = np.asarray(points, np.float64)
    if len(pts) < 3:
        raise ValueError("a plane needs at least 3 points")
    rng = np.random.default_rng(seed)
    best: np.ndarray | None = None
    for _ in range(iterations):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        inliers = np.abs((pts - a) @ n) < threshold_mm
        if best is None or inliers.sum() > best.sum():
            best = inliers
    if best is None or best.sum() < 3:
        raise ValueError("no plane found")
    plane = fit_plane_lsq(pts[best])
    final = np.abs(pts @ plane.normal - plane.d) < threshold_mm
    return fit_plane_lsq(pts[final])


@dataclass(frozen=True)
class RigidFit:
    """dst ≈ R · src + t with each point's residual and its leave-one-out prediction error (mm)."""

    R: np.ndarray
    t: np.ndarray
    residuals: np.ndarray
    loo_errors: np.ndarray

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals ** 2)))


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation and translation minimising Σ‖R·src + t − dst‖² (Kabsch/Umeyama without scale)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])  # a proper rotation, never a reflection
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> RigidFit:
    """Kabsch fit with per-point residuals; with 4+ points also how far each point is from the fit of the
    others, which names a badly taught point even when the fit spreads its error over all of them."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if len(src) < 3:
        raise ValueError("a rigid fit needs at least 3 points")
    R, t = kabsch(src, dst)
    residuals = np.linalg.norm(src @ R.T + t - dst, axis=1)
    loo = residuals.copy()
    if len(src) >= 4:
        for k in range(len(src)):
            keep = np.arange(len(src)) != k
            Rk, tk = kabsch(src[keep], dst[keep])
            loo[k] = np.linalg.norm(Rk @ src[k] + tk - dst[k])
    return RigidFit(R, t, residuals, loo)


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix (deg); atan2 of its sine and cosine parts stays exact near 0°."""
    R = np.asarray(R, np.float64)
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.degrees(np.arctan2(sin, (np.trace(R) - 1.0) / 2.0)))
