"""``python -m tools.reliability.inject_camera [faults] --config FILE``: the daemon with camera faults injected.

The real daemon (``binpick run``: signals, logging, publishers, the capture thread's reconnects), except that the
replay camera is built with :class:`~daemon.camera.replay.ReplayFaults` — a disconnect every N frames, dropped
frames, frames without depth — which the configuration file does not expose.
"""

from __future__ import annotations

import argparse
import sys

import daemon.service
from daemon.camera.replay import ReplayCamera, ReplayFaults
from daemon.config import CameraConfig
from tools.cli import main as cli_main


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.reliability.inject_camera")
    parser.add_argument("--disconnect-after", type=int, help="disconnect after this many frames of each connection")
    parser.add_argument("--drop-every", type=int, help="skip every n-th frame")
    parser.add_argument("--missing-depth-every", type=int, help="every n-th frame without depth")
    args, run_args = parser.parse_known_args(argv)
    faults = ReplayFaults(disconnect_after=args.disconnect_after, drop_every=args.drop_every,
                          missing_depth_every=args.missing_depth_every)

    def make_camera(config: CameraConfig) -> ReplayCamera:
        r = config.replay
        return ReplayCamera(r.path, loop=r.loop, fps=r.fps, faults=faults)

    daemon.service.make_camera = make_camera  # type: ignore[assignment]  # the one seam the daemon offers
    return cli_main(["run", *run_args])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
