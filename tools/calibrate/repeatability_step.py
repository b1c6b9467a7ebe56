"""``calibrate repeatability``: N frames of a static scene → the spread of each object's pose, i.e. the
accuracy budget of this cell at this camera distance (noise of depth, corners and detection together)."""

from __future__ import annotations

import numpy as np

from daemon.calibration import load_or_new_calibration
from tools.calibrate.parts import Part, find_parts, perception
from tools.calibrate.report import Prompter, StepReport
from tools.calibrate.source import Cell

MATCH_MM = 20.0
"""A detection belongs to an object if it is within this of the object's first position."""
MIN_SEEN_SHARE = 0.8


def _yaw_spread(yaws: np.ndarray) -> float:
    """RMS deviation of axis angles (deg, period 180) about their circular mean."""
    a = np.radians(yaws) * 2.0
    mean = np.arctan2(np.sin(a).mean(), np.cos(a).mean())
    d = np.degrees(np.angle(np.exp(1j * (a - mean)))) / 2.0
    return float(np.sqrt(np.mean(d ** 2)))


def run(cell: Cell, prompt: Prompter, *, frames: int, max_spread_mm: float, max_spread_deg: float) -> StepReport:
    """Detect over ``frames`` frames, track each object by position, report its spread."""
    report = StepReport("repeatability", next_step="binpick run --config FILE (first pick at reduced speed)")
    if not prompt.begin(
            report, "Put a few parts in the bin and touch nothing while the frames are taken.",
            f"Take {frames} frames?"):
        return report
    path = cell.calibration_path
    per = perception(cell, load_or_new_calibration(path) if path is not None else None)
    tracks: list[list[Part]] = []
    n = 0
    for frame in cell.read_frames(frames):
        parts, _, _ = find_parts(per, frame)
        n += 1
        for part in parts:
            near = [t for t in tracks if np.linalg.norm(t[0].position_mm - part.position_mm) < MATCH_MM]
            if near:
                near[0].append(part)
            else:
                tracks.append([part])
    steady = [t for t in tracks if len(t) >= MIN_SEEN_SHARE * n]
    report.figures["frames"] = n
    if not report.check("objects tracked", bool(steady),
                        f"{len(steady)} object(s) seen in ≥ {MIN_SEEN_SHARE:.0%} of {n} frames"
                        + (f", {len(tracks) - len(steady)} seen less often (flicker: check the light)"
                           if len(tracks) > len(steady) else "")):
        return report
    rows = []
    for k, t in enumerate(sorted(steady, key=lambda t: -t[0].position_mm[2])):
        pos = np.array([p.position_mm for p in t])
        mean = pos.mean(axis=0)
        rows.append({"object": k + 1, "seen": len(t), "mean_mm": [round(float(v), 2) for v in mean],
                     "std_mm": [round(float(v), 3) for v in pos.std(axis=0)],
                     "spread_mm": round(float(np.sqrt(np.mean(np.sum((pos - mean) ** 2, axis=1)))), 3),
                     "max_dev_mm": round(float(np.max(np.linalg.norm(pos - mean, axis=1))), 3),
                     "yaw_spread_deg": round(_yaw_spread(np.array([p.yaw_deg for p in t])), 3)})
        r = rows[-1]
        prompt.say(f"object {k + 1} at ({r['mean_mm'][0]:.0f}, {r['mean_mm'][1]:.0f}, h {r['mean_mm'][2]:.0f}) mm: "
                   f"seen {r['seen']}/{n}, spread {r['spread_mm']:.2f} mm RMS (max {r['max_dev_mm']:.2f}), yaw "
                   f"{r['yaw_spread_deg']:.2f}°")
    report.figures["objects"] = rows
    worst_mm = max(rows, key=lambda r: r["spread_mm"])
    worst_deg = max(rows, key=lambda r: r["yaw_spread_deg"])
    report.figures.update(max_spread_mm=worst_mm["spread_mm"], max_spread_deg=worst_deg["yaw_spread_deg"])
    report.check("position spread", worst_mm["spread_mm"] <= max_spread_mm,
                 f"largest object {worst_mm['object']}: {worst_mm['spread_mm']:.2f} mm RMS (≤ {max_spread_mm:g})")
    report.check("yaw spread", worst_deg["yaw_spread_deg"] <= max_spread_deg,
                 f"largest object {worst_deg['object']}: {worst_deg['yaw_spread_deg']:.2f}° RMS (≤ {max_spread_deg:g})")
    return report
