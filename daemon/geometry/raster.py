"""Pixels of convex image quadrilaterals with sub-pixel corners: the image window a quad covers, drawing it into
a mask over that window, and the pixels a mask holds. Shared by the depth patches of the pose and the
gripper-clearance test of picking."""

from __future__ import annotations

import cv2
import numpy as np

SUBPIXEL_SHIFT = 4
"""Fractional bits of the corners handed to OpenCV's rasteriser (1/16 px)."""


def quad_window(quad_px: np.ndarray, shape: tuple[int, ...]) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) of the pixels under the quad's bounding box, clipped to an image of ``shape`` (h, w, …);
    None when the quad lies off the image."""
    h, w = shape[:2]
    x0, y0 = np.maximum(np.floor(quad_px.min(axis=0)).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(quad_px.max(axis=0)).astype(int) + 1, (w, h))
    return (int(x0), int(y0), int(x1), int(y1)) if x0 < x1 and y0 < y1 else None


def fill_quad(mask: np.ndarray, quad_px: np.ndarray, origin: tuple[int, int], value: int = 1) -> None:
    """Draw the quad with ``value`` into ``mask``, whose pixel (0, 0) is image pixel ``origin``."""
    corners = np.rint((quad_px - origin) * (1 << SUBPIXEL_SHIFT)).astype(np.int32)
    cv2.fillConvexPoly(mask, corners, value, cv2.LINE_8, shift=SUBPIXEL_SHIFT)


def quad_mask(quad_px: np.ndarray, window: tuple[int, int, int, int]) -> np.ndarray:
    """Boolean mask over ``window`` = (x0, y0, x1, y1) of the quad."""
    x0, y0, x1, y1 = window
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    fill_quad(mask, quad_px, (x0, y0))
    return mask > 0


def mask_pixels(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Columns and rows (within the mask) of its non-zero pixels, in row order: ``cv2.findNonZero``, several times
    faster than ``np.nonzero`` on these small masks."""
    found = cv2.findNonZero(mask)
    if found is None:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    found = found.reshape(-1, 2)
    return found[:, 0], found[:, 1]


def quad_pixels(quad_px: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Columns and rows (image pixels) of the pixels the quad covers in an image of ``shape``, in row order."""
    window = quad_window(quad_px, shape)
    if window is None:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    x0, y0, x1, y1 = window
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    fill_quad(mask, quad_px, (x0, y0))
    xs, ys = mask_pixels(mask)
    return xs + x0, ys + y0
