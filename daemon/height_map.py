"""The ROI height map: the depth image warped into ROI pixels, as height above the board in millimetres.

It is the network's fourth input channel for models trained with it: stacked parts of one colour are one
blob in the colour image but a step of a part's thickness in height. Heights are measured along the board's
normal, so they do not change with the camera's distance or tilt.
"""

from __future__ import annotations

import cv2
import numpy as np

from daemon.markers import BoardPose


def roi_height_map(depth_mm: np.ndarray, H: np.ndarray, K: np.ndarray, pose: BoardPose, size_px: int) -> np.ndarray:
    """Height above the board (S, S) float32 mm of each ROI pixel's depth sample; 0 where depth is invalid.

    ``H`` maps image pixels to ROI pixels (as for the colour ROI). A camera pixel p with depth z is the point
    X = z·K⁻¹p; its height is −r₃·(X − t), r₃ the board's z axis in the camera frame. With p = H⁻¹(u, v, 1)
    the factor r₃·K⁻¹p / p_z is a ratio of two linear functions of (u, v), so no pixel is back-projected.
    Depth is sampled nearest-neighbour: interpolating across a part's edge would invent heights.
    """
    raw = cv2.warpPerspective(depth_mm, H, (size_px, size_px), flags=cv2.INTER_NEAREST)
    H_inv = np.linalg.inv(H)
    r3 = pose.R[:, 2]
    num = (r3 @ np.linalg.inv(K) @ H_inv).astype(np.float32)  # r₃·K⁻¹·H⁻¹
    den = H_inv[2].astype(np.float32)
    u = np.arange(size_px, dtype=np.float32)
    ratio = (num[0] * u + (num[1] * u + num[2])[:, None]) / (den[0] * u + (den[1] * u + den[2])[:, None])
    z = raw.astype(np.float32)
    height = np.float32(r3 @ pose.t) - z * ratio
    np.multiply(height, z > 0, out=height)  # invalid depth is 0 (a masked subtract costs three times more)
    return height
