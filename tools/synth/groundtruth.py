"""Ground truth of a generated frame, per FORMATS.md: rbox, pick point, yaw, tilt, visible fraction and class of
each pen or part of a spec.

The rbox is aligned with the part's projected axis and encloses its full projected silhouette (occluded parts
included), mapped into the ROI by the homography of the true marker centres.
"""

from __future__ import annotations

import numpy as np

from daemon.markers import roi_homography
from daemon.recording import GroundTruthObject
from tools.synth.render import PEN_ID0, Render
from tools.synth.scene import Pen, Scene


def true_roi_homography(scene: Scene, size_px: int) -> np.ndarray:
    """Homography from image pixels to the ROI, from the exact projections of the marker centres."""
    centres = scene.board.roi_centres_mm()
    px, _ = scene.camera.project(np.c_[centres, np.zeros(4)])
    return roi_homography(px, size_px)


def _to_roi(H: np.ndarray, px: np.ndarray) -> np.ndarray:
    q = np.c_[px, np.ones(len(px))] @ H.T
    return q[:, :2] / q[:, 2:3]


def pen_rbox(scene: Scene, pen: Pen, H: np.ndarray) -> tuple[float, float, float, float, float]:
    """[cx, cy, length, width, angle_deg] of the pen in the ROI (angle CCW on screen, [0, 180))."""
    cam = scene.camera
    axis_ends = pen.centre + np.outer([-pen.half_length, pen.half_length], pen.R[:, 0])
    ends = _to_roi(H, cam.project(axis_ends)[0])
    outline = _to_roi(H, cam.project(pen.outline_points())[0])
    d = ends[1] - ends[0]
    d /= np.linalg.norm(d)
    n = np.array([-d[1], d[0]])
    along, across = outline @ d, outline @ n
    length, width = along.max() - along.min(), across.max() - across.min()
    centre = d * (along.max() + along.min()) / 2 + n * (across.max() + across.min()) / 2
    angle = float(np.degrees(np.arctan2(-d[1], d[0]))) % 180.0
    if width > length:
        length, width, angle = width, length, (angle + 90.0) % 180.0
    return float(centre[0]), float(centre[1]), float(length), float(width), angle


def pen_position(pen: Pen) -> tuple[tuple[float, float, float], float, float]:
    """Pick point (x, y, h) in board mm (h above the table), yaw in the board plane and tilt (FORMATS.md §2).

    The yaw is the axis's direction folded into [0, 180); the tilt is the axis's angle above the table, positive
    when the axis rises toward that direction (cos yaw, sin yaw). World z points into the table, so the axis
    rises along itself by −z.
    """
    top = pen.top_centre()
    axis = pen.R[:, 0]
    heading = float(np.degrees(np.arctan2(axis[1], axis[0])))
    yaw = heading % 180.0
    rise = float(np.degrees(np.arcsin(np.clip(-axis[2], -1.0, 1.0))))
    tilt = rise if heading % 360.0 < 180.0 else -rise  # the yaw folded the axis round: it rises the other way
    return (float(top[0]), float(top[1]), float(-top[2])), yaw, tilt + 0.0  # + 0.0: flat is 0, never −0


def ground_truth(scene: Scene, r: Render, size_px: int) -> list[GroundTruthObject]:
    """Objects of the frame; pens whose silhouette is not in the image are left out."""
    H = true_roi_homography(scene, size_px)
    objects = []
    for i, pen in enumerate(scene.pens):
        if r.silhouette_px[i] == 0:
            continue
        visible = int(np.count_nonzero(r.ids == PEN_ID0 + i))
        position, yaw, tilt = pen_position(pen)
        objects.append(GroundTruthObject(pen_rbox(scene, pen, H), position, yaw,
                                         min(1.0, visible / r.silhouette_px[i]), pen.cls, tilt))
    return objects
