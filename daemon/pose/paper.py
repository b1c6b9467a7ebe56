"""The paper's reference pose (Eq. 8–10): x, y from the ROI's pixel scale, h = h_c − d with d the depth at the box
centre and h_c the camera's height above the table. Kept to reproduce the reference method; it assumes a camera
looking straight down and takes one depth pixel, so the metric method (:mod:`daemon.pose.metric`) is the default.
"""

from __future__ import annotations

import numpy as np

from daemon.pose import Pose
from daemon.projection import roi_to_image


def paper_pose(rbox: np.ndarray, H_inv: np.ndarray, depth_mm: np.ndarray, mm_per_px: float,
               camera_height_mm: float) -> Pose:
    """The reference method: x = s·kx, y = s·ky, h = h_c − d(centre pixel), yaw from the box angle."""
    rbox = np.asarray(rbox, dtype=np.float64)
    u, v = np.rint(roi_to_image(H_inv, rbox[None, :2])[0]).astype(int)
    inside = 0 <= v < depth_mm.shape[0] and 0 <= u < depth_mm.shape[1]
    d = float(depth_mm[v, u]) if inside else 0.0
    h = camera_height_mm - d if d > 0 else 0.0
    return Pose((float(rbox[0] * mm_per_px), float(rbox[1] * mm_per_px), h), float(-rbox[4]) % 180.0,
                1.0 if d > 0 else 0.0, d == 0, tilt_low_confidence=True)  # the centre pixel says nothing of tilt
