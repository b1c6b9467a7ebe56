"""Export a trained checkpoint to ONNX (backbone + heads), fp32 and int8, each with its model card.

int8 is calibrated on ROI crops of ``--calib`` (a recording or ``.rbox`` set). Writes ``OUT.onnx`` +
``OUT.json`` (fp32) and ``OUT.int8.onnx`` + ``OUT.int8.json``. With ``--rebox`` (a ``binpick train-rebox``
checkpoint) also the second stage, ``OUT.rebox.onnx`` (fp32, used by both), named in both cards; without
``--checkpoint`` it is added to the cards already at ``OUT``. ``--part`` (the training data's part specs, one per
class) writes each class's sizes into the cards' ``parts``, for the pose.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from daemon.config import ConfigError
from daemon.detect.model_card import ModelError, ReboxCard, card_path, load_card, threshold_problem, write_card
from daemon.pose.sizes import PartSizes
from tools.synth.part_spec import PartSpec, load_part_specs

UNSURE_NMS_IOU = 0.4
"""The NMS IoU below the operating threshold unless told (the shipped model's; docs/design.md)."""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", help="a training checkpoint (last.pt); omit to add --rebox to the models "
                        "already at --out")
    parser.add_argument("--rebox", help="a second-stage checkpoint (binpick train-rebox: rebox.pt)")
    parser.add_argument("--out", required=True, help="output path without suffix, e.g. models/binpick-pens")
    parser.add_argument("--calib", nargs="*", default=[], help="ROI data for int8 calibration (omit: fp32 only)")
    parser.add_argument("--calib-images", type=int, default=128, help="calibration images (default 128)")
    parser.add_argument("--name", help="model name in the card (default: the output file name)")
    parser.add_argument("--part", action="append", default=[], metavar="FILE",
                        help="a part spec of the training data (repeat per class): its class's sizes go into the "
                             "card's parts, for the pose (default: none; [pose] in the configuration)")
    parser.add_argument("--score-threshold", type=float, default=0.5, help="operating confidence threshold")
    parser.add_argument("--nms-iou", type=float, default=0.3, help="rotated-NMS IoU threshold")
    parser.add_argument("--nms-iou-unsure", type=float,
                        help="rotated-NMS IoU threshold for boxes at or below the operating threshold (default: 0.4, "
                             "or --nms-iou if higher; equal to --nms-iou: one threshold for all)")


def main(args: argparse.Namespace) -> int:
    unsure = max(args.nms_iou, UNSURE_NMS_IOU) if args.nms_iou_unsure is None else args.nms_iou_unsure
    if problem := threshold_problem(args.score_threshold, args.nms_iou, unsure):
        print(f"error: --{problem[0].replace('_', '-')}: {problem[1]}", file=sys.stderr)
        return 2
    if args.checkpoint is None and args.rebox is None:
        print("error: give --checkpoint, --rebox or both", file=sys.stderr)
        return 2
    if args.part and args.checkpoint is None:
        print("error: --part describes the classes of a --checkpoint's model", file=sys.stderr)
        return 2
    try:
        specs = load_part_specs(args.part)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        from tools.train.data import load_datasets
        from tools.train.export import calibration_inputs, export_onnx, quantize_int8, write_model, write_rebox
        from tools.train.rebox import load_rebox
        from tools.train.trainer import load_checkpoint
    except ImportError as e:
        print(f"error: export needs the train extra (pip install '.[train]'): {e}", file=sys.stderr)
        return 1
    loaded: dict[str, Any] = {}
    for flag, kind, given, load in (("checkpoint", "training", args.checkpoint, load_checkpoint),
                                    ("rebox", "second-stage", args.rebox, load_rebox)):
        if given is None:
            continue
        if not Path(given).is_file():
            print(f"error: {given}: checkpoint not found", file=sys.stderr)
            return 1
        try:
            loaded[flag] = load(Path(given))
        except Exception as e:  # torch.load and the checkpoint's keys fail in many ways on a file that is not one
            print(f"error: --{flag} {given}: not a readable {kind} checkpoint ({type(e).__name__}: {e})",
                  file=sys.stderr)
            return 1
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def export_rebox() -> ReboxCard:
        return write_rebox(*loaded["rebox"], out.with_name(out.name + ".rebox.onnx"))

    if args.checkpoint is None:
        return _add_rebox(out, export_rebox)
    try:
        parts = card_parts(specs, args.part, list(loaded["checkpoint"][1]["classes"]))
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rebox = None
    if args.rebox:
        rebox = export_rebox()
        print(f"wrote {rebox.file} (second stage)")
    model, meta = loaded["checkpoint"]
    size = int(meta["priors"]["image_size"])
    name = args.name or out.name
    fp32 = out.with_suffix(".onnx")
    export_onnx(model, fp32, size)
    common = {"score_threshold": args.score_threshold, "nms_iou": args.nms_iou, "nms_iou_unsure": unsure,
              "rebox": rebox, "parts": parts}
    write_model(fp32, name=name, precision="fp32", meta=meta, **common)
    print(f"wrote {fp32} ({fp32.stat().st_size / 1e6:.1f} MB) and its card")
    if args.calib:
        samples, _ = load_datasets([Path(p) for p in args.calib], size, list(meta["classes"]),
                                   with_height=meta["in_channels"] == 4)
        int8 = out.with_name(out.name + ".int8.onnx")
        quantize_int8(fp32, int8, calibration_inputs(samples, args.calib_images))
        write_model(int8, name=f"{name}.int8", precision="int8", meta=meta, **common)
        print(f"wrote {int8} ({int8.stat().st_size / 1e6:.1f} MB) and its card")
    return 0


def card_parts(specs: Sequence[PartSpec], files: Sequence[str | Path], classes: list[str]) -> dict[str, PartSizes]:
    """The card's ``parts``: each spec's class → its sizes (:meth:`PartSpec.pose_sizes`); a spec whose class the
    model does not detect, or a second spec of one class, is refused naming its file."""
    parts: dict[str, PartSizes] = {}
    for spec, file in zip(specs, files, strict=True):
        if spec.cls not in classes:
            raise ConfigError(file, "part.class", f"{spec.cls!r} is none of the model's classes ({', '.join(classes)})")
        if spec.cls in parts:
            raise ConfigError(file, "part.class", f"a second spec of class {spec.cls!r}: give one spec per class")
        parts[spec.cls] = spec.pose_sizes()
    return parts


def _add_rebox(out: Path, export_rebox: Callable[[], ReboxCard]) -> int:
    """Export the second stage beside the models already at ``out`` and name it in their cards."""
    cards = [card_path(p) for p in (out.with_suffix(".onnx"), out.with_name(out.name + ".int8.onnx"))]
    cards = [c for c in cards if c.is_file()]
    if not cards:
        print(f"error: no model card at {out}.json or {out}.int8.json to add the second stage to", file=sys.stderr)
        return 1
    try:
        loaded = [load_card(c) for c in cards]
    except ModelError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    rebox = export_rebox()
    for c, card in zip(cards, loaded, strict=True):
        write_card(replace(card, rebox=rebox), c)
        print(f"added the second stage {rebox.file} to {c}")
    return 0
