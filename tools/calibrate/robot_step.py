"""``calibrate robot``: the board → robot-base transform from points taught with the TCP.

The technician jogs the TCP tip onto each marker centre; the step reads the TCP position over RTDE (or takes
typed base coordinates) and fits a rigid transform (Kabsch). A fit with any point farther than the threshold
is refused, naming the point that disagrees most with the fit of the others, so it can be taught again.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from daemon.calibration import RobotTransform
from tools.calibrate.geometry import rigid_fit, rotation_angle_deg
from tools.calibrate.report import Prompter, StepReport
from tools.calibrate.source import Cell, StepError
from tools.calibrate.store import store
from tools.calibrate.tcp import TcpReader


def board_points(cell: Cell) -> dict[str, np.ndarray]:
    """Points to teach: every marker centre of the board, (x, y, 0) in the right-handed board frame (mm)."""
    return {f"marker {i}": np.array([*cell.board.centre_mm(i), 0.0]) for i in sorted(cell.board.markers)}


def _typed(text: str) -> np.ndarray | None:
    parts = text.replace(",", " ").split()
    if len(parts) != 3:
        return None
    try:
        return np.array([float(p) for p in parts])
    except ValueError:
        return None


def _from_file(path: Path, names: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise StepError(f"{path}: not a readable JSON points file ({e})") from None
    taught = {}
    for name, value in data.items():
        if name not in names:
            raise StepError(f"{path}: {name!r}: unknown point (expected one of: {', '.join(names)})")
        if not (isinstance(value, list) and len(value) == 3 and all(isinstance(v, int | float) for v in value)):
            raise StepError(f"{path}: {name!r}: expected [x, y, z] in base mm")
        taught[name] = np.asarray(value, np.float64)
    return taught


def _teach(cell: Cell, prompt: Prompter, names: dict[str, np.ndarray], host: str) -> dict[str, np.ndarray]:
    """Ask for each point in turn: Enter reads the TCP, 'x y z' is typed base mm, 's' skips."""
    reader = TcpReader(host, cell.config.rtde.timeout_s)
    taught: dict[str, np.ndarray] = {}
    try:
        for name, p in names.items():
            while True:
                answer = prompt.ask(f"Jog the TCP tip onto the centre of {name} (board {p[0]:.0f}, {p[1]:.0f} mm) "
                                    "and press Enter to read it (or type x y z in base mm, or s to skip):")
                if answer.lower() == "s":
                    break
                value = reader.read_mm() if answer == "" else _typed(answer)
                if value is None:
                    prompt.say("  expected Enter, three numbers (x y z mm) or s")
                    continue
                taught[name] = value
                prompt.say(f"  {name}: base ({value[0]:.2f}, {value[1]:.2f}, {value[2]:.2f}) mm")
                break
    finally:
        reader.close()
    return taught


def run(cell: Cell, prompt: Prompter, *, host: str | None, points: Path | None, max_residual_mm: float) -> StepReport:
    """Teach, fit, check, store."""
    report = StepReport("robot", next_step="binpick calibrate verify")
    names = board_points(cell)
    if points is not None:
        taught = _from_file(points, names)
    else:
        prompt.say("Mount a pointed tool (or set the TCP to the gripper's fingertip centre) and jog at low speed.")
        taught = _teach(cell, prompt, names, host or cell.config.rtde.host)
    if not report.check("points taught", len(taught) >= 3,
                        f"{len(taught)} of {len(names)} points ({', '.join(taught) or 'none'}); at least 3 needed, "
                        "4 recommended so that a bad point can be named"):
        return report
    order = list(taught)
    fit = rigid_fit(np.array([names[k] for k in order]), np.array([taught[k] for k in order]))
    worst = order[int(np.argmax(fit.loo_errors if len(order) >= 4 else fit.residuals))]
    report.figures.update(
        R=[[round(float(v), 8) for v in row] for row in fit.R], t_mm=[round(float(v), 3) for v in fit.t],
        rotation_deg=round(rotation_angle_deg(fit.R), 4), rms_mm=round(fit.rms, 4),
        points={k: {"board_mm": names[k].tolist(), "base_mm": [round(float(v), 3) for v in taught[k]],
                    "residual_mm": round(float(r), 4), "off_others_mm": round(float(e), 4)}
                for k, r, e in zip(order, fit.residuals, fit.loo_errors, strict=True)})
    residuals = ", ".join(f"{k} {r:.2f}" for k, r in zip(order, fit.residuals, strict=True))
    largest = float(fit.residuals.max())
    ok = report.check("fit residual", largest <= max_residual_mm,
                      f"per point: {residuals} mm (≤ {max_residual_mm:g} each)"
                      + ("" if largest <= max_residual_mm else
                         f"; refused: {worst} disagrees most ({fit.loo_errors[order.index(worst)]:.1f} mm from the "
                         "fit of the others): teach it again"))
    if ok:
        store(cell, report, 0, fit.rms, "mm",
              robot=RobotTransform(tuple(tuple(float(v) for v in row) for row in fit.R),  # type: ignore[arg-type]
                                   (float(fit.t[0]), float(fit.t[1]), float(fit.t[2])),
                                   tuple(float(r) for r in fit.residuals), tuple(order)))
    return report
