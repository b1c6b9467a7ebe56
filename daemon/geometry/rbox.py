"""Rotated boxes ``[cx, cy, length, width, angle_deg]`` (FORMATS.md §1): normalisation and corner points.

Convention: image pixels (x right, y down); ``length >= width``; ``angle_deg`` is the direction of the long
axis measured counter-clockwise *on screen* from +x, so the long-axis unit vector in pixel coordinates is
``(cos a, -sin a)``; angles are normalised to [0, 180) because the objects have no head or tail.
Every function takes one box ``(5,)`` or any stack ``(..., 5)`` and keeps the leading shape.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def _as_boxes(boxes: ArrayLike) -> np.ndarray:
    b = np.array(boxes, dtype=np.float64)  # always a copy: callers' arrays are never modified
    if b.ndim == 0 or b.shape[-1] != 5:
        raise ValueError(f"rotated boxes must have shape (5,) or (..., 5), got {b.shape}")
    return b


def axis_angle_deg(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Angle between two head/tail-free axes at angles ``a`` and ``b`` (degrees), in [0, 90]: a 180° flip is none."""
    d = np.mod(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)), 180.0)
    return np.minimum(d, 180.0 - d)


def normalize_rbox(boxes: ArrayLike) -> np.ndarray:
    """Boxes with ``length >= width`` (swapping the sides turns the axis by 90°) and angles wrapped to [0, 180)."""
    b = _as_boxes(boxes)
    swap = b[..., 3] > b[..., 2]
    length = np.where(swap, b[..., 3], b[..., 2])
    width = np.where(swap, b[..., 2], b[..., 3])
    angle = np.mod(b[..., 4] + 90.0 * swap, 180.0)
    b[..., 2], b[..., 3] = length, width
    b[..., 4] = np.where(angle >= 180.0, 0.0, angle)  # np.mod(-1e-17, 180) rounds to 180.0
    return b


def rbox_to_corners(boxes: ArrayLike) -> np.ndarray:
    """Corner points ``(..., 4, 2)`` in pixels, clockwise on screen (positive shoelace area with y down).

    With ``u = (cos a, -sin a)`` the long axis and ``v = (sin a, cos a)`` the short axis (``u`` turned 90°
    clockwise on screen) the corners are ``c - l·u - w·v``, ``c + l·u - w·v``, ``c + l·u + w·v``,
    ``c - l·u + w·v`` with ``l``, ``w`` the half sides: for angle 0 that is top-left, top-right, bottom-right,
    bottom-left, the order of ArUco and DOTA corners. Works on unnormalised boxes too.
    """
    b = _as_boxes(boxes)
    a = np.deg2rad(b[..., 4])
    cos, sin = np.cos(a), np.sin(a)
    u = np.stack([cos, -sin], axis=-1) * (b[..., 2:3] / 2.0)
    v = np.stack([sin, cos], axis=-1) * (b[..., 3:4] / 2.0)
    c = b[..., 0:2]
    return np.stack([c - u - v, c + u - v, c + u + v, c - u + v], axis=-2)
