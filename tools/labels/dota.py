"""DOTA text labels → FORMATS.md rboxes: one ``x1 y1 x2 y2 x3 y3 x4 y4 class difficult`` object per line.

The header lines of DOTA v1.0 (``imagesource:…``, ``gsd:…``) and blank lines are skipped; a missing difficult
column counts as 0. Class names are single words (``large-vehicle``). Each quadrilateral becomes a rotated
box by :func:`quad_to_rbox`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from daemon.geometry.rbox import normalize_rbox
from tools.labels.annotation import Annotation, LabelError

_HEADERS = ("imagesource:", "gsd:")


def quad_to_rbox(quads: ArrayLike) -> np.ndarray:
    """``(..., 4, 2)`` quadrilaterals → normalised rboxes ``(..., 5)``; vertex order either way round, any start.

    Opposite edges are averaged, one of each pair reversed so that both run the same way: sides
    ``a = (e0 − e2) / 2`` and ``b = (e1 − e3) / 2`` with ``e_i = p_(i+1) − p_i``. The longer side gives the
    direction and the length; the width is the other side's extent perpendicular to it (``|a × b| / |long|``),
    so length × width is the area of the averaged parallelogram; the centre is the mean of the vertices.
    Exact for rectangles; for the slightly skewed quads of hand labels it averages both edges of a pair
    instead of enclosing them (``cv2.minAreaRect`` would return a box larger than the object).
    """
    q = np.asarray(quads, dtype=np.float64)
    if q.shape[-2:] != (4, 2):
        raise ValueError(f"quadrilaterals must have shape (..., 4, 2), got {q.shape}")
    e = np.roll(q, -1, axis=-2) - q
    a = (e[..., 0, :] - e[..., 2, :]) / 2.0
    b = (e[..., 1, :] - e[..., 3, :]) / 2.0
    a_longer = (np.linalg.norm(a, axis=-1) >= np.linalg.norm(b, axis=-1))[..., None]
    long_side, short_side = np.where(a_longer, a, b), np.where(a_longer, b, a)
    length = np.linalg.norm(long_side, axis=-1)
    cross = np.abs(long_side[..., 0] * short_side[..., 1] - long_side[..., 1] * short_side[..., 0])
    width = np.divide(cross, length, out=np.zeros_like(length), where=length > 0)
    angle = np.rad2deg(np.arctan2(-long_side[..., 1], long_side[..., 0]))  # y down: CCW on screen is −y
    centre = q.mean(axis=-2)
    return normalize_rbox(np.concatenate([centre, np.stack([length, width, angle], axis=-1)], axis=-1))


def read_dota(path: str | Path) -> Annotation:
    """Parse one DOTA label file; a malformed line is a :class:`LabelError` naming the file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise LabelError(path, f"cannot read ({e})") from None
    quads, names, difficult, lines = [], [], [], []
    for n, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].lower().startswith(_HEADERS):
            continue
        if len(parts) not in (9, 10):
            raise LabelError(path, f"expected 'x1 y1 x2 y2 x3 y3 x4 y4 class difficult', got {len(parts)} values", n)
        try:
            coords = [float(v) for v in parts[:8]]
        except ValueError:
            raise LabelError(path, f"vertex coordinates must be numbers, got {' '.join(parts[:8])!r}", n) from None
        if not np.all(np.isfinite(coords)):
            raise LabelError(path, "vertex coordinates must be finite", n)
        flag = parts[9] if len(parts) == 10 else "0"
        if flag not in ("0", "1"):
            raise LabelError(path, f"difficult must be 0 or 1, got {flag!r}", n)
        quads.append(np.reshape(coords, (4, 2)))
        names.append(parts[8])
        difficult.append(flag == "1")
        lines.append(n)
    boxes = quad_to_rbox(np.array(quads, dtype=np.float64).reshape(-1, 4, 2))
    degenerate = np.flatnonzero(~(boxes[:, 3] > 0))
    if degenerate.size:
        raise LabelError(path, "degenerate quadrilateral (zero area)", lines[degenerate[0]])
    return Annotation(path, boxes, names, np.array(difficult, dtype=bool))
