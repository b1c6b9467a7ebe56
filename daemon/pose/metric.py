"""The metric pose: each detected part measured in the depth image, back-projected into the board frame.

Per box: the depth of its strip along the axis (:mod:`daemon.pose.depth_patch`), without the pixels of the
boxes lying on it; the line its top follows (:mod:`daemon.pose.top_line`), which gives its height and tilt; its
ends in that profile (:mod:`daemon.pose.ends`), which place its middle along the axis. The box centre's ray is
met at the part's middle, half a thickness below its top, so a part seen obliquely gets no parallax error from
its own thickness, and each end's ray at that end's own height, so a tilted part's yaw gets none either. A tilt
the line's support does not bear out (:meth:`daemon.pose.top_line.LineSupport.tilt_trusted`) is published as 0, flagged.
:func:`boxes_in_roi` maps the poses back into ROI boxes, for the perception cycle to centre its boxes on them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import partial

import numpy as np

from daemon.markers import BoardPose
from daemon.pose import Pose
from daemon.pose.depth_patch import DepthPatch, depth_patch
from daemon.pose.ends import middle_offset, pick_point_shift
from daemon.pose.top_line import fit_height_along_axis, line_support, median
from daemon.pose.tuning import DEFAULT_TUNING, PoseTuning
from daemon.projection import board_points, board_to_roi, box_quads_px, on_height, outlines_px, pixel_rays, roi_to_image

PerBox = float | Sequence[float] | np.ndarray
"""A size given once for every box or once per box."""


def metric_poses(boxes: np.ndarray, H_inv: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, pose: BoardPose, *,
                 fallback_height_mm: PerBox, part_thickness_mm: PerBox, part_length_mm: PerBox = 0.0,
                 occluders: np.ndarray | None = None, occluder_boxes: np.ndarray | None = None,
                 tunings: Sequence[PoseTuning] | None = None) -> list[Pose]:
    """Poses of all detections of a frame; each object's depth leaves out the objects lying on top of it.

    Where two boxes overlap, the depth belongs to the upper object. Which one that is follows from each box's
    rough height, the median over the pixels no other box covers (in a pile, where others cover nearly all of
    a box, over those that the highest of them leave, by a first such estimate): a box more than half a part
    thickness higher lies on top. Pixels shared with a lower neighbour stay in (this object is on top there),
    so a pen in a pile keeps its own surface and never takes the height of the pen across it. ``occluders``
    (N,) bool marks the boxes that may cover others (None: all), so that an unsure detection cannot hide a sure
    one's depth; ``occluder_boxes`` (N, 5) where they cover it (None: the boxes themselves), e.g. the boxes
    centred on their parts by a first pass. ``tunings`` gives each box's :class:`PoseTuning` (None: the
    defaults for all); ``part_length_mm`` 0 takes each box's length. Where the depth over a part is missing,
    its top is ``fallback_height_mm`` and its pose is flagged low-confidence. The three sizes are one number for
    every box or one per box (each detection's class's, :mod:`daemon.pose.sizes`).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    fallback, thickness, length = (per_box(v, len(boxes)) for v in (fallback_height_mm, part_thickness_mm,
                                                                   part_length_mm))
    tunings = [DEFAULT_TUNING] * len(boxes) if tunings is None else list(tunings)
    cover = np.ones(len(boxes), bool) if occluders is None else np.asarray(occluders, bool)
    quads = outlines_px(H_inv, boxes if occluder_boxes is None else np.asarray(occluder_boxes, np.float64))
    K_inv = np.linalg.inv(K)
    others = [[j for j in np.flatnonzero(cover) if j != k] for k in range(len(boxes))]
    patches = _patches(boxes, H_inv, depth_mm, [[quads[j] for j in o] for o in others], tunings)
    points = [board_points(p.px, p.depth_mm, K_inv, pose) for p in patches]
    origin, rays = _axis_rays(boxes, H_inv, K_inv, pose)

    def rough_heights(exclude: list[list[int]]) -> list[float | None]:
        """Each box's median height over its pixels outside the other boxes (``DepthPatch.select``)."""
        out: list[float | None] = []
        for p, pts, ex, t in zip(patches, points, exclude, tunings, strict=True):
            keep, _ = p.select(ex, t.min_depth_pixels)
            out.append(median(-pts[keep, 2]) if np.count_nonzero(keep) >= t.min_depth_pixels else None)
        return out

    def highest_first(k: int, heights: list[float | None]) -> list[int]:
        """Box k's others (indices into ``others[k]``), the highest first (unmeasured ones last)."""
        return sorted(range(len(others[k])), key=lambda m: -(heights[others[k][m]] or -np.inf))

    first = rough_heights([list(range(len(o))) for o in others])
    rough = rough_heights([highest_first(k, first) for k in range(len(boxes))])
    poses = []
    for k, (p, pts, t) in enumerate(zip(patches, points, tunings, strict=True)):
        above = [m for m in highest_first(k, rough) if _lies_on(rough[others[k][m]], rough[k], thickness[k] / 2)]
        keep, share = p.select(above, t.min_depth_pixels)
        poses.append(_pose_from_depth(origin, rays[k], pts, keep, share, fallback_height_mm=float(fallback[k]),
                                      part_thickness_mm=float(thickness[k]), part_length_mm=float(length[k]),
                                      points_past=partial(_points_past_strip, depth_mm, boxes[k], H_inv, K_inv, pose,
                                                          t), tuning=t))
    return poses


