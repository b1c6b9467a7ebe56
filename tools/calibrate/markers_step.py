"""``calibrate markers``: are the markers seen, sharp and steady, and is the board configured as built?

The marker spacing and size are measured in millimetres from the depth (colour rays through the sub-pixel
corners meet the table plane fitted to the depth around the markers), independently of the configured board,
so a board measured wrong (550 mm between centres configured as 600) shows here, before it skews every pick.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from daemon.annotate import GREEN, RED, put_label
from daemon.atomic import write_png_atomic
from daemon.board import ROI_MARKER_IDS
from daemon.markers import MarkerDetector
from tools.calibrate.board_survey import Survey, spacing_pairs, survey
from tools.calibrate.report import Prompter, StepReport
from tools.calibrate.source import Cell

MIN_SHARPNESS = 0.15
MAX_JITTER_PX = 0.5
MAX_REPROJECTION_PX = 1.5


def run(cell: Cell, prompt: Prompter, *, frames: int, picture: Path, spacing_tol_mm: float,
        size_tol_mm: float) -> StepReport:
    """Survey ``frames`` frames, check them, save the annotated picture."""
    report = StepReport("markers", next_step="binpick calibrate table")
    if not prompt.begin(
            report, "Make the whole board visible to the camera: all four markers, nothing on them, the lights as "
                    "in production.",
            "Ready to look at the markers?"):
        return report
    detector = MarkerDetector(cell.board)
    images = cell.read_frames(frames)
    surveys = [survey(f, detector) for f in images]
    n = len(surveys)
    board = cell.board

    counts = {i: sum(i in s.corners_px for s in surveys) for i in sorted(board.markers)}
    missing = [i for i in ROI_MARKER_IDS if counts.get(i, 0) * 2 < n]
    report.figures["frames"] = n
    report.figures["ids_found"] = sorted(i for i, c in counts.items() if c)
    report.figures["found_in_frames"] = {str(i): c for i, c in counts.items()}
    found_text = ", ".join(f"ID{i} {c}/{n}" for i, c in counts.items())
    if not report.check("markers found", not missing,
                        found_text + (f"; ID{', ID'.join(map(str, missing))} missing in most frames: uncover it, "
                                      "light it evenly, check the dictionary" if missing else "")):
        _save_picture(images[0].color, surveys[0], report, picture, spacing_tol_mm)
        return report

    sharp = {i: float(np.mean([s.sharpness[i] for s in surveys if i in s.sharpness])) for i in counts if counts[i]}
    worst = min(sharp, key=sharp.get)  # type: ignore[arg-type]
    report.figures["sharpness"] = {str(i): round(v, 3) for i, v in sharp.items()}
    report.check("corner sharpness", sharp[worst] >= MIN_SHARPNESS,
                 f"lowest ID{worst} {sharp[worst]:.2f} (≥ {MIN_SHARPNESS} needed; low means out of focus, motion "
                 "blur or glare)")
    if n > 1:
        jitter = {i: float(np.max(np.std([s.corners_px[i] for s in surveys if i in s.corners_px], axis=0)))
                  for i in counts if counts[i] > 1}
        if jitter:
            wj = max(jitter, key=jitter.get)  # type: ignore[arg-type]
            report.figures["corner_jitter_px"] = {str(i): round(v, 3) for i, v in jitter.items()}
            report.check("corner stability", jitter[wj] <= MAX_JITTER_PX,
                         f"largest ID{wj} {jitter[wj]:.2f} px std over {n} frames (≤ {MAX_JITTER_PX}; more means "
                         "vibration, flicker or too little light)")
    reproj = [s.pose.reprojection_px for s in surveys if s.pose is not None]
    if reproj:
        report.figures["reprojection_px"] = round(float(np.mean(reproj)), 3)
        report.check("board pose reprojection", np.mean(reproj) <= MAX_REPROJECTION_PX,
                     f"{np.mean(reproj):.2f} px RMS over the corners (≤ {MAX_REPROJECTION_PX}; more means the "
                     "configured board does not match the markers as mounted)")

    measured = [s for s in surveys if s.plane is not None]
    if not report.check("depth around the markers", bool(measured),
                        f"table plane fitted in {len(measured)}/{n} frames" if measured else
                        "no valid depth around the markers: check the depth stream and the camera distance"):
        _save_picture(images[0].color, surveys[0], report, picture, spacing_tol_mm)
        return report
    spacing = {}
    for a, b in spacing_pairs(board):
        values = [s.distance_mm(a, b) for s in measured if a in s.centres_mm and b in s.centres_mm]
        if values:
            conf = float(np.linalg.norm(board.centre_mm(a) - board.centre_mm(b)))
            m = float(np.mean(values))
            spacing[f"{a}-{b}"] = {"measured": round(m, 2), "configured": round(conf, 2), "error": round(m - conf, 2)}
    report.figures["spacing_mm"] = spacing
    worst_pair = max(spacing, key=lambda k: abs(spacing[k]["error"]))
    w = spacing[worst_pair]
    sides = ", ".join(f"{k} {v['measured']:.1f}" for k, v in spacing.items())
    report.check("marker spacing", abs(w["error"]) <= spacing_tol_mm,
                 f"{sides} mm measured; worst {worst_pair}: {w['measured']:.1f} vs configured {w['configured']:.1f} "
                 f"mm ({w['error']:+.1f}, ≤ ±{spacing_tol_mm:g} allowed)"
                 + ("" if abs(w["error"]) <= spacing_tol_mm else
                    "; measure the board and correct [board.markers] (centre to centre)"))
    sizes = {i: float(np.mean([s.side_mm(i) for s in measured if i in s.corners_mm])) for i in counts if counts[i]}
    size = float(np.mean(list(sizes.values())))
    report.figures["marker_size_mm"] = {"measured": round(size, 2), "configured": board.marker_size_mm,
                                        "per_marker": {str(i): round(v, 2) for i, v in sizes.items()}}
    report.check("marker size", abs(size - board.marker_size_mm) <= size_tol_mm,
                 f"{size:.1f} mm measured vs configured {board.marker_size_mm:g} mm (≤ ±{size_tol_mm:g}; the "
                 "black square's side, without the white border)")
    first = next(k for k, s in enumerate(surveys) if s.plane is not None)
    _save_picture(images[first].color, surveys[first], report, picture, spacing_tol_mm)
    return report


PICTURE_SCALE = 2
"""The picture is drawn at twice the camera resolution so that labels stay legible."""


def _save_picture(image: np.ndarray, s: Survey, report: StepReport, path: Path, spacing_tol_mm: float) -> None:
    """The frame with each marker, its ID and sharpness, and the measured centre distances along the sides."""
    k = PICTURE_SCALE
    image = cv2.resize(image, None, fx=k, fy=k, interpolation=cv2.INTER_LINEAR)

    def px(p: np.ndarray) -> np.ndarray:
        return np.asarray(p, np.float64) * k + (k - 1) / 2

    for key, v in report.figures.get("spacing_mm", {}).items():
        a, b = (int(x) for x in key.split("-"))
        if {a, b} in ({0, 3}, {1, 2}):
            continue  # the diagonals would cross the picture; they are in the report
        color = GREEN if abs(v["error"]) <= spacing_tol_mm else RED
        pa, pb = px(s.centres_px[a]), px(s.centres_px[b])
        cv2.line(image, tuple(int(c) for c in np.rint(pa)), tuple(int(c) for c in np.rint(pb)), color, 2, cv2.LINE_AA)
        mid = np.rint((pa + pb) / 2 + (8, -8)).astype(int)
        put_label(image, f"{v['measured']:.1f} mm (config {v['configured']:.0f})", (int(mid[0]), int(mid[1])), color,
                  0.55)
    for i, quad in s.corners_px.items():
        q = px(quad)
        cv2.polylines(image, [np.rint(q * 16).astype(np.int32)], True, GREEN, 2, cv2.LINE_AA, shift=4)
        cv2.drawMarker(image, tuple(int(c) for c in np.rint(px(s.centres_px[i]))), GREEN, cv2.MARKER_CROSS, 12, 1,
                       cv2.LINE_AA)
        put_label(image, f"ID{i} sharpness {s.sharpness[i]:.2f}", (int(q[:, 0].min()) - 20, int(q[:, 1].min()) - 10),
                  GREEN, 0.5)
    put_label(image, f"calibrate markers: {'PASS' if report.ok else 'FAIL'}", (12, 30), GREEN if report.ok else RED,
              0.8)
    write_png_atomic(path, image)
    report.written.append(str(path))
