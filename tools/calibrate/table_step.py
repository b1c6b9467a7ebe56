"""``calibrate table``: the table plane from the depth around the markers → camera height and tilt, stored.

The board pose fitted to the configured marker layout gives a second, independent camera distance: if the two
disagree, the board configuration or the depth scale is wrong.
"""

from __future__ import annotations

import numpy as np

from daemon.calibration import TablePlane
from daemon.markers import MarkerDetector
from tools.calibrate.board_survey import survey
from tools.calibrate.report import Prompter, StepReport
from tools.calibrate.source import Cell
from tools.calibrate.store import store

MAX_RMS_MM = 3.0
MAX_SPREAD_MM = 2.0
MAX_POSE_DISAGREEMENT = 0.02
"""Largest relative difference between the depth and the board-pose camera distances."""


def run(cell: Cell, prompt: Prompter, *, frames: int) -> StepReport:
    """Fit the plane in each frame, average, check, store."""
    report = StepReport("table", next_step="binpick calibrate baseline")
    if not prompt.begin(
            report, "Clear the board around every marker (no parts, tools or hands within a marker's width of it).",
            "Ready to measure the table?"):
        return report
    detector = MarkerDetector(cell.board)
    surveys = [survey(f, detector) for f in cell.read_frames(frames)]
    planes = [s.plane for s in surveys if s.plane is not None]
    if not report.check("depth around the markers", len(planes) == len(surveys),
                        f"table plane fitted in {len(planes)}/{len(surveys)} frames"
                        + ("" if len(planes) == len(surveys) else
                           "; markers not found or no valid depth near them: run calibrate markers")):
        return report
    normals = np.array([p.normal for p in planes])
    n = normals.mean(axis=0)
    n /= np.linalg.norm(n)
    heights = np.array([p.d for p in planes])
    height = float(heights.mean())
    tilt = float(np.degrees(np.arccos(np.clip(abs(n[2]), 0.0, 1.0))))
    rms = float(np.mean([p.rms_mm for p in planes]))
    spread = float(heights.std())
    report.figures.update(camera_height_mm=round(height, 2), tilt_deg=round(tilt, 3),
                          normal=[round(float(v), 6) for v in n], rms_mm=round(rms, 3),
                          height_spread_mm=round(spread, 3), frames=len(planes))
    report.check("plane fit", rms <= MAX_RMS_MM,
                 f"{rms:.2f} mm RMS off the plane (≤ {MAX_RMS_MM}; more means a warped board or noisy depth)")
    report.check("frames agree", spread <= MAX_SPREAD_MM,
                 f"camera height {height:.1f} mm ± {spread:.2f} over {len(planes)} frames (≤ {MAX_SPREAD_MM}; more "
                 "means the camera or its mount moves)")
    pose_d = [float(s.pose.R[:, 2] @ s.pose.t) for s in surveys if s.pose is not None]
    if pose_d:
        rel = abs(float(np.mean(pose_d)) - height) / height
        report.figures["board_pose_distance_mm"] = round(float(np.mean(pose_d)), 2)
        report.check("depth vs board pose", rel <= MAX_POSE_DISAGREEMENT,
                     f"board pose puts the table at {np.mean(pose_d):.1f} mm, depth at {height:.1f} mm "
                     f"({rel:.1%}, ≤ {MAX_POSE_DISAGREEMENT:.0%}; more means [board] is configured wrong — run "
                     "calibrate markers — or the depth scale is off)")
    prompt.say(f"camera height {height:.1f} mm above the table, tilted {tilt:.2f}° from looking straight down")
    if report.ok:
        store(cell, report, len(planes), rms, "mm",
              table=TablePlane((float(n[0]), float(n[1]), float(n[2])), height, height, tilt, rms))
    return report
