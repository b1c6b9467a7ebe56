"""Caliper angle refinement (daemon/detect/refine.py) on drawn pens: it snaps to the long edges from up to 15° off,
keeps the network's angle where there are none, and ignores a neighbour lying across the pen."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from daemon.detect.refine import refine_angles
from daemon.geometry.rbox import rbox_to_corners


def _draw(img: np.ndarray, pen: np.ndarray, grey: int) -> None:
    cv2.fillConvexPoly(img, np.rint(rbox_to_corners(pen) * 16).astype(np.int32), (grey, grey, grey), cv2.LINE_AA, 4)


def _angle_error(a: float, b: float) -> float:
    d = abs(a - b) % 180
    return min(d, 180 - d)


@pytest.mark.parametrize("true_angle", [0.0, 33.0, 90.0, 151.0])
@pytest.mark.parametrize("guess_off", [-3.0, 4.0, -13.0, 15.0])
def test_angle_snaps_to_the_long_edges(true_angle: float, guess_off: float) -> None:
    img = np.full((300, 300, 3), 40, np.uint8)
    pen = np.array([150.0, 150.0, 76.0, 18.0, true_angle])
    _draw(img, pen, 230)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    guess = pen.copy()
    guess[4] = (true_angle + guess_off) % 180
    refined = refine_angles(img, guess[None])[0]
    assert _angle_error(refined[4], true_angle) < 0.3 and np.array_equal(refined[:4], pen[:4])


def test_without_edges_the_network_angle_stays() -> None:
    guess = np.array([[150.0, 150.0, 76.0, 18.0, 37.0], [20.0, 290.0, 76.0, 18.0, 120.0]])
    assert np.array_equal(refine_angles(np.zeros((300, 300, 3), np.uint8), guess), guess)
    assert refine_angles(np.zeros((300, 300, 3), np.uint8), np.zeros((0, 5))).shape == (0, 5)


def test_a_pen_lying_across_does_not_pull_the_angle() -> None:
    # the lower pen at 30°, a pen of the same colour across its one half at 42°: the structure of the image
    # in the lower pen's box is half the other pen's edges
    img = np.full((300, 300, 3), 60, np.uint8)
    lower = np.array([150.0, 150.0, 80.0, 18.0, 30.0])
    across = np.array([150.0 + 22 * np.cos(np.deg2rad(30)), 150.0 - 22 * np.sin(np.deg2rad(30)), 80.0, 18.0, 42.0])
    _draw(img, lower, 200)
    _draw(img, across, 200)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    guess = lower.copy()
    guess[4] = 33.0
    assert _angle_error(refine_angles(img, guess[None])[0, 4], 30.0) < 0.5
