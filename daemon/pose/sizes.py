"""Each class's part sizes for the pose and the pick: length, thickness, resting top height, grasp offset and
grasp depth.

``[pose]`` (and ``[picking.gripper] grasp_depth_mm``) give one set for every class; ``[pose.classes.<class>]``
and the model card's ``parts`` give a class its own, key by key: a key the configuration's table sets wins, else
the card's, else ``[pose]``'s. A grasp depth none of them sets is half the class's own thickness.
:func:`class_sizes` says which sizes a detection's class gets, :func:`grasp_point` moves a pose to the grasp.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace

from daemon.constraints import FieldError, NonNegative
from daemon.pose import Pose


@dataclass(frozen=True)
class PartSizes:
    """One class's sizes as a table gives them (``[pose.classes.<class>]``, a card's ``parts.<class>``): the
    keys of ``[pose]`` and the grasp's, each optional (None: the next source's)."""

    part_length_mm: NonNegative | None = None
    """The part's whole length (cap included); 0 takes each detected box's length."""
    part_thickness_mm: NonNegative | None = None
    """The part's own height when lying (a cylinder: its diameter)."""
    part_top_height_mm: NonNegative | None = None
    """The height of its top above the table lying on the bin floor, where the depth over it is missing."""
    grasp_offset_mm: float | None = None
    """Where the gripper takes it: this far along the axis from the part's middle (FORMATS.md §5
    ``part.grasp.offset_mm``), toward the end ``yaw_deg`` points at."""
    grasp_depth_mm: NonNegative | None = None
    """How far below the part's top the gripper's fingertips go, at most its thickness (deeper, they would stand
    on what the part lies on); half of it grips a lying part at its widest."""

    def __post_init__(self) -> None:
        """A table that gives both refuses fingertips below the part's bottom."""
        if problem := grasp_depth_problem(self.grasp_depth_mm, self.part_thickness_mm):
            raise FieldError("grasp_depth_mm", problem)


def grasp_depth_problem(depth_mm: float | None, thickness_mm: float | None) -> str | None:
    """What is wrong with a grasp depth for a part this thick (None: nothing, or either unknown): the fingertips
    may go down to the part's bottom, not below it."""
    if depth_mm is None or thickness_mm is None or depth_mm <= thickness_mm:
        return None
    return (f"{depth_mm:g} mm is deeper than the part's thickness (part_thickness_mm {thickness_mm:g}): the "
            "fingertips would go below the part, onto what it lies on")


@dataclass(frozen=True)
class ClassSizes:
    """The sizes one class's poses are measured with, and its grasp (every key resolved but the grasp depth, which
    may be left to the thickness: :attr:`fingertip_depth_mm`)."""

    part_length_mm: float
    part_thickness_mm: float
    part_top_height_mm: float
    grasp_offset_mm: float = 0.0
    grasp_depth_mm: float | None = None
    """The grasp depth a table or ``[picking.gripper]`` gives; None: half the part's thickness."""

    @property
    def fingertip_depth_mm(self) -> float:
        """How far below the part's top the fingertips go: ``grasp_depth_mm``, else half the thickness."""
        return self.part_thickness_mm / 2 if self.grasp_depth_mm is None else self.grasp_depth_mm


def class_sizes(classes: Sequence[str], card: Mapping[str, PartSizes], config: Mapping[str, PartSizes],
                base: ClassSizes) -> dict[int, ClassSizes]:
    """Each class id's sizes (ids from 1, as detections number ``classes``): per key, the configuration's table
    for the class, else the card's, else ``base`` (``[pose]``'s numbers and ``[picking.gripper]``'s grasp depth,
    None where it leaves that out: then each class's :attr:`~ClassSizes.fingertip_depth_mm` is half its own
    thickness)."""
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
