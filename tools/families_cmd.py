"""How a model does on each family of cells (``binpick families``): one evaluation set per family, one table.

Each set is the paper cell with one axis changed to one family (a black ESD bin, dim light, round markers, an
OAK-D Lite, …; ``binpick synth --help`` lists them), or several (:data:`COMBINATIONS`), generated with the same seed
for every set so that the sets differ only in their families, and evaluated with ``binpick eval``. Families a
model was not trained on are its held-out families: their rows measure transfer to cells it never saw. Sets
already generated (same frames and seed) are reused; the Markdown table is written atomically, with the command
that regenerates it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from daemon.atomic import write_bytes_atomic
from daemon.config import ConfigError, load_config
from daemon.detect.model_card import card_path, load_card
from tools.cli import command_line, int_at_least
from tools.cli import main as cli_main
from tools.report_cmd import cell
from tools.synth.generate import generate
from tools.synth.presets import FAMILIES, PRESETS, FamilyError, Preset, draw_families, frame_families, with_families

REFERENCE = "paper"
"""The set every family row changes one axis of."""
COMBINATIONS = (("bin=black_esd", "light=dim"), ("bin=grey_klt", "light=dim"),
                ("bin=black_esd", "light=dim", "pens=highlighters"))
"""Sets that change several axes at once: the dark bins under dim light, where colour says least, and there pens
of every colour (black on black among them)."""


@dataclass(frozen=True)
class FamilySet:
    """One evaluation set: its name (``paper``, ``AXIS=NAME`` or ``AXIS=NAME+AXIS=NAME``) and its preset."""

    name: str
    preset: Preset


def family_sets(only: list[str] | None = None) -> list[FamilySet]:
    """The paper set, then the paper cell with each family that differs from it (``only``: these names)."""
    paper = PRESETS[REFERENCE]
    out = [FamilySet(REFERENCE, paper)]
    for axis, names in FAMILIES.items():
        for name in names:
            preset = with_families(paper, {axis: [name]})
            drawn = draw_families(preset, np.random.default_rng([0, 0]))[0]
            if dataclasses.replace(drawn, families=(), name=paper.name) != paper:  # not the paper cell itself
                out.append(FamilySet(f"{axis}={name}", preset))
    for combination in COMBINATIONS:
        pairs = [c.split("=") for c in combination]
        out.append(FamilySet("+".join(combination), with_families(paper, {axis: [name] for axis, name in pairs})))
    if only:
        unknown = sorted(set(only) - {s.name for s in out})
        if unknown:
            raise FamilyError(f"unknown set {unknown[0]!r} (choose from {', '.join(s.name for s in out)})")
        out = [s for s in out if s.name in only]
    return out


def _folder(data: Path, fs: FamilySet) -> Path:
    return data / fs.name.replace("=", "-").replace("+", "_and_")


def _ready(folder: Path, frames: int, seed: int) -> bool:
    """A set generated before with this many frames and this seed (its first frame's metadata says)."""
    meta = folder / "frames" / "000000.json"
    if not meta.is_file() or len(list((folder / "frames").glob("*.json"))) != frames:
        return False
    return json.loads(meta.read_text()).get("synthetic", {}).get("seed") == seed


def unseen_families(shown: dict[str, list[str]], trained: dict[str, list[str]] | None) -> str:
    """The families a set shows that its model never trained on (``AXIS=NAME, …``; ``none``), or ``–`` when the
    model's card does not record its training families."""
    if trained is None:
        return "–"
    unseen = [f"{axis}={n}" for axis, names in shown.items() for n in names if n not in trained.get(axis, [])]
    return ", ".join(unseen) or "none"


def table_row(name: str, report: dict[str, Any], unseen: str = "–") -> str:
    """One Markdown row from a ``binpick eval`` report (FORMATS.md §3, with its optional ``picks`` block) and the
    set's families the model never trained on (:func:`unseen_families`)."""
    pose = report["pose"]
    pos = pose["position_error_mm"]
    picks = report.get("picks") or {}
    first = (picks.get("first") or {}).get("position_error_mm") or {}
    found = report["objects"] - report["difficult"]
    return (f"| {name} | {unseen} | {report['frames']} | {found} | {cell(report['ap11']['0.5'])} | "
            f"{cell(report['ap11']['0.7'])} | {cell(pos['mean'], 2)} / {cell(pos['p95'], 2)} / "
            f"{cell(pos['max'], 1)} | {cell(pose['orientation_error_deg']['mean'], 2)} | "
            f"{picks.get('frames_with_pick', '–')} | {cell(first.get('max'), 1)} |")


HEADER = ("| set | never trained on | frames | pens | AP11 @0.5 | AP11 @0.7 | position mean / p95 / max (mm) | "
          "yaw mean (°) | frames with a pick | first pick, max from a pen (mm) |\n" + "|---" * 10 + "|\n")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, help="folder for the evaluation sets (one per family)")
    parser.add_argument("--table", required=True, type=Path, help="the Markdown table to write")
    parser.add_argument("--frames", type=int_at_least(1), default=500,
                        help="frames per set (default 500: one pen is < 0.002 AP)")
    parser.add_argument("--seed", type=int, default=50000,
                        help="seed of every set (default 50000; never a training or validation seed)")
    parser.add_argument("--model", help="the model evaluated (default: binpick eval's)")
    parser.add_argument("--config", help="the daemon configuration whose pipeline is evaluated (binpick eval's)")
    parser.add_argument("--only", action="append", metavar="SET", help="only this set (paper, AXIS=NAME); repeatable")
    parser.add_argument("--workers", type=int_at_least(1), default=2, help="generator worker processes")
    parser.add_argument("--update-card", action="store_true",
                        help="record each set's figures in the model card (binpick eval --update-card)")


