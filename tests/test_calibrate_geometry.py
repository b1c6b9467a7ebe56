"""The hand-written geometry of ``binpick calibrate`` against independent references: a plane fit against
numpy's least squares and known planes with outliers, Kabsch against Horn's quaternion method and known
transforms, the UR grasp rotation against its definition."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from daemon.publish.robot_frame import grasp_rotvec
from tools.calibrate.geometry import (
    back_project,
    fit_plane_lsq,
    fit_plane_ransac,
    kabsch,
    rigid_fit,
    rotation_angle_deg,
)
from tools.calibrate.report import Prompter, StepReport

K = np.array([[380.0, 0.0, 320.0], [0.0, 379.0, 240.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return cv2.Rodrigues(rng.normal(size=3))[0]


def test_least_squares_plane_matches_numpy_lstsq() -> None:
    rng = np.random.default_rng(1)
    xy = rng.uniform(-300, 300, (500, 2))
    z = 800 + 0.02 * xy[:, 0] - 0.01 * xy[:, 1] + rng.normal(0, 0.5, 500)
    pts = np.c_[xy, z]
    (a, b, c), *_ = np.linalg.lstsq(np.c_[xy, np.ones(500)], z, rcond=None)  # z = a x + b y + c
    plane = fit_plane_lsq(pts)
    ref = np.array([-a, -b, 1.0]) / np.linalg.norm([-a, -b, 1.0])
    assert np.degrees(np.arccos(plane.normal @ ref)) < 0.01
    assert plane.d == pytest.approx(c / np.linalg.norm([-a, -b, 1.0]), abs=0.05)


def test_ransac_plane_ignores_a_bin_and_recovers_height_and_tilt() -> None:
    rng = np.random.default_rng(2)
    n_true = cv2.Rodrigues(np.array([np.radians(2.5), np.radians(-1.0), 0.0]))[0] @ np.array([0, 0, 1.0])
    d_true = 791.7
    uv = rng.uniform((0, 0), (640, 480), (4000, 2))
    rays = back_project(uv, np.ones(4000), K)
    pts = rays * (d_true / (rays @ n_true))[:, None] + rng.normal(0, 1.0, (4000, 3))
    pts[:1200, 2] -= rng.uniform(20, 140, 1200)  # 30 % of the points on a raised bin
    plane = fit_plane_ransac(pts)
    assert np.degrees(np.arccos(plane.normal @ n_true)) < 0.05
    assert plane.d == pytest.approx(d_true, abs=0.3)
    assert plane.tilt_deg == pytest.approx(np.degrees(np.arccos(n_true[2])), abs=0.05)
    on = plane.intersect_rays(uv[1200:1210], K)
    np.testing.assert_allclose(on @ plane.normal, plane.d, atol=1e-9)


def horn(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Horn (1987): the rotation is the quaternion of the largest eigenvalue of a 4 × 4 matrix (no SVD)."""
    S = (src - src.mean(0)).T @ (dst - dst.mean(0))
    tr = np.trace(S)
    delta = np.array([S[1, 2] - S[2, 1], S[2, 0] - S[0, 2], S[0, 1] - S[1, 0]])
    N = np.zeros((4, 4))
    N[0, 0], N[0, 1:], N[1:, 0] = tr, delta, delta
    N[1:, 1:] = S + S.T - tr * np.eye(3)
    w, x, y, z = np.linalg.eigh(N)[1][:, -1]
    return np.array([[w*w + x*x - y*y - z*z, 2 * (x*y - w*z), 2 * (x*z + w*y)],
                     [2 * (x*y + w*z), w*w - x*x + y*y - z*z, 2 * (y*z - w*x)],
                     [2 * (x*z - w*y), 2 * (y*z + w*x), w*w - x*x - y*y + z*z]])


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_kabsch_recovers_known_transforms_and_agrees_with_horn(seed: int) -> None:
    rng = np.random.default_rng(seed)
    R, t = random_rotation(rng), rng.uniform(-500, 500, 3)
    src = np.c_[rng.uniform(0, 550, (4, 2)), np.zeros(4)]  # coplanar, like the marker centres
    R_fit, t_fit = kabsch(src, src @ R.T + t)
    np.testing.assert_allclose(R_fit, R, atol=1e-10)
    np.testing.assert_allclose(t_fit, t, atol=1e-8)
    assert np.linalg.det(R_fit) == pytest.approx(1.0)
    noisy = src @ R.T + t + rng.normal(0, 0.3, (4, 3))
    assert rotation_angle_deg(kabsch(src, noisy)[0].T @ horn(src, noisy)) < 1e-6


def test_rigid_fit_names_the_bad_point() -> None:
    rng = np.random.default_rng(6)
    R, t = random_rotation(rng), np.array([300.0, -100.0, 20.0])
    src = np.array([[0, 0, 0], [550, 0, 0], [0, 550, 0], [550, 550, 0]], float)
    dst = src @ R.T + t
    dst[1] += (5.0, 0.0, -3.0)
    fit = rigid_fit(src, dst)
    assert int(np.argmax(fit.loo_errors)) == 1 and fit.loo_errors[1] == pytest.approx(np.hypot(5, 3), abs=1e-6)


def test_rotation_angle_and_top_down_grasp() -> None:
    assert rotation_angle_deg(cv2.Rodrigues(np.array([0.0, 0.3, 0.4]))[0]) == pytest.approx(np.degrees(0.5))
    assert rotation_angle_deg(np.eye(3)) == 0.0
    for yaw in (0.0, 0.7, -2.0):
        R = cv2.Rodrigues(grasp_rotvec(yaw))[0]
        np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # the tool z points down
        np.testing.assert_allclose(R[:, 0], [np.cos(yaw), np.sin(yaw), 0], atol=1e-12)  # tool x along the yaw
    np.testing.assert_allclose(grasp_rotvec(0.0), [np.pi, 0, 0], atol=1e-12)


def test_a_technician_who_says_no_cancels_the_step_and_it_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("builtins.input", lambda _prompt: "n")
    report = StepReport("table")
    assert not Prompter(assume_yes=False).begin(report, "Clear the board.", "Ready?")
    assert not report.ok
    report = StepReport("table")
    assert Prompter(assume_yes=True).begin(report, "Clear the board.", "Ready?") and report.ok
