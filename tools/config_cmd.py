"""Check a configuration file: ``binpick config check FILE``.

Exit codes: 0 the file is valid (a short summary goes to stdout); 2 the file cannot be used — missing,
unreadable, not TOML, or a key with a wrong value — with one line naming the file and the dotted key on stderr,
as the daemon exits on it at start; 2 also for a command-line usage error (argparse).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from daemon.config import Config, ConfigError, load_config
from daemon.detect.model_card import ModelError, card_path, load_card
from daemon.perception import check_roi_size, check_tuned_classes, config_sizes


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``config`` subcommands."""
    parser.epilog = "exit codes: 0 valid, 2 missing/unreadable/invalid file (one line on stderr, as the daemon at " \
                    "start) or usage error"
    sub = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    check = sub.add_parser("check", help="load and validate a configuration file, print a summary",
                           epilog=parser.epilog)
    check.add_argument("file", type=Path, metavar="FILE", help="the TOML configuration file")


def main(args: argparse.Namespace) -> int:
    """Run ``config check``."""
    try:
        config = load_config(args.file)
        _check_model_card(config)
    except (ConfigError, ModelError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{args.file}: OK")
    for line in summary(config):
        print(f"  {line}")
    return 0


def _check_model_card(config: Config) -> None:
    """``[roi] size_px``, the classes of ``[pose.tuning]`` and ``[pose.classes]`` and each class's grasp depth
    against the model card beside ``[detector] model``, where there is one (the daemon refuses a missing model at
    start; the summary says it is missing)."""
    path = card_path(config.detector.model)
    if config.detector.model.is_file() and path.is_file():
        card = load_card(path)
        check_roi_size(config.roi.size_px, card, config.detector.model)
        check_tuned_classes(config.pose.tuning, card, config.detector.model)
        config_sizes(config, card, config.detector.model)


def summary(config: Config) -> list[str]:
    """A few human-readable lines describing what ``config`` sets up."""
    cam = config.camera
    if cam.backend == "replay":
        r = cam.replay
        pacing = f"{r.fps:g} fps" if r.fps > 0 else "unpaced"
        found = "" if r.path.is_dir() else " (folder not found)"
        camera = f"camera: replay of {r.path}{found}, {'looping' if r.loop else 'once'}, {pacing}"
    else:
        device = cam.oak.device_id if cam.backend == "oak" else cam.realsense.serial
        stream = cam.oak if cam.backend == "oak" else cam.realsense
        camera = (f"camera: {cam.backend} {device or '(first device found)'}, "
                  f"{stream.width}x{stream.height} at {stream.fps} fps")
    b = config.board
    centres = ", ".join(f"{i}: ({x:g}, {y:g})" for i, (x, y) in sorted(b.markers.items()))
    d, m, st = config.detector, config.modbus, config.status
    model = f"detector: {d.model}" + ("" if d.model.is_file() else " (file not found)")
    lines = [
        camera,
        f"board: {b.dictionary}, markers {b.marker_size_mm:g} mm, centres (mm) {centres}",
        f"roi: {config.roi.size_px} x {config.roi.size_px} px",
        model,
        f"pose: {config.pose.method}; picking: {config.picking.order} first, min score {config.picking.min_score:g}",
        f"trigger: {config.trigger.mode}",
        f"status page: http://{st.bind}:{st.port}/" if st.enabled else "status page: off",
        (f"modbus: TCP {m.bind}:{m.port} unit {m.unit_id}" if m.enabled and m.tcp_enabled else "modbus: TCP off")
        + (f", RTU {m.rtu_device} {m.baud} {m.parity}" if m.enabled and m.rtu_enabled else ""),
        f"calibration: {config.calibration.path or 'none (uncommissioned: no drift check)'}",
    ]
    return lines
