"""``calibrate baseline``: the marker centres (image px) averaged over N frames, stored as the drift baseline
that the daemon checks every frame (``DRIFT`` when a marker leaves it by more than ``calibration.drift_px``)."""

from __future__ import annotations

import numpy as np

from daemon.board import ROI_MARKER_IDS
from daemon.calibration import MarkerBaseline
from daemon.markers import MarkerDetector, marker_centres
from tools.calibrate.board_survey import detect_markers
from tools.calibrate.report import Prompter, StepReport
from tools.calibrate.source import Cell
from tools.calibrate.store import store

STEADY_SHARE = 0.25
"""The baseline's own spread may use at most this share of the drift threshold."""


def run(cell: Cell, prompt: Prompter, *, frames: int) -> StepReport:
    """Average the marker centres, check they were steady, store."""
    report = StepReport("baseline", next_step="binpick calibrate robot")
    if not prompt.begin(
            report, "Camera and board must now be in their final, fastened position; keep the markers uncovered.",
            "Record the marker baseline?"):
        return report
    detector = MarkerDetector(cell.board)
    images = cell.read_frames(frames)
    per_frame = [marker_centres(detect_markers(detector, f.color)) for f in images]
    n = len(per_frame)
    always = sorted(i for i in cell.board.markers if all(i in c for c in per_frame))
    missing = [i for i in ROI_MARKER_IDS if i not in always]
    if not report.check("markers in every frame", not missing,
                        f"IDs {', '.join(map(str, always))} in all {n} frames"
                        + (f"; ID{', ID'.join(map(str, missing))} not in every frame: uncover or re-light it"
                           if missing else "")):
        return report
    stacks = {i: np.array([c[i] for c in per_frame]) for i in always}
    means = {i: s.mean(axis=0) for i, s in stacks.items()}
    spread = max(float(np.sqrt(np.mean(np.sum((s - means[i]) ** 2, axis=1)))) for i, s in stacks.items())
    limit = STEADY_SHARE * cell.config.calibration.drift_px
    report.figures.update(frames=n, spread_px=round(spread, 4),
                          centres_px={str(i): [round(float(v), 3) for v in c] for i, c in means.items()})
    report.check("markers steady", spread <= limit,
                 f"{spread:.3f} px RMS over {n} frames (≤ {limit:.2f}, a quarter of drift_px = "
                 f"{cell.config.calibration.drift_px:g}; more means vibration or flicker)")
    if report.ok:
        h, w = images[0].depth.shape
        baseline = MarkerBaseline({i: (float(c[0]), float(c[1])) for i, c in means.items()}, (w, h), n, spread)
        store(cell, report, n, spread, "px", baseline=baseline)
    return report
