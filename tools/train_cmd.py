"""Train a DRBox-v2 detector on recordings and/or ``.rbox`` image sets (``binpick train``; needs ``[train]``).

Shows a progress bar per epoch, validates every epoch (loss, AP11 at ArIoU 0.5/0.7), writes checkpoints
(``last.pt``, ``best.pt``), ``history.json`` and ``learning_curves.png`` into ``--out``. ``--finetune`` continues
from a checkpoint's weights and model with a fresh schedule; ``--loo`` adds leave-one-frame-out figures on a
recording of a few labelled real frames.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from tools.cli import command_line, int_at_least, prior_sizes, probability
from tools.train.data import MIN_VISIBLE


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, help="recordings or .rbox image sets to train on")
    parser.add_argument("--val", nargs="*", default=[], help="validation sets (default: hold out 5 %% of --data)")
    parser.add_argument("--out", required=True, help="output folder for checkpoints and curves")
    parser.add_argument("--backbone", choices=("compact", "vgg16"), default="compact")
    parser.add_argument("--width", type=int, default=32, help="channel width of the compact backbone")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, help="peak learning rate (default 1e-3; 3e-4 with --finetune)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int_at_least(1), default=2, help="PyTorch threads")
    parser.add_argument("--angle-step", type=float, default=20.0, help="prior angle step in degrees")
    parser.add_argument("--priors", nargs=2, type=prior_sizes, metavar="LxW,...",
                        help="prior sizes in ROI px on stride 4, then on stride 8, e.g. 76x18,82x9 106x25 "
                             "(default: the shipped model's, 76x18 106x25)")
    parser.add_argument("--max-minutes", type=float, help="stop after the epoch that exceeds this budget")
    parser.add_argument("--min-visible", type=float, default=MIN_VISIBLE,
                        help=f"train objects at least this visible as positives, ignore the rest ({MIN_VISIBLE})")
    parser.add_argument("--background-below", type=float, default=0.0,
                        help="train objects less visible than this as background (default 0: ignore them all)")
    parser.add_argument("--height-channel", action="store_true",
                        help="also feed the ROI's height above the board (from depth; recordings only)")
    parser.add_argument("--colour-dropout", type=probability, default=0.0, metavar="P",
                        help="make this share of training images colour-blind (flat grey, greyscale, inverted, "
                             "contrast crushed or channels shuffled; the height map kept), so that the model finds "
                             "parts from height alone; needs --height-channel (default 0)")
    parser.add_argument("--quality-focal", action="store_true",
                        help="train each positive's score towards its box's ArIoU with the truth (quality focal loss)")
    parser.add_argument("--bf16", action="store_true",
                        help="run the network's forward pass in bfloat16: faster on CPUs with AVX-512 BF16 or AMX, "
                             "about 10x slower on others (emulated; docs/train-your-own-parts.md)")
    parser.add_argument("--resume", help="continue from a checkpoint (last.pt)")
    parser.add_argument("--finetune", metavar="CHECKPOINT",
                        help="fine-tune a trained checkpoint (runs/.../last.pt): its weights, priors, backbone, "
                             "channels and classes, a fresh schedule of --epochs at --lr")
    parser.add_argument("--repeat-real", type=int_at_least(1), default=1, metavar="N",
                        help="train each recorded (not generated) frame of --data N times per epoch (default 1)")
    parser.add_argument("--loo", metavar="RECORDING",
                        help="a recording of labelled real frames: first fine-tune once per frame on the others "
                             "(+ --data) and evaluate on it (leave-one-frame-out: printed, OUT/loo.json), then "
                             "train the model in --out on --data and all of it (whether or not --data names it)")


def main(args: argparse.Namespace) -> int:
    try:
        from daemon.detect.priors import PriorConfig
        from daemon.recording import RecordingError
        from tools.train.loo import labelled_frames, leave_one_out, summary_lines, without
        from tools.train.trainer import FINETUNE_LR, CheckpointMismatch, TrainConfig, train
    except ImportError as e:
        print(f"error: training needs the train extra (pip install '.[train]'): {e}", file=sys.stderr)
        return 1
    if not 0.0 <= args.background_below <= args.min_visible:
        print(f"error: --background-below must lie in 0 .. --min-visible ({args.min_visible}), got "
              f"{args.background_below}", file=sys.stderr)
        return 2
    if args.finetune and args.resume:
        print("error: --finetune starts a fresh schedule from a checkpoint, --resume continues one: give one",
              file=sys.stderr)
        return 2
    try:
        frames = labelled_frames(Path(args.loo)) if args.loo else []
    except RecordingError as e:
        print(f"error: --loo {e}", file=sys.stderr)
        return 2
    if args.loo and len(frames) < 2:
        print(f"error: --loo {args.loo}: {len(frames)} labelled frame(s); leaving one out needs at least 2, one to "
              "hold out and the others to fine-tune on (label more frames with binpick label)", file=sys.stderr)
        return 2
    lr = args.lr if args.lr is not None else FINETUNE_LR if args.finetune else 1e-3
    priors = (PriorConfig.shipped(args.angle_step) if args.priors is None
              else PriorConfig(sizes=tuple(args.priors), angle_step_deg=args.angle_step))
    cfg = TrainConfig(data=args.data, val=args.val, out=args.out, backbone=args.backbone, width=args.width,
                      priors=priors, epochs=args.epochs, batch_size=args.batch_size,
                      lr=lr, seed=args.seed, threads=args.threads, max_minutes=args.max_minutes,
                      min_visible=args.min_visible, background_below=args.background_below,
                      height_channel=args.height_channel, quality_focal=args.quality_focal,
                      colour_dropout=args.colour_dropout,
                      bf16=args.bf16, finetune=args.finetune or "", repeat_real=args.repeat_real,
                      command=command_line("train"))
    try:
        if args.loo:
            for line in summary_lines(leave_one_out(cfg, Path(args.loo))):
                print(f"leave-one-frame-out {line}")
            cfg = replace(cfg, data=[*without(cfg.data, Path(args.loo)), args.loo])
        train(cfg, resume=args.resume)
    except CheckpointMismatch as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0
