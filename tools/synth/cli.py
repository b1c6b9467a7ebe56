"""Generate synthetic RGB-D bin scenes with ground truth (``binpick synth``), written as a recording.

Frames are ray-cast (camera, board with markers, bin on a wedge, stacked highlighters), with a stereo depth
noise model and randomised appearance; ``--preset paper`` resembles the reference cell.
"""

from __future__ import annotations

import argparse
import sys
import time

from daemon.config import ConfigError, load_config
from tools.synth.generate import generate
from tools.synth.presets import PRESETS


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output recording directory (created)")
    parser.add_argument("--frames", type=int, required=True, help="number of frames")
    parser.add_argument("--seed", type=int, required=True, help="dataset seed: frame i depends on (seed, i) only")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="scene ranges (default: paper)")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument("--config", help="take the board (markers, dictionary, size) and ROI size from this config")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    if args.frames < 1:
        print("error: --frames must be at least 1", file=sys.stderr)
        return 2
    board, roi = None, 300
    if args.config:
        try:
            cfg = load_config(args.config)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        board, roi = cfg.board, cfg.roi.size_px
    start = time.perf_counter()
    objects = generate(args.out, args.frames, args.seed, args.preset, board, workers=args.workers,
                       roi_size_px=roi, progress=not args.quiet)
    elapsed = time.perf_counter() - start
    print(f"wrote {args.frames} frames, {objects} objects to {args.out} in {elapsed:.1f} s "
          f"({args.frames / elapsed:.1f} frames/s with {args.workers} worker(s))")
    return 0
