"""Each class's part sizes for the pose and the pick: length, thickness, resting top height and grasp offset.

``[pose]`` gives one set for every class; ``[pose.classes.<class>]`` and the model card's ``parts`` give a
class its own, key by key: a key the configuration's table sets wins, else the card's, else ``[pose]``'s.
:func:`class_sizes` says which sizes a detection's class gets, :func:`grasp_point` moves a pose to the grasp.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace

from daemon.constraints import NonNegative
from daemon.pose import Pose


@dataclass(frozen=True)
class PartSizes:
    """One class's sizes as a table gives them (``[pose.classes.<class>]``, a card's ``parts.<class>``): the
    keys of ``[pose]``, each optional (None: the next source's)."""

    part_length_mm: NonNegative | None = None
    """The part's whole length (cap included); 0 takes each detected box's length."""
    part_thickness_mm: NonNegative | None = None
    """The part's own height when lying (a cylinder: its diameter)."""
    part_top_height_mm: NonNegative | None = None
    """The height of its top above the table lying on the bin floor, where the depth over it is missing."""
    grasp_offset_mm: float | None = None
    """Where the gripper takes it: this far along the axis from the part's middle (FORMATS.md §5
    ``part.grasp.offset_mm``), toward the end ``yaw_deg`` points at."""


@dataclass(frozen=True)
class ClassSizes:
    """The sizes one class's poses are measured with (every key resolved)."""

    part_length_mm: float
    part_thickness_mm: float
    part_top_height_mm: float
    grasp_offset_mm: float = 0.0


def class_sizes(classes: Sequence[str], card: Mapping[str, PartSizes], config: Mapping[str, PartSizes],
                base: ClassSizes) -> dict[int, ClassSizes]:
    """Each class id's sizes (ids from 1, as detections number ``classes``): per key, the configuration's table
    for the class, else the card's, else ``base`` (``[pose]``'s numbers)."""
    def resolved(name: str) -> ClassSizes:
        tables = [t for t in (config.get(name), card.get(name)) if t is not None]
        chosen = {f.name: next((v for t in tables if (v := getattr(t, f.name)) is not None), getattr(base, f.name))
                  for f in fields(ClassSizes)}
        return ClassSizes(**chosen)
    return {k: resolved(name) for k, name in enumerate(classes, start=1)}


def grasp_point(pose: Pose, offset_mm: float) -> Pose:
    """``pose`` moved ``offset_mm`` along the part's axis, toward the end its ``yaw_deg`` points at, up or down
    its tilt: the part's top at the grasp point instead of at its middle."""
    if not offset_mm:
        return pose
    yaw, tilt = math.radians(pose.yaw_deg), math.radians(pose.tilt_deg)
    x, y, h = pose.position_mm
    along = offset_mm * math.cos(tilt)
    return replace(pose, position_mm=(x + along * math.cos(yaw), y + along * math.sin(yaw),
                                      h + offset_mm * math.sin(tilt)))
