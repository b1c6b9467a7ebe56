"""Commission a cell step by step: ``binpick calibrate markers|table|baseline|robot|verify|repeatability``.

Each step works on the configured camera (``--config``) or a recording (``--recording``), asks before it acts
(``--yes`` answers for unattended runs), prints every check with PASS/FAIL and the reason, and what to do
next; ``--json OUT`` writes the same report for scripts. Steps that measure the cell update the calibration
file (``--calibration`` or ``[calibration] path``) atomically, the previous one kept as ``.bak``; send the
daemon SIGHUP (``systemctl reload binpick``) to use it. Exit codes: 0 pass, 1 a check failed or the step could
not run, 2 usage or configuration error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from daemon.calibration import CalibrationError
from daemon.config import ConfigError
from daemon.recording import RecordingError
from tools.calibrate.report import Prompter, StepReport
from tools.calibrate.source import Cell, StepError, open_cell
from tools.cli import int_at_least, positive_float

STEPS = {
    "markers": "detect the markers: IDs, sharpness, reprojection, spacing and size from depth; annotated picture",
    "table": "fit the table plane from the depth around the markers: camera height and tilt (stored)",
    "baseline": "store the marker positions averaged over N frames as the daemon's drift baseline",
    "robot": "board → robot-base transform from taught points (TCP read over RTDE, or typed); Kabsch fit",
    "verify": "pose of each part in board and robot frames and the predicted TCP pose, for a touch test",
    "repeatability": "N frames of a static scene → spread of each object's pose (mm, degrees)",
}
DEFAULT_FRAMES = {"markers": 5, "table": 10, "baseline": 10, "robot": 1, "verify": 1, "repeatability": 20}


def configure(parser: argparse.ArgumentParser) -> None:
    """One sub-parser per step, each with the common options."""
    parser.epilog = "exit codes: 0 pass, 1 a check failed or the step could not run, 2 usage or configuration error"
    steps = parser.add_subparsers(dest="step", metavar="STEP", required=True)
    for name, help_text in STEPS.items():
        p = steps.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--config", type=Path, metavar="FILE", help="the cell's TOML configuration (camera, board)")
        p.add_argument("--recording", type=Path, metavar="DIR", help="use this recording instead of the camera")
        p.add_argument("--calibration", type=Path, metavar="FILE",
                       help="calibration file to read/update (default: [calibration] path of the configuration)")
        p.add_argument("--frames", type=int_at_least(1), default=DEFAULT_FRAMES[name], metavar="N",
                       help=f"frames to use (default {DEFAULT_FRAMES[name]})")
        p.add_argument("--yes", action="store_true", help="answer every question with yes (unattended)")
        p.add_argument("--json", type=Path, metavar="OUT", help="also write the report as JSON")
        if name == "markers":
            p.add_argument("--picture", type=Path, default=Path("calibrate-markers.png"), metavar="PNG",
                           help="annotated picture (default calibrate-markers.png)")
            p.add_argument("--spacing-tolerance-mm", type=positive_float, default=10.0, metavar="MM",
                           help="largest allowed |measured − configured| centre distance (default 10)")
            p.add_argument("--size-tolerance-mm", type=positive_float, default=3.0, metavar="MM",
                           help="largest allowed |measured − configured| marker side (default 3)")
        if name == "robot":
            p.add_argument("--robot-host", metavar="HOST", help="robot controller address (default [rtde] host)")
            p.add_argument("--points", type=Path, metavar="JSON",
                           help='typed points instead of the robot: {"marker 0": [x, y, z], ...} base mm')
            p.add_argument("--max-residual-mm", type=positive_float, default=2.0, metavar="MM",
                           help="refuse a fit with a point farther than this from it (default 2)")
        if name == "verify":
            p.add_argument("--read-tcp", action="store_true",
                           help="after the touch test, read the TCP over RTDE and report its distance to the pick")
            p.add_argument("--robot-host", metavar="HOST", help="robot controller address (default [rtde] host)")
        if name == "repeatability":
            p.add_argument("--max-spread-mm", type=positive_float, default=3.0, metavar="MM",
                           help="largest allowed position spread (RMS about the mean) of an object (default 3)")
            p.add_argument("--max-spread-deg", type=positive_float, default=2.0, metavar="DEG",
                           help="largest allowed yaw spread of an object (default 2)")


def main(args: argparse.Namespace) -> int:
    """Run one step; print its report (and write it as JSON)."""
    prompt = Prompter(args.yes)
    try:
        cell = open_cell(args.config, args.recording, args.calibration)
    except (ConfigError, StepError) as e:  # the configuration, or no --config nor --recording
        print(f"error: {e}", file=sys.stderr)
        return 2
    except RecordingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"calibrate {args.step} on {cell.source}")
    try:
        report = _run(args, cell, prompt)
    except (StepError, CalibrationError, OSError) as e:
        report = StepReport(args.step)
        report.check("step ran", False, str(e))
    report.print()
    if args.json is not None:
        report.save_json(args.json)
    return 0 if report.ok else 1


def _run(args: argparse.Namespace, cell: Cell, prompt: Prompter) -> StepReport:
    from tools.calibrate import baseline_step, markers_step, repeatability_step, robot_step, table_step, verify_step

    if args.step == "markers":
        return markers_step.run(cell, prompt, frames=args.frames, picture=args.picture,
                                spacing_tol_mm=args.spacing_tolerance_mm, size_tol_mm=args.size_tolerance_mm)
    if args.step == "table":
        return table_step.run(cell, prompt, frames=args.frames)
    if args.step == "baseline":
        return baseline_step.run(cell, prompt, frames=args.frames)
    if args.step == "robot":
        return robot_step.run(cell, prompt, host=args.robot_host, points=args.points,
                              max_residual_mm=args.max_residual_mm)
    if args.step == "verify":
        return verify_step.run(cell, prompt, frames=args.frames, read_tcp=args.read_tcp,
                               host=args.robot_host)
    return repeatability_step.run(cell, prompt, frames=args.frames, max_spread_mm=args.max_spread_mm,
                                  max_spread_deg=args.max_spread_deg)
