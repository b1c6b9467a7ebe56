"""Independent consistency check of a generated recording (tests/test_synth.py, tests/test_synth_families.py).

Uses cv2.aruco directly (not the daemon's marker code) and the true camera pose stored with each frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


@dataclass
class SynthCheck:
    frames: int
    frames_all_markers: int
    pick_points: int
    pick_points_inside: int
    depth_abs_err_mm: list[float]


def _inside_rbox(pt: np.ndarray, rbox: list[float]) -> bool:
    cx, cy, length, width, angle = rbox
    a = np.deg2rad(angle)
    u = np.array([np.cos(a), -np.sin(a)])
    v = np.array([np.sin(a), np.cos(a)])
    rel = pt - (cx, cy)
    return abs(rel @ u) <= length / 2 and abs(rel @ v) <= width / 2


def check_recording(root: Path) -> SynthCheck:
    info = json.loads((root / "recording.json").read_text())
    board = info["board"]
    size = info["roi"]["size_px"]
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board["dictionary"]))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.perspectiveRemovePixelPerCell = 8  # ~20 px markers: DESIGN.md's measured remedy for missed decodes
    detector = cv2.aruco.ArucoDetector(dictionary, params)
    result = SynthCheck(0, 0, 0, 0, [])
    for meta_path in sorted((root / "frames").glob("*.json")):
        meta = json.loads(meta_path.read_text())
        color = cv2.imread(str(meta_path.with_suffix(".color.png")), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(meta_path.with_suffix(".depth.png")), cv2.IMREAD_UNCHANGED)
        result.frames += 1
        corners, ids, _ = detector.detectMarkers(cv2.cvtColor(color, cv2.COLOR_BGR2GRAY))
        ids = ids.ravel() if ids is not None else []
        found = {int(i): c.reshape(4, 2).mean(axis=0) for c, i in zip(corners, ids, strict=True)}
        if not all(i in found for i in range(4)):
            continue
        result.frames_all_markers += 1
        H = cv2.getPerspectiveTransform(np.float32([found[i] for i in range(4)]),
                                        np.float32([[0, 0], [size, 0], [0, size], [size, size]]))
        pose = meta["synthetic"]["camera_pose"]
        R, t = np.array(pose["R"]), np.array(pose["t"])
        K = np.array(meta["K"])
        for obj in meta["objects"]:
            x, y, h = obj["position_mm"]
            pc = R @ np.array([x, y, -h]) + t  # board frame is right-handed with z into the table: z = -h
            uv = (K @ pc)[:2] / pc[2]
            roi = cv2.perspectiveTransform(uv.reshape(1, 1, 2).astype(np.float64), H).ravel()
            result.pick_points += 1
            result.pick_points_inside += _inside_rbox(roi, obj["rbox"])
            u, v = np.rint(uv).astype(int)
            if obj["visible_fraction"] >= 0.5 and 0 <= u < depth.shape[1] and 0 <= v < depth.shape[0] and depth[v, u]:
                result.depth_abs_err_mm.append(abs(float(depth[v, u]) - pc[2]))
    return result
