"""Train the second stage, which re-boxes each detection from its own crop (``binpick train-rebox``; ``[train]``).

Writes ``rebox.pt``, ``history.json`` and ``learning_curves.png`` into ``--out``; ``binpick export --rebox``
puts it beside a model and names it in the model's card.
"""

from __future__ import annotations

import argparse
import sys

from tools.cli import command_line, int_at_least, positive_float, probability


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, help="recordings with depth to train on")
    parser.add_argument("--val", nargs="*", default=[], help="validation recordings (default: the last 50 images)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--steps", type=int_at_least(1), default=3000, help="training steps (default 3000)")
    parser.add_argument("--batch-size", type=int_at_least(1), default=128, help="boxes per step")
    parser.add_argument("--lr", type=positive_float, default=2e-3, help="peak learning rate (one-cycle)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the drawn boxes and the weights")
    parser.add_argument("--threads", type=int_at_least(1), default=2, help="PyTorch threads")
    parser.add_argument("--colour-dropout", type=probability, default=0.0, metavar="P",
                        help="make this share of training crops colour-blind, as binpick train's option (default 0)")


def main(args: argparse.Namespace) -> int:
    try:
        from tools.train.rebox import ReboxConfig, train_rebox
    except ImportError as e:
        print(f"error: training needs the train extra (pip install '.[train]'): {e}", file=sys.stderr)
        return 1
    cfg = ReboxConfig(data=args.data, val=args.val, out=args.out, steps=args.steps, batch_size=args.batch_size,
                      lr=args.lr, seed=args.seed, threads=args.threads, colour_dropout=args.colour_dropout,
                      command=command_line("train-rebox"))
    try:
        train_rebox(cfg)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0
