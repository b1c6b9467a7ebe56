"""The ``binpick`` console script: one entry point, one subcommand per tool.

Each subcommand lives in its own module exposing ``configure(parser)`` and ``main(args) -> int``; heavy
imports (PyTorch for training) stay inside those modules' functions so the runtime never loads them. ``run`` is
the daemon's own entry point (:mod:`daemon.run`, also ``python -m daemon``).

Every subcommand exits 0 on success, 2 on a usage or configuration error (the command line or the configuration
file must change: argparse's errors, :class:`UsageError`, ``ConfigError``) and 1 on a runtime failure (missing or
broken data, model, calibration, camera, network; a check that failed).
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys
from collections.abc import Callable, Collection

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("daemon.run", "run the daemon: camera → detector → pose → picks → publishers"),
    "config": ("tools.config_cmd", "check a configuration file"),
    "dataset": ("tools.dataset_cmd", "validate and summarise a recording, or warp it into a .rbox ROI set"),
    "synth": ("tools.synth.cli", "generate synthetic RGB-D bin scenes with ground truth"),
    "import": ("tools.labels.import_cmd", "convert roLabelImg / DOTA annotations into a .rbox image set"),
    "label": ("tools.labels.label_cmd", "label a recording's frames in the browser, boxes pre-filled by a model"),
    "priors": ("tools.priors_cmd", "count DRBox-v2 priors and time their matching per angle step (Table 1)"),
    "train": ("tools.train_cmd", "train a DRBox-v2 detector (needs the train extra)"),
    "train-rebox": ("tools.train_rebox_cmd", "train the second stage that re-boxes each detection (train extra)"),
    "export": ("tools.export_cmd", "export a checkpoint to ONNX fp32 + int8 with model cards (train extra)"),
    "eval": ("tools.eval_cmd", "evaluate a model on labelled data: AP11 (Table 2), pose errors (Table 3), plots"),
    "bench": ("tools.bench_cmd", "time the perception cycle per stage (FORMATS.md §4)"),
    "families": ("tools.families_cmd", "evaluate a model on one generated set per family of cells, as one table"),
    "report": ("tools.report_cmd", "render binpick eval / bench reports as the results table (docs/results.md)"),
    "demo": ("tools.demo", "generate a few paper-like scenes and an annotated preview of markers, ROI, ground truth"),
    "record": ("tools.record_cmd", "record the configured camera (OAK-D, RealSense or replay) into a recording"),
    "calibrate": ("tools.calibrate.cli", "commission a cell: markers, table, baseline, robot, verify, repeatability"),
    "soak": ("tools.reliability.cli", "reliability: soak the daemon, run the fault matrix (--faults), fuzz (--fuzz)"),
}


class UsageError(Exception):
    """A command line the subcommand refuses once parsed: exit 2 with the message, as argparse's own errors."""


def build_parser(configure: Collection[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser; only the subcommands in ``configure`` (all if None) import their module.

    Every subcommand is listed either way, so ``binpick --help`` imports nothing and one subcommand whose
    module fails to import does not break the others.
    """
    parser = argparse.ArgumentParser(prog="binpick", description="Edge appliance for robotic bin-picking.")
    parser.add_argument("--version", action="version", version=f"binpick {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        if configure is not None and name not in configure:
            sub.add_parser(name, help=help_text, description=help_text)
            continue
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip().splitlines()[0])
        mod.configure(p)
        p.set_defaults(_main=mod.main)
    return parser


def int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer >= ``minimum``, with a clear message otherwise."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        return value

    return parse


def command_line(name: str) -> str:
    """The ``binpick NAME …`` command this process runs, as recorded in checkpoints and model cards."""
    return f"binpick {name} " + shlex.join(sys.argv[2:])


def positive_float(text: str) -> float:
    """An argparse ``type``: a number > 0, with a clear message otherwise."""
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def probability(text: str) -> float:
    """An argparse ``type``: a number in 0 .. 1, with a clear message otherwise."""
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in 0 .. 1, got {text!r}")
    return value

def prior_sizes(text: str) -> tuple[tuple[float, float], ...]:
    """An argparse ``type``: parse ``15x15,90x90`` into ``((15, 15), (90, 90))``; each ``LxW`` with L >= W > 0."""
    try:
        pairs = (s.lower().split("x") for s in text.split(","))
        sizes = tuple((float(length), float(width)) for length, width in pairs)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected sizes like 15x15,90x90, got {text!r}") from None
    if not all(length >= width > 0 for length, width in sizes):
        raise argparse.ArgumentTypeError(f"each size LxW needs L >= W > 0, got {text!r}")
    return sizes


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the subcommand; returns the process exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)  # top-level options take no value
    args = build_parser(configure=[chosen] if chosen in COMMANDS else []).parse_args(argv)
    try:
        return int(args._main(args) or 0)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `binpick … | head`: the reader left, nothing more to say
        sys.stderr.close()
        return 0


def _version() -> str:
    from daemon import __version__

    return __version__


if __name__ == "__main__":
    sys.exit(main())