def main(args: argparse.Namespace) -> int:
    try:
        sets = family_sets(args.only)
        if args.config:  # before the sets are generated, which takes minutes
            load_config(args.config)
    except (FamilyError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    extra = [*(["--model", args.model] if args.model else []), *(["--config", args.config] if args.config else []),
             *(["--update-card"] if args.update_card else [])]
    rows, model = [], ""
    for fs in sets:
        folder = _folder(args.data, fs)
        if not _ready(folder, args.frames, args.seed):
            print(f"{fs.name}: generating {args.frames} frames", file=sys.stderr)
            generate(folder, args.frames, args.seed, preset=fs.preset, workers=args.workers)
        report_path = folder.with_name(folder.name + ".eval.json")
        print(f"{fs.name}: evaluating", file=sys.stderr)
        code = cli_main(["eval", "--dataset", str(folder), "--json", str(report_path), *extra])
        if code != 0:
            print(f"error: binpick eval failed on {folder} (exit {code})", file=sys.stderr)
            return code
        report = json.loads(report_path.read_text())
        model = report["model"]
        trained = load_card(card_path(Path(model))).training.get("families")
        shown = frame_families(json.loads((folder / "frames" / "000000.json").read_text())["synthetic"])
        rows.append(table_row(fs.name, report, unseen_families(shown, trained)))
    text = (f"<!-- Generated by `{command_line('families')}`; do not edit by hand. -->\n\n"
            f"Model `{model}`; seed {args.seed}, {args.frames} frames per set; each set is the `paper` cell with "
            f"one axis changed. AP11 cannot exceed 10/11 ≈ 0.909 unless every pen is found at some score "
            f"(FORMATS.md §3); pens: the non-difficult ones. Picks are the daemon's default rules' "
            f"(`binpick eval`'s `picks` block). *Never trained on*: the set's families that the model's training "
            f"data did not hold (its card's `training.families`), where the row measures transfer.\n\n"
            + HEADER + "\n".join(rows) + "\n")
    write_bytes_atomic(args.table, text.encode())
    print(f"table: {args.table}")
    return 0
