"""``binpick priors``: prior count and matching cost per angle step on a labelled set (the paper's Table 1).

Reads the ground truth of a recording (FORMATS.md §2: rboxes scaled from its ``roi.size_px`` to the priors'
image size; objects with ``visible_fraction < 0.5`` are difficult and ignored in matching) or of a .rbox set
(labels taken as ROI pixels of the priors' image size, as ``binpick dataset roi`` writes them; no difficult
flag), then matches every image with :func:`daemon.detect.priors.match_priors` once per angle step. A row
gives the number of priors, the matching time for the set and per 1000 images (matching only, in this one
process, reading excluded), the mean number of positive priors per non-difficult GT, and the share of those
GTs whose best prior is below the threshold (positive only through the forced best-prior rule).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from daemon.atomic import write_json_atomic
from daemon.detect.priors import PriorConfig, make_priors, match_priors
from daemon.recording import Recording, RecordingError
from tools.cli import int_at_least, prior_sizes
from tools.labels.annotation import LabelError
from tools.labels.rbox_set import read_rbox_set

PRESETS = {"fork": PriorConfig.fork, "shipped": PriorConfig.shipped}

GroundTruth = list[tuple[np.ndarray, np.ndarray]]
"""Per image: rboxes ``(G, 5)`` in the priors' ROI pixels and difficult flags ``(G,)``."""


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``binpick priors``."""
    parser.add_argument("--dataset", type=Path, required=True, metavar="DIR",
                        help="recording directory with ground truth, or a .rbox image set")
    parser.add_argument("--angle-step", type=float, nargs="+", default=[10.0, 20.0, 30.0], metavar="DEG",
                        help="prior angle steps in degrees, one table row each (default: 10 20 30)")
    sizes = parser.add_mutually_exclusive_group()
    sizes.add_argument("--preset", choices=sorted(PRESETS), default="fork",
                       help="prior sizes: the authors' fork (15x15 and 90x90 on strides 4 and 8) or the shipped "
                            "model's (default: fork)")
    sizes.add_argument("--sizes", type=prior_sizes, metavar="LxW,...",
                       help="prior sizes in ROI px on every stride, e.g. 15x15,90x90 (instead of --preset)")
    parser.add_argument("--strides", type=int_at_least(1), nargs="+", metavar="S",
                        help="feature-map strides for --sizes (default: 4 8)")
    parser.add_argument("--frames", type=int_at_least(1), metavar="N", help="use only the first N labelled images")
    parser.add_argument("--threshold", type=float, default=0.5, help="ArIoU180 matching threshold (default: 0.5)")
    parser.add_argument("--json", type=Path, metavar="OUT", help="also write the table as JSON to OUT")


def main(args: argparse.Namespace) -> int:
    """Print the table (and write ``--json``); a problem is one ``error:`` line on stderr and exit code 2 (the
    options' priors) or 1 (the data set)."""
    try:
        configs = [_config(args, step) for step in args.angle_step]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        kind, labels = load_ground_truth(args.dataset, configs[0].image_size, args.frames)
    except (RecordingError, LabelError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if not labels:
        print(f"error: {args.dataset}: no labelled images", file=sys.stderr)
        return 1
    rows = [matching_row(cfg, labels, args.threshold) for cfg in configs]
    objects = sum(len(b) for b, _ in labels)
    difficult = int(sum(d.sum() for _, d in labels))
    cfg = configs[0]
    report: dict[str, Any] = {
        "dataset": str(args.dataset), "kind": kind, "images": len(labels), "objects": objects,
        "difficult": difficult, "threshold": args.threshold, "image_size": cfg.image_size,
        "strides": list(cfg.strides), "sizes": [[list(s) for s in level] for level in cfg.sizes], "rows": rows,
    }
    levels = "; ".join(f"stride {s}: " + ", ".join(f"{length:g}x{width:g}" for length, width in level)
                       for s, level in zip(cfg.strides, cfg.sizes, strict=True))
    print(f"dataset  {args.dataset} ({kind}): {len(labels)} images, {objects} objects, {difficult} difficult\n"
          f"priors   {args.preset if args.sizes is None else 'custom'}: {levels} (ROI {cfg.image_size} px); "
          f"ArIoU180 threshold {args.threshold:g}\n")
    print(f"{'angle step':>10}  {'priors':>9}  {'match (s)':>9}  {'s / 1000 images':>15}  {'positives / GT':>14}  "
          f"{f'best < {args.threshold:g}':>10}")
    for r in rows:
        print(f"{r['angle_step_deg']:>9g}°  {r['priors']:>9,}  {r['match_s']:>9.3f}  {r['s_per_1000_images']:>15.2f}  "
              f"{r['positives_per_gt']:>14.2f}  {100 * r['best_below_threshold']:>8.1f} %")
    if args.json is not None:
        write_json_atomic(args.json, report)
    return 0


def load_ground_truth(path: Path, image_size: int, frames: int | None = None) -> tuple[str, GroundTruth]:
    """``(kind, per-image ground truth)`` of a recording (``"recording"``) or a .rbox set (``"rbox-set"``)."""
    if (path / "recording.json").is_file():
        rec = Recording(path)
        scale = np.array([image_size / rec.info.roi_size_px] * 4 + [1.0])
        labels = []
        for i in rec.indices:
            objects = rec.read_meta(i).get("objects")
            if objects is not None:
                boxes = np.array([o.rbox for o in objects], dtype=np.float64).reshape(-1, 5) * scale
                labels.append((boxes, np.array([o.difficult for o in objects], dtype=bool)))
            if frames is not None and len(labels) >= frames:
                break
        return "recording", labels
    images = read_rbox_set(path).images[:frames]
    return "rbox-set", [(im.boxes, np.zeros(len(im.boxes), dtype=bool)) for im in images]


def matching_row(cfg: PriorConfig, labels: GroundTruth, threshold: float = 0.5) -> dict[str, Any]:
    """One table row: match every image of ``labels`` against ``cfg``'s priors, timing the matching alone."""
    priors = make_priors(cfg)
    match_priors(priors, np.zeros((0, 5)))  # the one-off layout check, which small sets would otherwise time
    seconds = 0.0
    positives = gts = below = 0
    for boxes, difficult in tqdm(labels, desc=f"match {cfg.angle_step_deg:g}°", unit="image", disable=None):
        start = time.perf_counter()
        matched, quality = match_priors(priors, boxes, threshold=threshold, ignore=difficult)
        seconds += time.perf_counter() - start
        pos = matched >= 0
        best = np.zeros(len(boxes))
        np.maximum.at(best, matched[pos], quality[pos])
        positives += int(pos.sum())
        gts += int((~difficult).sum())
        below += int((best[~difficult] < threshold).sum())
    return {"angle_step_deg": cfg.angle_step_deg, "priors": len(priors), "match_s": round(seconds, 4),
            "s_per_1000_images": round(seconds * 1000.0 / len(labels), 3),
            "positives_per_gt": round(positives / gts, 3) if gts else 0.0,
            "best_below_threshold": round(below / gts, 4) if gts else 0.0}


def _config(args: argparse.Namespace, step: float) -> PriorConfig:
    """The prior configuration of one row: ``--sizes`` on every ``--strides`` level, or the ``--preset``."""
    if args.sizes is None:
        if args.strides is not None:
            raise ValueError("--strides applies to --sizes; a --preset has its own strides")
        return PRESETS[args.preset](angle_step_deg=step)
    strides = tuple(args.strides or (4, 8))
    return PriorConfig(strides=strides, sizes=(args.sizes,) * len(strides), angle_step_deg=step)
