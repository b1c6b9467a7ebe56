"""Generate synthetic RGB-D bin scenes with ground truth (``binpick synth``), written as a recording.

Frames are ray-cast (camera, board with markers, bin on a wedge, stacked pens), with a stereo depth noise model
and randomised appearance; ``--preset paper`` resembles the reference cell. ``--part FILE`` (repeatable) fills the
bins with parts of part specs instead of pens. ``--family`` and ``--exclude``
choose the families (bins, light, pens, cameras, distractors) a preset draws from.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

from daemon.config import ConfigError, load_config
from tools.cli import int_at_least
from tools.synth.generate import generate
from tools.synth.part_spec import load_part_specs
from tools.synth.presets import FAMILIES, PRESETS, FamilyError, with_families


def _families_help() -> str:
    lines = ["families (AXIS=NAME; `wide` draws one per axis and frame, each pen its kind among the pens ones):"]
    for axis, families in FAMILIES.items():
        lines.append(f"  {axis}:")
        lines += [f"    {name:<13} {fam.summary}" for name, fam in families.items()]
    lines += ["", "examples:",
              "  binpick synth --out data/train --frames 2000 --seed 1 --preset wide \\",
              "      --exclude bin=black_esd --exclude pens=round_markers      # a training set without them",
              "  binpick synth --out data/test_black --frames 500 --seed 2 --preset wide --family bin=black_esd",
              "  binpick synth --out data/p --frames 10 --seed 3 --family bin=black_esd --family pens=round_markers",
              "  binpick synth --out data/mixed --frames 2000 --seed 4 --preset wide \\",
              "      --part config/parts/pens.toml --part config/parts/aa-cell.toml   # part specs: docs/your-parts.md"]
    return "\n".join(lines)


def _selection(text: str) -> tuple[str, list[str]]:
    axis, sep, names = text.partition("=")
    if not sep or not axis or not names:
        raise argparse.ArgumentTypeError(f"expected AXIS=NAME[,NAME...], got {text!r}")
    return axis.strip(), [n.strip() for n in names.split(",") if n.strip()]


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _families_help()
    parser.add_argument("--out", required=True, help="output recording directory (created)")
    parser.add_argument("--frames", type=int, required=True, help="number of frames")
    parser.add_argument("--seed", type=int, required=True, help="dataset seed: frame i depends on (seed, i) only")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                        help="scene ranges (default: paper; wide: every family below)")
    parser.add_argument("--family", type=_selection, action="append", default=[], metavar="AXIS=NAME[,NAME]",
                        help="draw this axis only from these families (repeatable; on paper/random it replaces "
                             "that axis's ranges)")
    parser.add_argument("--exclude", type=_selection, action="append", default=[], metavar="AXIS=NAME[,NAME]",
                        help="never draw these families (repeatable)")
    parser.add_argument("--part", action="append", default=[], metavar="FILE",
                        help="fill the bins with parts of this part spec (TOML, docs/your-parts.md) instead of the "
                             "preset's pens; repeat to mix several in one bin (the preset keeps the cell)")
    parser.add_argument("--workers", type=int_at_least(1), default=1, help="parallel worker processes (default 1)")
    parser.add_argument("--config", help="take the board (markers, dictionary, size) and ROI size from this config")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _merge(pairs: list[tuple[str, list[str]]]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for axis, names in pairs:
        out.setdefault(axis, []).extend(names)
    return out


def main(args: argparse.Namespace) -> int:
    if args.frames < 1:
        print("error: --frames must be at least 1", file=sys.stderr)
        return 2
    try:
        preset = with_families(PRESETS[args.preset], _merge(args.family), _merge(args.exclude))
    except FamilyError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.part:
        try:
            preset = replace(preset, parts=load_part_specs(args.part))
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    board, roi = None, 300
    if args.config:
        try:
            cfg = load_config(args.config)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        board, roi = cfg.board, cfg.roi.size_px
    start = time.perf_counter()
    objects = generate(args.out, args.frames, args.seed, preset, board, workers=args.workers,
                       roi_size_px=roi, progress=not args.quiet)
    elapsed = time.perf_counter() - start
    print(f"wrote {args.frames} frames, {objects} objects to {args.out} in {elapsed:.1f} s "
          f"({args.frames / elapsed:.1f} frames/s with {args.workers} worker(s))")
    return 0