def per_box(value: PerBox, n: int) -> np.ndarray:
    """A size for each of ``n`` boxes (n,): one number repeated, or one per box (checked to be ``n``)."""
    out = np.asarray(value, dtype=np.float64)
    if out.ndim == 0:
        return np.full(n, float(out))
    if out.shape != (n,):
        raise ValueError(f"expected one size or {n} (one per box), got an array of shape {out.shape}")
    return out


def _lies_on(other_mm: float | None, own_mm: float | None, margin_mm: float) -> bool:
    """Whether a box of rough height ``other_mm`` lies on one of ``own_mm``: more than ``margin_mm`` higher, or
    measured where this one is not."""
    return other_mm is not None and (own_mm is None or other_mm > own_mm + margin_mm)


def _patches(boxes: np.ndarray, H_inv: np.ndarray, depth_mm: np.ndarray, others_px: Sequence[Sequence[np.ndarray]],
             tunings: Sequence[PoseTuning]) -> list[DepthPatch]:
    """Each box's depth patch: its axis strip past both ends, whose inner quad measures the height, with the
    coverage by its ``others_px``."""
    def shares(name: str) -> np.ndarray:
        return np.array([getattr(t, name) for t in tunings], dtype=np.float64)

    strips = box_quads_px(H_inv, boxes, shares("strip_length"), shares("strip_width"))
    inners = box_quads_px(H_inv, boxes, shares("inner_length"), shares("inner_width"))
    return [depth_patch(depth_mm, s, o, i) for s, i, o in zip(strips, inners, others_px, strict=True)]


def _points_past_strip(depth_mm: np.ndarray, box: np.ndarray, H_inv: np.ndarray, K_inv: np.ndarray,
                       pose: BoardPose, tuning: PoseTuning) -> np.ndarray:
    """The depth (board frame, N × 3) of a box's far strip (``far_strip_length``) past its usual one."""
    far, strip = (box_quads_px(H_inv, box[None], length, tuning.strip_width)[0]
                  for length in (tuning.far_strip_length, tuning.strip_length))
    patch = depth_patch(depth_mm, far, [], strip)
    past = ~patch.inner[patch.valid]
    return board_points(patch.px[past], patch.depth_mm[past], K_inv, pose)


def _axis_rays(boxes: np.ndarray, H_inv: np.ndarray, K_inv: np.ndarray, pose: BoardPose
               ) -> tuple[np.ndarray, np.ndarray]:
    """The camera centre and, per box, the board-frame rays (N, 3, 3) of its centre and of its long axis's two
    ends (for the axis's direction), in one homography and one ray product for all boxes."""
    a = np.deg2rad(boxes[:, 4])
    half = boxes[:, 2:3] / 2 * np.stack([np.cos(a), -np.sin(a)], axis=1)
    centres = boxes[:, :2]
    points = np.stack([centres, centres - half, centres + half], axis=1).reshape(-1, 2)
    origin, dirs = pixel_rays(pose, K_inv, roi_to_image(H_inv, points))
    return origin, dirs.reshape(-1, 3, 3)


def _unit_xy(v: np.ndarray) -> np.ndarray:
    """The board-plane direction of a vector, unit length."""
    return v[:2] / max(float(np.linalg.norm(v[:2])), 1e-9)


