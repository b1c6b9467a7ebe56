"""Label a recording's frames in the browser (``binpick label DIR``): boxes pre-filled by a model, saved as the
frames' objects with the daemon's pose.

Serves the labeller page (:mod:`tools.labels.label_server`) on loopback until SIGINT or SIGTERM. The ROI and the
pre-filled boxes are the daemon's own perception, built from ``--config`` as ``binpick eval`` builds it; the
classes a box may take are the model card's.
"""

from __future__ import annotations

import argparse
import sys

from daemon.perception import Perception
from daemon.recording import Recording
from daemon.signals import Signals
from tools import pipeline_args
from tools.cli import int_at_least
from tools.labels.label_server import DEFAULT_HOST, DEFAULT_PORT, LabelServer
from tools.labels.labeller import Labeller


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``binpick label``."""
    parser.add_argument("dir", metavar="DIR", help="the recording to label (FORMATS.md §2); its frame JSONs are "
                                                   "rewritten in place as frames are saved")
    parser.add_argument("--bind", default=DEFAULT_HOST,
                        help=f"address to serve on (default {DEFAULT_HOST}: this machine only)")
    parser.add_argument("--port", type=_port, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: any free)")
    pipeline_args.add_arguments(parser, "the daemon configuration whose perception finds the ROI, pre-fills the "
                                        "boxes ([detector]) and poses the saved ones ([pose]) (default: the "
                                        "built-in defaults)")


def _port(text: str) -> int:
    """An argparse ``type``: a TCP port 0 .. 65535 (0: any free one)."""
    port = int_at_least(0)(text)
    if port > 65535:
        raise argparse.ArgumentTypeError(f"expected a port 0 .. 65535, got {text!r}")
    return port


def main(args: argparse.Namespace) -> int:
    """Open the recording, serve the page and wait for SIGINT / SIGTERM."""
    try:
        recording = Recording(args.dir)
        config = pipeline_args.with_options(pipeline_args.configured(args), args)
        perception = Perception.from_config(config, board=recording.info.board)
    except pipeline_args.STARTUP_ERRORS as e:
        return pipeline_args.startup_failure(e)
    if recording.info.roi_size_px != perception.size:
        print(f"error: {args.dir}: roi.size_px is {recording.info.roi_size_px}, but the model takes "
              f"{perception.size} px ROI images", file=sys.stderr)
        return 1
    signals = Signals().install()
    try:
        server = LabelServer(Labeller(recording, perception), args.bind, args.port).start()
    except OSError as e:
        print(f"error: cannot serve on {args.bind}:{args.port}: {e}", file=sys.stderr)
        return 1
    print(f"labelling {args.dir} ({len(recording)} frames) at {server.url}  (Ctrl+C to stop)", flush=True)
    signals.stop.wait()
    server.stop()
    return 0
