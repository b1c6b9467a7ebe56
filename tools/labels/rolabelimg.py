"""roLabelImg XML → FORMATS.md rboxes: ``robndbox`` objects (radians, clockwise on screen) and plain ``bndbox``.

roLabelImg stores ``cx, cy, w, h`` in pixels and ``angle`` θ in radians, in [0, π) (some forks write
[0, 2π)), turning *clockwise* on screen: the w side runs along (cos θ, sin θ) in pixel coordinates (y down),
so its counter-clockwise angle is −θ, and the h side, along (−sin θ, cos θ), is at 90° − θ. w need not be the
long side: :func:`robndbox_to_rbox` writes ``[cx, cy, w, h, −θ°]`` and lets ``normalize_rbox`` swap the sides
when h > w, which turns the angle by 90° to exactly 90° − θ° (mod 180). A ``bndbox`` (xmin, ymin, xmax,
ymax) becomes an axis-aligned box, at 0° (90° when taller than wide). An object's box element decides its
kind (``robndbox`` first); its ``<type>`` element is not needed.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from daemon.geometry.rbox import normalize_rbox
from tools.labels.annotation import Annotation, LabelError

_ROBNDBOX = ("cx", "cy", "w", "h", "angle")
_BNDBOX = ("xmin", "ymin", "xmax", "ymax")


def robndbox_to_rbox(params: ArrayLike) -> np.ndarray:
    """``(..., 5)`` roLabelImg ``[cx, cy, w, h, angle_rad]`` → normalised rboxes ``(..., 5)``."""
    p = np.array(params, dtype=np.float64)
    p[..., 4] = -np.rad2deg(p[..., 4])
    return normalize_rbox(p)


def bndbox_to_rbox(params: ArrayLike) -> np.ndarray:
    """``(..., 4)`` ``[xmin, ymin, xmax, ymax]`` → normalised axis-aligned rboxes ``(..., 5)``."""
    x0, y0, x1, y1 = np.moveaxis(np.asarray(params, dtype=np.float64), -1, 0)
    return normalize_rbox(np.stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0, np.zeros_like(x0)], axis=-1))


def read_rolabelimg(path: str | Path) -> Annotation:
    """Parse one roLabelImg XML file; any malformed object is a :class:`LabelError` naming the file and object."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise LabelError(path, f"not valid XML ({e})", e.position[0]) from None
    except OSError as e:
        raise LabelError(path, f"cannot read ({e})") from None
    if root.tag != "annotation":
        raise LabelError(path, f"expected an <annotation> root element, got <{root.tag}>")
    boxes, names, difficult = [], [], []
    for i, obj in enumerate(root.findall("object")):
        name = (obj.findtext("name") or "").strip()
        where = f"object {i} ({name!r})" if name else f"object {i}"
        if not name:
            raise LabelError(path, f"{where}: <name> missing or empty")
        if (rb := obj.find("robndbox")) is not None:
            box = robndbox_to_rbox(_numbers(rb, _ROBNDBOX, path, f"{where}: robndbox"))
        elif (bb := obj.find("bndbox")) is not None:
            box = bndbox_to_rbox(_numbers(bb, _BNDBOX, path, f"{where}: bndbox"))
        else:
            raise LabelError(path, f"{where}: neither <robndbox> nor <bndbox>")
        if not box[3] > 0:
            raise LabelError(path, f"{where}: box has zero or negative size")
        flag = (obj.findtext("difficult") or "0").strip()
        if flag not in ("0", "1"):
            raise LabelError(path, f"{where}: <difficult> must be 0 or 1, got {flag!r}")
        boxes.append(box)
        names.append(name)
        difficult.append(flag == "1")
    filename = (root.findtext("filename") or "").strip() or None
    return Annotation(path, np.array(boxes, dtype=np.float64).reshape(-1, 5), names,
                      np.array(difficult, dtype=bool), filename)


def _numbers(element: ET.Element, keys: tuple[str, ...], path: Path, where: str) -> np.ndarray:
    values = []
    for key in keys:
        text = element.findtext(key)
        try:
            value = float(text) if text is not None else None
        except ValueError:
            value = None
        if value is None or not np.isfinite(value):
            raise LabelError(path, f"{where}.{key}: expected a number, got {text!r}")
        values.append(value)
    return np.array(values)
