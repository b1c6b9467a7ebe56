"""Annotated pictures for people: rotated boxes with labels on an ROI or camera image (status page, eval, README)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from daemon.geometry.rbox import rbox_to_corners

GREEN = (60, 200, 60)
RED = (40, 40, 230)
YELLOW = (0, 215, 255)
WHITE = (255, 255, 255)


def draw_rboxes(image: np.ndarray, boxes: np.ndarray, *, color: tuple[int, int, int] = GREEN,
                labels: Sequence[str] | None = None, scale: float = 1.0, thickness: int = 1) -> np.ndarray:
    """A copy of ``image`` (upscaled by ``scale``) with each rotated box outlined, its long axis marked, labelled."""
    out = image if scale == 1.0 else cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    out = out.copy() if out is image else out
    if out.ndim == 2:
        out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    if not len(boxes):
        return out
    corners = rbox_to_corners(scale_rboxes(boxes, scale))
    for k, quad in enumerate(corners):
        pts = np.rint(quad * 16).astype(np.int32)
        cv2.polylines(out, [pts], True, color, thickness, cv2.LINE_AA, shift=4)
        end = np.rint((quad[1] + quad[2]) / 2 * 16).astype(np.int32)
        centre = np.rint(quad.mean(axis=0) * 16).astype(np.int32)
        cv2.line(out, tuple(centre), tuple(end), color, thickness, cv2.LINE_AA, shift=4)
        if labels is not None:
            x, y = np.rint(quad.min(axis=0)).astype(int)
            put_label(out, labels[k], (int(x), max(int(y) - 3, 10)), color)
    return out


def scale_rboxes(boxes: np.ndarray, scale: float) -> np.ndarray:
    """Boxes in the pixels of the image resized by ``scale`` (pixel centres: x' = s·x + (s − 1)/2)."""
    out = np.array(boxes, dtype=np.float64).reshape(-1, 5)
    out[:, :4] *= scale
    out[:, :2] += (scale - 1) / 2
    return out


def put_label(image: np.ndarray, text: str, origin: tuple[int, int], color: tuple[int, int, int] = WHITE,
              size: float = 0.4) -> None:
    """Text on a dark box, readable on any background and crisp at small sizes (drawn in place)."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, size, 1)
    x, y = origin
    cv2.rectangle(image, (x - 2, y - h - 2), (x + w + 1, y + base), (0, 0, 0), cv2.FILLED)
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, size, color, 1, cv2.LINE_AA)


def draw_markers(image: np.ndarray, corners: dict[int, np.ndarray], predicted: dict[int, np.ndarray] | None = None
                 ) -> np.ndarray:
    """A copy of the camera image with detected markers outlined (green) and predicted-only centres (yellow)."""
    out = image.copy()
    for mid, quad in corners.items():
        cv2.polylines(out, [np.rint(quad * 16).astype(np.int32)], True, GREEN, 1, cv2.LINE_AA, shift=4)
        put_label(out, f"ID{mid}", tuple(np.rint(quad[0] + (-4, -6)).astype(int)), GREEN)
    for mid, centre in (predicted or {}).items():
        if mid not in corners:
            c = tuple(np.rint(centre).astype(int))
            cv2.drawMarker(out, c, YELLOW, cv2.MARKER_CROSS, 14, 2, cv2.LINE_AA)
            put_label(out, f"ID{mid}?", (c[0] + 6, c[1] - 6), YELLOW)
    return out
