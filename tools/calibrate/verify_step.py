"""``calibrate verify``: a touch test of the whole chain camera → board → robot.

For each part it prints the pose in the board frame, in the robot base frame, and the TCP pose the example
URScript program would move to (the daemon's own conversion, daemon/publish/robot_frame.py), so the
technician can jog there and see the tip touch the top centre of the part.
"""

from __future__ import annotations

import math

import numpy as np

from daemon.calibration import load_calibration
from daemon.drift import MarkerState
from daemon.publish.robot_frame import base_yaw_rad, tcp_pose
from tools.calibrate.parts import find_parts, perception
from tools.calibrate.report import Prompter, StepReport
from tools.calibrate.source import Cell
from tools.calibrate.tcp import TcpReader

TOUCH_TOLERANCE_MM = 3.0


def run(cell: Cell, prompt: Prompter, *, frames: int, read_tcp: bool, host: str | None) -> StepReport:
    """Detect the parts, print their poses in both frames and the predicted TCP pose, run the touch test."""
    report = StepReport("verify", next_step="binpick calibrate repeatability")
    cal = load_calibration(cell.require_calibration_path())
    if not prompt.begin(
            report, "Place a part in the bin (alone for the first test), keep the arm out of the camera's view.",
            "Ready to detect it?"):
        return report
    per = perception(cell, cal)
    parts, located, check = [], False, None
    for frame in cell.read_frames(frames):
        parts, located, check = find_parts(per, frame)
        if parts:
            break
    if not report.check("markers", located, "ROI found" if located else "markers not found: run calibrate markers"):
        return report
    if check is not None:
        report.check("drift", check.state is MarkerState.OK,
                     f"markers within {check.max_shift_px:.1f} px of the baseline" if check.state is MarkerState.OK
                     else f"{check.state.name}: markers {check.moved} moved up to {check.max_shift_px:.1f} px: "
                          "camera or board bumped, recommission (markers, table, baseline, robot)")
    if not report.check("parts found", bool(parts), f"{len(parts)} part(s)" if parts else
                        "no part detected: place one in the bin, check the light and the model"):
        return report
    if not report.check("robot transform", cal.robot is not None,
                        "present" if cal.robot is not None else "missing: run calibrate robot first"):
        return report
    assert cal.robot is not None
    rows = []
    for k, part in enumerate(parts):
        x, y, h = (float(v) for v in part.position_mm)
        base = cal.robot.apply(np.array([[x, y, -h]]))[0]
        tcp = tcp_pose(cal.robot, (x, y, h), part.yaw_deg).tolist()
        yaw = base_yaw_rad(cal.robot, part.yaw_deg)
        rows.append({"part": k + 1, "board_mm": [round(x, 2), round(y, 2), round(h, 2)],
                     "yaw_board_deg": round(part.yaw_deg, 2), "base_mm": [round(float(v), 2) for v in base],
                     "yaw_base_deg": round(math.degrees(yaw), 2), "tcp_pose": [round(float(v), 5) for v in tcp],
                     "score": round(part.score, 3), "low_confidence": part.low_confidence})
        prompt.say(f"part {k + 1}: board ({x:.1f}, {y:.1f}, h {h:.1f}) mm yaw {part.yaw_deg:.1f}°; base "
                   f"({base[0]:.1f}, {base[1]:.1f}, {base[2]:.1f}) mm; TCP pose p[{', '.join(f'{v:.4f}' for v in tcp)}]"
                   f" (m, rad) score {part.score:.2f}" + (" LOW-CONFIDENCE height" if part.low_confidence else ""))
    report.figures["parts"] = rows
    prompt.say("Touch test: at low speed, jog the TCP to part 1's pose (approach from 100 mm above); the tip "
               "should touch the centre of its top surface, the jaws across it.")
    if read_tcp:
        if prompt.confirm("TCP at the part?"):
            reader = TcpReader(host or cell.config.rtde.host, cell.config.rtde.timeout_s)
            try:
                actual = reader.read_mm()
            finally:
                reader.close()
            predicted = np.array(rows[0]["tcp_pose"][:3]) * 1000.0
            off = float(np.linalg.norm(actual - predicted))
            report.figures["touch_offset_mm"] = round(off, 2)
            report.check("touch test", off <= TOUCH_TOLERANCE_MM,
                         f"TCP {off:.1f} mm from the predicted pick point (≤ {TOUCH_TOLERANCE_MM:g})")
    elif not prompt.assume_yes:
        touched = prompt.confirm("Did the tip touch the top centre of the part?")
        report.check("touch test", touched, "confirmed by the technician" if touched else
                     "not confirmed: check the TCP setting, re-teach the robot points, rerun calibrate table")
    return report
