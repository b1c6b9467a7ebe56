"""Pick selection (pipeline step 6): which detected objects the robot may pick, and in which order.

An object is pickable when its score is high enough (and its depth was measured, if so configured), its pick
point lies inside the bin and not too near its wall, within the robot's reach (when the robot calibration is
known), the part is not tilted too steeply, it is not on the avoid list (recently reported as a failed pick),
both fingers of the gripper have room to go down beside it (the depth under each finger's footprint lies below
the fingertips, at the grasp depth of the part's own class), and no surer detection is the same part
(:func:`same_part`). Each object left out gets the :class:`~daemon.reasons.Reason` of the first rule it fails, in
that order.
The outcome distinguishes *picks available*, *objects seen but none pickable* and *bin empty*.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Literal

import cv2
import numpy as np

from daemon.constraints import Between, Count, FieldError, NonNegative, Positive, Score
from daemon.detect.postprocess import Detections
from daemon.geometry.raster import quad_pixels
from daemon.geometry.rbox import axis_angle_deg
from daemon.markers import BoardPose
from daemon.pose import Pose
from daemon.pose.sizes import ClassSizes
from daemon.projection import board_points, board_to_image
from daemon.reasons import Reason

Order = Literal["highest", "score", "nearest"]

SAME_PART_MM, SAME_PART_DEG = 10.0, 10.0
"""Two pick points this close (3D), with yaws this alike, are one part detected twice: a box over a stack that the
pose centred on the upper part, as another box already was. Crossing parts differ in yaw, stacked ones in height."""


class Outcome(enum.Enum):
    """What the bin offers this cycle."""

    PICKS_AVAILABLE = "picks_available"
    NONE_PICKABLE = "none_pickable"
    BIN_EMPTY = "bin_empty"


@dataclass(frozen=True)
class Gripper:
    """A two-finger parallel gripper closing across the part, in mm. The defaults model one of a UR3's class, a
    Robotiq Hand-E (50 mm stroke), fully open, with a plain pair of fingers 20 mm along the part and 10 mm thick,
    gripping the shipped model's pens (15 mm thick when lying) at their middle. Measure your own
    (docs/commissioning.md, "Your gripper"). How deep it goes is each class's own
    (:attr:`~daemon.pose.sizes.ClassSizes.fingertip_depth_mm`), carried by each :class:`Candidate`."""

    finger_length_mm: Positive = 20.0
    """Finger size along the part's long axis (the pad's width)."""
    finger_width_mm: Positive = 10.0
    """Finger size across the part (the finger's thickness at its tip)."""
    opening_mm: Positive = 50.0
    """Distance between the fingers' inner faces when open, as the robot program opens them (a Hand-E's full
    stroke)."""
    grasp_depth_mm: NonNegative | None = None
    """How far below the part's top the fingertips go, for every class without its own (``[pose.classes.<class>]``
    or the model card's ``parts``: :mod:`daemon.pose.sizes`); None: half each class's thickness (a parallel grip
    holds a lying part at its middle, its widest), which keeps the fingertips half a thickness above what the
    part lies on, the margin the depth's noise over that floor needs: 7.5 mm for the shipped model's pens."""


@dataclass(frozen=True)
class PickRules:
    """Thresholds and strategy of pick selection."""

    min_score: Score = 0.6
    """Detections below this confidence are never picked. Above the shipped model's operating threshold (0.5):
    its scores are its expected overlap with the part, and the few picks scoring 0.5–0.6 are the far-off ones on
    generated validation scenes (docs/design.md, Picks), while every frame keeps a pick."""
    allow_low_confidence: bool = True
    """Publish poses whose height came from the floor plane (depth missing), flagged; False drops them."""
    bin_polygon_mm: tuple[tuple[float, float], ...] = ()
    """Pick points must lie inside this board-frame polygon (3 or more corners); empty: no bin filter."""
    order: Order = "highest"
    nearest_to_mm: tuple[float, float] = (0.0, 0.0)
    gripper: Gripper = field(default_factory=Gripper)
    check_clearance: bool = True
    clearance_tolerance_mm: NonNegative = 0.0
    """Depth this little above a fingertip's level is taken for the depth's noise, not a neighbour: 0 for depth that
    is sharp at part edges; more lets fingers graze neighbours (docs/commissioning.md, "Your gripper")."""
    avoid_radius_mm: NonNegative = 20.0
    avoid_cycles: Count = 5
    """How many cycles a failed pick's position stays on the avoid list."""
    wall_margin_mm: NonNegative = 0.0
    """Pick points closer than this to the edge of ``bin_polygon_mm`` are left out (the gripper would hit the
    wall); 0: no margin. Needs ``bin_polygon_mm``."""
    reach_mm: NonNegative = 0.0
    """Pick points farther than this from the robot base origin are left out (a UR3 reaches 500 mm); 0, or no
    robot calibration: not checked."""
    max_tilt_deg: Annotated[float, Between(0, 90)] = 90.0
    """Parts whose axis rises more steeply than this (:attr:`daemon.pose.Pose.tilt_deg`) are left out; 90: none.
    A tilt the depth cannot say (``Pose.tilt_low_confidence``) is 0, so this rule does not leave that part out."""

    def __post_init__(self) -> None:
        """A polygon of one or two corners encloses nothing: refused rather than silently no bin filter."""
        if 0 < len(self.bin_polygon_mm) < 3:
            raise FieldError("bin_polygon_mm", f"expected [] or 3 or more [x, y] corners, got "
                                               f"{len(self.bin_polygon_mm)}")


ToBase = Callable[[Sequence[float]], np.ndarray]
"""A pick point (board x, y and height h, mm) → the same point in the robot base frame (mm)."""


@dataclass(frozen=True)
class Candidate:
    """One detected object with its pose, as pick selection sees it."""

    index: int
    score: float
    class_id: int
    pose: Pose
    grasp_depth_mm: float
    """How far below the part's top (``pose``'s height) the fingertips go: its class's."""


def candidates(detections: Detections, poses: Sequence[Pose], sizes: Sequence[ClassSizes]) -> list[Candidate]:
    """A frame's detections with their poses and their classes' sizes (one each per detection,
    :meth:`daemon.perception.Perception.sizes_of`), as pick selection sees them."""
    return [Candidate(k, float(detections.scores[k]), int(detections.class_ids[k]), poses[k],
                      sizes[k].fingertip_depth_mm) for k in range(len(detections))]


@dataclass(frozen=True)
class Selection:
    """Pickable objects in pick order, and why each of the others was left out."""

    outcome: Outcome
    order: list[int]
    rejected: dict[int, Reason]
    """Candidate index → why it is not pickable."""


@dataclass
class AvoidList:
    """Positions of failed picks, remembered for a number of cycles so the robot does not retry at once."""

    cycles: int = 5
    entries: list[tuple[np.ndarray, int]] = field(default_factory=list)

    def add(self, position_mm: Sequence[float]) -> None:
        self.entries.append((np.asarray(position_mm[:2], float), self.cycles))

    def tick(self) -> None:
        """One cycle passed: forget entries that expired."""
        self.entries = [(p, n - 1) for p, n in self.entries if n > 1]

    def blocks(self, position_mm: Sequence[float], radius_mm: float) -> bool:
        p = np.asarray(position_mm[:2], float)
        return any(np.linalg.norm(p - q) <= radius_mm for q, _ in self.entries)


def inside_distance_mm(point: Sequence[float], polygon: np.ndarray) -> float:
    """How far ``point`` (x, y) lies inside the polygon's edge: positive inside, 0 on it, negative outside."""
    return float(cv2.pointPolygonTest(np.asarray(polygon, np.float32).reshape(-1, 1, 2),
                                      (float(point[0]), float(point[1])), True))


def out_of_reach(position_mm: Sequence[float], to_base: ToBase, reach_mm: float) -> bool:
    """Whether the pick point lies farther than ``reach_mm`` from the robot base origin."""
    return float(np.linalg.norm(to_base(position_mm))) > reach_mm


def too_steep(pose: Pose, max_tilt_deg: float) -> bool:
    """Whether the part's axis rises (or falls) more steeply than ``max_tilt_deg``."""
    return abs(pose.tilt_deg) > max_tilt_deg


def why_not_pickable(c: Candidate, rules: PickRules, polygon: np.ndarray, to_base: ToBase | None,
                     avoid: AvoidList | None, clearance: Callable[[Candidate], bool]) -> Reason | None:
    """The first rule one candidate fails (in :class:`~daemon.reasons.Reason` order, same part aside), or None."""
    p = c.pose.position_mm
    inside = inside_distance_mm(p, polygon) if len(polygon) >= 3 else None
    if c.score < rules.min_score:
        return Reason.SCORE
    if c.pose.low_confidence and not rules.allow_low_confidence:
        return Reason.DEPTH
    if inside is not None and inside < 0:
        return Reason.OUTSIDE_BIN
    if inside is not None and inside < rules.wall_margin_mm:
        return Reason.NEAR_WALL
    if to_base is not None and rules.reach_mm > 0 and out_of_reach(p, to_base, rules.reach_mm):
        return Reason.OUT_OF_REACH
    if too_steep(c.pose, rules.max_tilt_deg):
        return Reason.TOO_STEEP
    if avoid is not None and avoid.blocks(p, rules.avoid_radius_mm):
        return Reason.AVOID_LIST
    if rules.check_clearance and not clearance(c):
        return Reason.CLEARANCE
    return None


def finger_footprints_mm(pose: Pose, gripper: Gripper) -> np.ndarray:
    """The two fingers' footprints (2, 4, 2) in the board plane, beside the part across its long axis."""
    yaw = np.deg2rad(pose.yaw_deg)
    u = np.array([np.cos(yaw), np.sin(yaw)])
    v = np.array([-u[1], u[0]])
    c = np.asarray(pose.position_mm[:2], float)
    half_l = gripper.finger_length_mm / 2
    out = []
    for side in (-1.0, 1.0):
        inner = c + side * v * gripper.opening_mm / 2
        outer = inner + side * v * gripper.finger_width_mm
        out.append(np.array([inner - u * half_l, inner + u * half_l, outer + u * half_l, outer - u * half_l]))
    return np.stack(out)


def heights_in_footprint(depth_mm: np.ndarray, K: np.ndarray, board_pose: BoardPose, quad_mm: np.ndarray,
                         at_height_mm: float) -> np.ndarray:
    """Heights above the table (mm) of the valid depth pixels seen inside a board-plane quad at a height."""
    px = board_to_image(np.c_[quad_mm, np.full(4, -at_height_mm)], K, board_pose)  # board frame, z into the table
    xs, ys = quad_pixels(px, depth_mm.shape)
    z = depth_mm[ys, xs].astype(np.float64)
    valid = z > 0
    if not valid.any():
        return np.zeros(0)
    return -board_points(np.column_stack([xs[valid], ys[valid]]), z[valid], np.linalg.inv(K), board_pose)[:, 2]


def fingers_clear(pose: Pose, depth_mm: np.ndarray, K: np.ndarray, board_pose: BoardPose, gripper: Gripper,
                  grasp_depth_mm: float, tolerance_mm: float = 0.0) -> tuple[bool, bool]:
    """For each finger (the −v and +v side of :func:`finger_footprints_mm`), whether it can come down to
    ``grasp_depth_mm`` below the part's top: whether the depth seen in its footprint at that level lies below its
    tip, give or take ``tolerance_mm`` (its 90th percentile: a few stray pixels are no neighbour)."""
    tip = pose.position_mm[2] - grasp_depth_mm
    out = []
    for quad in finger_footprints_mm(pose, gripper):
        heights = heights_in_footprint(depth_mm, K, board_pose, quad, tip)
        out.append(not len(heights) or float(np.percentile(heights, 90)) <= tip + tolerance_mm)
    return out[0], out[1]


def has_clearance(c: Candidate, depth_mm: np.ndarray, K: np.ndarray, board_pose: BoardPose, gripper: Gripper,
                  tolerance_mm: float = 0.0) -> bool:
    """Both fingers can reach the candidate's ``grasp_depth_mm`` below the part's top without touching anything
    (give or take ``tolerance_mm`` of depth)."""
    return all(fingers_clear(c.pose, depth_mm, K, board_pose, gripper, c.grasp_depth_mm, tolerance_mm))


def same_part(a: Pose, b: Pose) -> bool:
    """Whether two poses are one part's (``SAME_PART_MM``, ``SAME_PART_DEG``)."""
    return bool(np.linalg.norm(np.subtract(a.position_mm, b.position_mm)) < SAME_PART_MM
                and axis_angle_deg(a.yaw_deg, b.yaw_deg) < SAME_PART_DEG)


def select_picks(candidates: Sequence[Candidate], rules: PickRules, *, depth_mm: np.ndarray, K: np.ndarray,
                 board_pose: BoardPose, avoid: AvoidList | None = None, to_base: ToBase | None = None) -> Selection:
    """Filter and order the candidates; see the module docstring for the rules.

    ``to_base`` maps a pick point into the robot base frame (the robot calibration, where there is one): without
    it the reach is not checked.
    """
    if not candidates:
        return Selection(Outcome.BIN_EMPTY, [], {})
    polygon = np.asarray(rules.bin_polygon_mm, float).reshape(-1, 2)

    def clearance(c: Candidate) -> bool:
        return has_clearance(c, depth_mm, K, board_pose, rules.gripper, rules.clearance_tolerance_mm)

    rejected: dict[int, Reason] = {}
    ok: list[Candidate] = []
    for c in candidates:
        reason = why_not_pickable(c, rules, polygon, to_base, avoid, clearance)
        if reason is None:
            ok.append(c)
        else:
            rejected[c.index] = reason
    kept: list[Candidate] = []
    for c in sorted(ok, key=lambda c: -c.score):  # of one part seen twice, the surer detection
        if any(same_part(c.pose, k.pose) for k in kept):
            rejected[c.index] = Reason.SAME_PART
        else:
            kept.append(c)
    ok = kept
    if rules.order == "highest":
        ok.sort(key=lambda c: (-c.pose.position_mm[2], -c.score))
    elif rules.order == "score":
        ok.sort(key=lambda c: -c.score)
    else:
        target = np.asarray(rules.nearest_to_mm, float)
        ok.sort(key=lambda c: float(np.linalg.norm(np.asarray(c.pose.position_mm[:2]) - target)))
    outcome = Outcome.PICKS_AVAILABLE if ok else Outcome.NONE_PICKABLE
    return Selection(outcome, [c.index for c in ok], rejected)