def _yaw_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The board-plane direction from a to b, in degrees 0..180 (a part's axis has no head)."""
    return float(np.degrees(np.arctan2(b[1] - a[1], b[0] - a[0]))) % 180.0


def _pose_from_depth(origin: np.ndarray, rays: np.ndarray, strip: np.ndarray, keep: np.ndarray, share: float, *,
                     fallback_height_mm: float, part_thickness_mm: float, part_length_mm: float,
                     points_past: Callable[[], np.ndarray], tuning: PoseTuning) -> Pose:
    """One box's pose from the depth of its axis strip (:func:`_patches`), back-projected into the board frame
    (N, 3), of which ``keep`` measures the object: the box's rays (:func:`_axis_rays`) met at the part's height,
    its middle moved along the axis to where the part's ends in the depth put it (:func:`middle_offset`, with the
    depth past the strip from ``points_past`` where it needs it)."""
    centre_dir, end_dirs = rays[:1], rays[1:]
    low = bool(np.count_nonzero(keep) < tuning.min_depth_pixels or share < tuning.min_valid_share)
    slope = length = 0.0
    unsure_tilt = True
    if low:
        h = fallback_height_mm
    else:
        heights = -strip[:, 2]
        guess = on_height(origin, centre_dir, median(heights[keep]))[0]
        ends = on_height(origin, end_dirs, float(-guess[2]))
        axis = _unit_xy(ends[1] - ends[0])
        s = (strip[:, :2] - guess[:2]) @ axis
        h, slope = fit_height_along_axis(s[keep], heights[keep], tuning)
        unsure_tilt = not line_support(s[keep], heights[keep], h, slope, tuning).tilt_trusted(tuning)
    middle = on_height(origin, centre_dir, h - part_thickness_mm / 2)[0]
    ends = on_height(origin, end_dirs, h - part_thickness_mm / 2)
    if not low:
        s0 = float((middle[:2] - guess[:2]) @ axis)  # s is measured from guess
        top, tilt = h, slope

        def past() -> tuple[np.ndarray, np.ndarray]:
            points = points_past()
            s_past = (points[:, :2] - guess[:2]) @ axis
            return s_past - s0, -points[:, 2] - (top + tilt * s_past)

        placed = middle_offset(s - s0, heights - (top + tilt * s), part_thickness_mm,
                               float(np.linalg.norm((ends[1] - ends[0])[:2])),
                               part_length_mm / math.hypot(1.0, slope), past, tuning)  # its length, met level
        if placed is not None and placed.span:  # the raised end seen at the axis's end, the lower at its top rim
            length = placed.span * math.hypot(1.0, slope) - part_thickness_mm / 2 * abs(slope)
        offset = (0.0 if placed is None else placed.offset) + pick_point_shift(
            slope, () if placed is None else placed.ends, part_thickness_mm)
        middle = middle + offset * np.array([axis[0], axis[1], 0.0])  # along the top: the pick point
        h += slope * offset
    if slope:  # a tilted part: each end's ray met at that end's own height, or the yaw takes the parallax
        along = (ends - middle)[:, :2] @ _unit_xy(ends[1] - ends[0])
        ends = on_height(origin, end_dirs, h - part_thickness_mm / 2 + slope * along)
    yaw = _yaw_deg(ends[0], ends[1])
    rise = 0.0
    if slope:  # rising along the axis the depth was fitted on: along the yaw's direction, or against it
        y = math.radians(yaw)
        rise = math.copysign(math.degrees(math.atan(slope)), slope * (axis[0] * math.cos(y) + axis[1] * math.sin(y)))
    return Pose((float(middle[0]), float(middle[1]), float(h)), yaw, share, low, tilt_deg=0.0 if unsure_tilt else rise,
                tilt_low_confidence=unsure_tilt, length_mm=length, fitted_tilt_deg=rise)


def boxes_in_roi(poses: Sequence[Pose], H: np.ndarray, K: np.ndarray, pose: BoardPose, part_thickness_mm: PerBox,
                 part_length_mm: PerBox = 0.0) -> np.ndarray:
    """Centre and length (N, 3: cx, cy, length px) of the box each pose's part has in the ROI, so that a box moved
    there lies where the depth put its part.

    The centre is the image of the axis's middle, the inverse of the box centre's ray (:func:`metric_poses`; a
    tilted part's axis lies up the slope from its pick point, :func:`pick_point_shift`). Given the part's length,
    its measured one (``Pose.length_mm``) or else ``part_length_mm``, the centre moves along the box to the middle
    of the part's seen extent, as a label encloses it: of a tilted part the nearer, raised end looks longer. The
    length is that extent's (0 where no length is given). The sizes are one number or one per pose.
    """
    p = np.array([q.position_mm for q in poses], dtype=np.float64).reshape(-1, 3)
    given = per_box(part_length_mm, len(poses))
    tilt, yaw, length = np.array([[math.radians(q.fitted_tilt_deg), math.radians(q.yaw_deg),
                                   q.length_mm or g] for q, g in zip(poses, given, strict=True)]).reshape(-1, 3).T
    along = np.column_stack([np.cos(yaw), np.sin(yaw)])
    half = per_box(part_thickness_mm, len(poses))[:, None] / 2
    axis = np.column_stack([np.cos(tilt)[:, None] * along, -np.sin(tilt)])  # board frame, z into the table
    normal = np.column_stack([-np.sin(tilt)[:, None] * along, -np.cos(tilt)])  # up from the axis to the top
    middle = np.column_stack([p[:, :2], -p[:, 2]]) - half * normal
    out = np.zeros((len(p), 3))
    out[:, :2] = board_to_roi(middle, H, K, pose)
    has = np.flatnonzero(length > 0)
    if not len(has):
        return out
    rims = np.stack([middle[has] + e * length[has, None] / 2 * axis[has] + r * half[has] * normal[has]
                     for e in (1.0, -1.0) for r in (1.0, -1.0)], axis=1)  # (M, 4, 3): top and bottom of both ends
    q = board_to_roi(rims.reshape(-1, 3), H, K, pose).reshape(-1, 4, 2)
    d = q[:, :2].mean(axis=1) - q[:, 2:].mean(axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    seen = np.einsum("nkd,nd->nk", q, d)
    lo, hi = seen.min(axis=1), seen.max(axis=1)
    out[has, :2] += d * (0.5 * (lo + hi) - np.einsum("nd,nd->n", out[has, :2], d))[:, None]
    out[has, 2] = hi - lo
    return out
