"""The objects a labeller saves for one frame: the page's boxes checked, posed by the daemon's metric pose, and
turned into FORMATS.md §2 objects.

Pure functions: :func:`parse_objects` refuses what cannot be saved (naming the object and the problem) before
anything is written; :func:`box_poses` measures each box in the frame's depth as :class:`daemon.perception.Perception`
does for its detections, so that a label's ``position_mm`` is what the daemon would publish for that box.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from daemon.markers import RoiView
from daemon.perception import Perception
from daemon.pose import Pose
from daemon.recording import GroundTruthObject

MAX_OBJECTS = 1000
"""Boxes one save may carry: more is a broken client, not a bin."""


class SaveError(ValueError):
    """A save the labeller refuses; the message names the object and the problem (HTTP 400)."""


@dataclass(frozen=True)
class LabelledBox:
    """One box as the page saves it, checked: ``rbox`` normalised (length >= width, angle in [0, 180))."""

    rbox: tuple[float, float, float, float, float]
    class_name: str
    difficult: bool = False
    visible_fraction: float = 1.0


def parse_objects(payload: Any, classes: Sequence[str], roi_size_px: int) -> list[LabelledBox]:
    """The boxes of a save body ``{"objects": [{"rbox": [cx, cy, l, w, a], "class": …, "difficult": …,
    "visible_fraction": …}, …]}``; raises :class:`SaveError` for a box outside the ROI, an unknown class, a number
    that is not finite, a side <= 0, or anything else malformed."""
    if not isinstance(payload, dict) or not isinstance(payload.get("objects"), list):
        raise SaveError('expected a JSON object {"objects": [...]}')
    objects = payload["objects"]
    if len(objects) > MAX_OBJECTS:
        raise SaveError(f"objects: {len(objects)} boxes, at most {MAX_OBJECTS} in one frame")
    return [_parse_box(o, f"objects[{i}]", classes, roi_size_px) for i, o in enumerate(objects)]


def _parse_box(obj: Any, where: str, classes: Sequence[str], size: int) -> LabelledBox:
    """One object of a save, checked (:func:`parse_objects`)."""
    if not isinstance(obj, dict):
        raise SaveError(f"{where}: expected an object with an rbox and a class")
    rbox = obj.get("rbox")
    if not isinstance(rbox, list) or len(rbox) != 5 or not all(_is_number(v) for v in rbox):
        raise SaveError(f"{where}.rbox: expected 5 numbers [cx, cy, length, width, angle_deg], got {rbox!r}")
    if not all(math.isfinite(v) for v in rbox):
        raise SaveError(f"{where}.rbox: expected finite numbers, got {rbox!r}")
    cx, cy, length, width, angle = (float(v) for v in rbox)
    if not (length > 0 and width > 0):
        raise SaveError(f"{where}.rbox: length and width must be > 0, got {length:g} x {width:g}")
    if width > length:  # the page keeps length >= width; a box given the other way is its own box turned 90°
        length, width, angle = width, length, angle + 90.0
    angle %= 180.0
    if not _inside_roi((cx, cy, length, width, angle), size):
        raise SaveError(f"{where}.rbox: the box [{cx:.1f}, {cy:.1f}, {length:.1f}, {width:.1f}, {angle:.1f}] "
                        f"reaches outside the {size} x {size} px ROI")
    name = obj.get("class")
    if name not in classes:
        raise SaveError(f"{where}.class: unknown class {name!r}; the model's classes are {', '.join(classes)}")
    difficult = obj.get("difficult", False)
    if not isinstance(difficult, bool):
        raise SaveError(f"{where}.difficult: expected true or false, got {difficult!r}")
    visible = obj.get("visible_fraction", 1.0)
    if not _is_number(visible) or not 0.0 <= visible <= 1.0:
        raise SaveError(f"{where}.visible_fraction: expected a number in [0, 1], got {visible!r}")
    return LabelledBox((cx, cy, length, width, angle), str(name), difficult, float(visible))


def _is_number(value: Any) -> bool:
    """A JSON number (not a boolean, which Python counts as an int)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def _inside_roi(rbox: tuple[float, float, float, float, float], size: int) -> bool:
    """Whether all four corners lie in the ROI image, whose pixel centres run 0 .. size − 1 (FORMATS.md §1)."""
    cx, cy, length, width, angle = rbox
    a = math.radians(angle)
    half_x = abs(length / 2 * math.cos(a)) + abs(width / 2 * math.sin(a))
    half_y = abs(length / 2 * math.sin(a)) + abs(width / 2 * math.cos(a))
    low, high = -0.5 - 1e-6, size - 0.5 + 1e-6
    return low <= cx - half_x and cx + half_x <= high and low <= cy - half_y and cy + half_y <= high


def box_poses(boxes: Sequence[LabelledBox], classes: Sequence[str], perception: Perception, view: RoiView,
              depth: np.ndarray, K: np.ndarray) -> list[Pose]:
    """Each box's metric pose on the frame's depth, with the pose settings and per-class tuning and sizes
    ``perception`` runs (every box may cover the others, as a sure detection does), at its class's grasp point."""
    if not boxes:
        return []
    ids = [classes.index(b.class_name) + 1 for b in boxes]
    poses = perception.metric_poses(np.array([b.rbox for b in boxes], np.float64), ids, view, depth, K)
    return perception.grasped(poses, ids)


def labelled_objects(boxes: Sequence[LabelledBox], poses: Sequence[Pose]) -> list[GroundTruthObject]:
    """The FORMATS.md §2 objects of a frame: each box with its pose's pick point and yaw."""
    return [GroundTruthObject(b.rbox, p.position_mm, p.yaw_deg, b.visible_fraction, b.class_name,
                              marked_difficult=b.difficult) for b, p in zip(boxes, poses, strict=True)]
