"""Line plots as PNG with OpenCV only (the runtime has no matplotlib): PR curves, learning curves."""

from __future__ import annotations

import os
from collections.abc import Mapping

import cv2
import numpy as np

from daemon.atomic import write_png_atomic

SIZE = (800, 600)
_MARGIN = {"left": 80, "right": 30, "top": 50, "bottom": 70}
COLOURS = ((200, 90, 0), (0, 150, 0), (0, 0, 210), (160, 0, 160), (0, 140, 200), (90, 90, 90))
"""BGR line colours, cycled."""
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SUBPIXEL_BITS = 4

Series = tuple[np.ndarray, np.ndarray]


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.5, colour: tuple[int, ...] = (0, 0, 0),
          centred: bool = False) -> None:
    """Draw anti-aliased text with its baseline at ``org`` (horizontally centred on it if asked)."""
    if centred:
        (tw, _), _ = cv2.getTextSize(text, _FONT, scale, 1)
        org = (org[0] - tw // 2, org[1])
    cv2.putText(img, text, org, _FONT, scale, colour, 1, cv2.LINE_AA)


def _nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """About ``n`` round tick values covering [lo, hi]."""
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** np.floor(np.log10(raw)) if raw > 0 else 1.0
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=mag)
    return np.arange(np.ceil(lo / step) * step, hi + step * 1e-6, step)


def _tick(v: float) -> str:
    """A tick's label: short, and never "-0" for a value that is zero but for rounding."""
    return f"{round(float(v), 9) + 0.0:g}"


class _Frame:
    """Maps data coordinates into the plot area."""

    def __init__(self, xlim: tuple[float, float], ylim: tuple[float, float]) -> None:
        self.xlim, self.ylim = xlim, ylim
        self.left, self.top = _MARGIN["left"], _MARGIN["top"]
        self.right, self.bottom = SIZE[0] - _MARGIN["right"], SIZE[1] - _MARGIN["bottom"]

    def xy(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        fx = (np.asarray(x, float) - self.xlim[0]) / (self.xlim[1] - self.xlim[0] or 1.0)
        fy = (np.asarray(y, float) - self.ylim[0]) / (self.ylim[1] - self.ylim[0] or 1.0)
        return np.stack([self.left + fx * (self.right - self.left), self.bottom - fy * (self.bottom - self.top)],
                        axis=-1)


def _axes(img: np.ndarray, f: _Frame, title: str, xlabel: str, ylabel: str) -> None:
    """Frame, grid, ticks with labels, axis names and title."""
    for v in _nice_ticks(*f.xlim):
        x = round(float(f.xy(v, f.ylim[0])[0]))
        cv2.line(img, (x, f.top), (x, f.bottom), (225, 225, 225), 1)
        cv2.line(img, (x, f.bottom), (x, f.bottom + 6), (0, 0, 0), 1)
        _text(img, _tick(v), (x, f.bottom + 24), centred=True)
    for v in _nice_ticks(*f.ylim):
        y = round(float(f.xy(f.xlim[0], v)[1]))
        cv2.line(img, (f.left, y), (f.right, y), (225, 225, 225), 1)
        cv2.line(img, (f.left - 6, y), (f.left, y), (0, 0, 0), 1)
        (tw, _), _ = cv2.getTextSize(_tick(v), _FONT, 0.5, 1)
        _text(img, _tick(v), (f.left - 10 - tw, y + 5))  # right-aligned, clear of the axis name
    cv2.rectangle(img, (f.left, f.top), (f.right, f.bottom), (0, 0, 0), 1)
    _text(img, xlabel, ((f.left + f.right) // 2, SIZE[1] - 20), 0.6, centred=True)
    label = np.full((30, 200, 3), 255, np.uint8)
    _text(label, ylabel, (100, 21), 0.6, centred=True)
    label = cv2.rotate(label, cv2.ROTATE_90_COUNTERCLOCKWISE)
    y0 = max(0, (f.top + f.bottom - label.shape[0]) // 2)
    img[y0:y0 + label.shape[0], 2:2 + label.shape[1]] = label[: SIZE[1] - y0]
    _text(img, title, (SIZE[0] // 2, 32), 0.7, centred=True)


def line_plot(series: Mapping[str, Series], out_png: str | os.PathLike[str], *, title: str, xlabel: str,
              ylabel: str, xlim: tuple[float, float] | None = None, ylim: tuple[float, float] | None = None,
              legend: str = "lower left") -> None:
    """Labelled lines into an 800×600 PNG, written atomically; a dot marks each line's last point."""
    xs = np.concatenate([np.asarray(x, float) for x, _ in series.values()] or [np.zeros(1)])
    ys = np.concatenate([np.asarray(y, float) for _, y in series.values()] or [np.zeros(1)])
    xlim = xlim or (float(xs.min()), float(xs.max()) if xs.max() > xs.min() else float(xs.min()) + 1.0)
    if ylim is None:
        lo, hi = float(ys.min()), float(ys.max())
        pad = 0.05 * (hi - lo or 1.0)
        ylim = (min(0.0, lo - pad), hi + pad)
    f = _Frame(xlim, ylim)
    img = np.full((SIZE[1], SIZE[0], 3), 255, np.uint8)
    _axes(img, f, title, xlabel, ylabel)
    n = len(series)
    lx = f.left + 15 if "left" in legend else f.right - 330
    ly = f.bottom - 15 - 22 * (n - 1) if "lower" in legend else f.top + 25
    for k, (label, (x, y)) in enumerate(series.items()):
        colour = COLOURS[k % len(COLOURS)]
        pts = np.round(f.xy(x, y) * (1 << _SUBPIXEL_BITS)).astype(np.int32).reshape(-1, 2)
        if len(pts):
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA, _SUBPIXEL_BITS)
            cv2.circle(img, pts[-1], 4 << _SUBPIXEL_BITS, colour, -1, cv2.LINE_AA, _SUBPIXEL_BITS)
        yy = ly + 22 * k
        cv2.line(img, (lx, yy - 5), (lx + 30, yy - 5), colour, 2, cv2.LINE_AA)
        _text(img, label, (lx + 38, yy))
    write_png_atomic(out_png, img)
