"""The ROI height map (the height-channel network's fourth input): exact on a tilted plane, right on the real cell."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from daemon.height_map import roi_height_map
from daemon.markers import BoardPose, MarkerDetector, locate_roi, roi_homography
from daemon.recording import Recording

K = np.array([[380.0, 0, 320.0], [0, 380.0, 240.0], [0, 0, 1]])


def _tilted_pose() -> BoardPose:
    """A camera 850 mm from the board, tilted 18° about x and 7° about y, looking at the board's middle."""
    R, _ = cv2.Rodrigues(np.array([np.deg2rad(18.0), np.deg2rad(-7.0), 0.0]))
    t = np.array([0.0, 0.0, 850.0]) - R @ np.array([275.0, 275.0, 0.0])
    return BoardPose(R, t, 0.0)


def _plane_depth(pose: BoardPose, h_mm: float) -> np.ndarray:
    """Depth (uint16 mm) of the plane ``h_mm`` above the board, by intersecting each pixel's ray with it."""
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T  # z component 1: s is the depth
    r3 = pose.R[:, 2]
    s = (r3 @ pose.t - h_mm) / (rays @ r3)
    return np.rint(s).astype(np.uint16)


def _homography(pose: BoardPose) -> np.ndarray:
    centres = np.array([[0, 0, 0], [550, 0, 0], [0, 550, 0], [550, 550, 0.0]])
    pc = centres @ pose.R.T + pose.t
    return roi_homography((pc @ K.T)[:, :2] / pc[:, 2:3], 300)


def test_a_plane_parallel_to_the_board_has_its_height_everywhere_seen() -> None:
    pose = _tilted_pose()
    H = _homography(pose)
    for h in (0.0, 37.0, 120.0):
        hm = roi_height_map(_plane_depth(pose, h), H, K, pose, 300)
        assert hm.shape == (300, 300) and hm.dtype == np.float32
        inside = hm != 0 if h else np.ones_like(hm, bool)
        assert inside.mean() > 0.95  # the whole ROI is in view
        np.testing.assert_allclose(hm[inside], h, atol=1.0)  # depth rounded to 1 mm, sampled at the nearest pixel


def test_invalid_depth_is_zero_not_a_height() -> None:
    pose = _tilted_pose()
    depth = _plane_depth(pose, 50.0)
    depth[200:280, 300:380] = 0
    hm = roi_height_map(depth, _homography(pose), K, pose, 300)
    assert np.any(hm == 0) and np.all((hm == 0) | (np.abs(hm - 50.0) < 1.0))


def test_the_real_cell_shows_each_labelled_pen_at_its_height(real_scene: Path) -> None:
    """The paper's D455 frame: the height map at each pen's centre is its labelled height (labels ±6 mm)."""
    rec = Recording(real_scene)
    frame = rec.read(rec.indices[0])
    view = locate_roi(MarkerDetector(rec.info.board), frame.color, frame.K, rec.info.camera.dist, 300)
    assert view is not None and view.pose is not None
    hm = roi_height_map(frame.depth, view.H, frame.K, view.pose, 300)
    floor = hm[(hm != 0)]
    assert abs(float(np.median(floor))) < 15.0  # most of the ROI is the bin floor, near the board plane
    for o in frame.objects or []:
        x, y = np.rint(np.asarray(o.rbox[:2]) * 300 / rec.info.roi_size_px).astype(int)
        patch = hm[y - 2:y + 3, x - 2:x + 3]
        assert abs(float(np.median(patch[patch != 0])) - o.position_mm[2]) < 8.0
