"""The results table (``binpick report``): ``binpick eval`` and ``binpick bench`` reports rendered as docs/results.md.

Every figure comes from the JSON files named on the command line (FORMATS.md §3 and §4, with their optional
``picks``, ``precision`` and ``cpu`` fields), so the table says what those runs measured and nothing else; the
paper's published figures are the one fixed row, for reference. ``--readme`` also puts the accuracy table between
the README's ``results`` markers. ``make results`` runs the evaluations and then this command.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from daemon.atomic import write_bytes_atomic
from daemon.perception import STAGES
from tools.cli import command_line

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
"""The README lines between which ``--readme`` writes the accuracy table."""

PAPER_ROW = ("| paper (Jamzuri et al. 2023, published) | – | – | 0.740 / 0.586 / 0.571 / – | – | – | "
             "13.36 / – / 158.86 | 10.80 | 0.75 | – | – | – |")
"""The reference paper's Tables 2–3: AP at ArIoU 0.1 / 0.5 / 0.7; mean and max position, height, orientation error."""

ACCURACY_HEADER = ("| set | frames | pens | AP11 @ ArIoU 0.1 / 0.5 / 0.7 / 0.9 | all-point AP @ 0.5 / 0.7 | "
                   "never found @ 0.5 | position mean / median / max (mm) | height mean (mm) | yaw mean (°) | "
                   "tilt mean, all / leaning (°) | 90° swaps | first pick, max from a pen (mm) |\n"
                   "|---|---|---|---|---|---|---|---|---|---|---|---|\n")


class ReportError(Exception):
    """A report file that cannot be read, or lacks a field the table needs; the message names both."""


def cell(value: Any, digits: int = 3) -> str:
    """A number with ``digits`` decimals, or ``–`` for a statistic over nothing (``null``, FORMATS.md §3)."""
    return "–" if value is None else f"{value:.{digits}f}"


def _field(report: dict[str, Any], keys: tuple[str, ...], source: Path) -> Any:
    """``report[k0][k1]…``; a missing key is a :class:`ReportError` naming the field and the file."""
    value: Any = report
    for key in keys:
        if not isinstance(value, dict) or key not in value:
            field = "".join(f"[{k!r}]" for k in keys)
            raise ReportError(f"{source}: no {field} (is it a binpick eval / bench --json report?)")
        value = value[key]
    return value


def load_report(source: Path) -> dict[str, Any]:
    """One JSON report; a missing or malformed file is a :class:`ReportError` naming it."""
    try:
        report = json.loads(source.read_text())
    except (OSError, ValueError) as e:
        raise ReportError(f"{source}: cannot read a JSON report ({e})") from None
    if not isinstance(report, dict):
        raise ReportError(f"{source}: not a JSON object")
    return report


def accuracy_row(label: str, report: dict[str, Any], source: Path) -> str:
    """One row from a ``binpick eval`` report: detection (AP11), pose errors and the daemon's first picks."""
    def get(*keys: str) -> Any:
        return _field(report, keys, source)

    ap = " / ".join(cell(get("ap11", t)) for t in ("0.1", "0.5", "0.7", "0.9"))
    pos = " / ".join(cell(get("pose", "position_error_mm", s), d) for s, d in (("mean", 2), ("median", 2), ("max", 1)))
    first = ((report.get("picks") or {}).get("first") or {}).get("position_error_mm") or {}
    all_point = report.get("ap_all_point") or {}  # optional fields: "–" in reports written without them
    ap_all = " / ".join(cell(all_point.get(t)) for t in ("0.5", "0.7"))
    never = (report.get("never_found") or {}).get("0.5")
    tilt = " / ".join(cell((get("pose").get(k) or {}).get("mean"), 2)
                      for k in ("tilt_error_deg", "tilt_error_deg_leaning"))  # – where the truth has no tilt
    return (f"| {label} | {get('frames')} | {get('objects') - get('difficult')} | {ap} | {ap_all} | "
            f"{'–' if never is None else never} | {pos} | "
            f"{cell(get('pose', 'axis_abs_error_mm', 'h'), 2)} | "
            f"{cell(get('pose', 'orientation_error_deg', 'mean'), 2)} | {tilt} | {get('pose', 'swapped_90')} | "
            f"{cell(first.get('max'), 1)} |")


def speed_row(label: str, report: dict[str, Any], source: Path) -> str:
    """One row from a ``binpick bench`` report: the model, where it ran, each stage's median, the whole cycle."""
    def get(*keys: str) -> Any:
        return _field(report, keys, source)

    cpu = report.get("cpu") or {}
    cpu_text = f"{cpu['model']} ({'VNNI' if cpu.get('vnni') else 'no VNNI'})" if "model" in cpu else "–"
    stages = " | ".join(cell(get("stages_ms", s, "median"), 2) for s in STAGES[:-1])
    return (f"| {label} | `{Path(get('model')).name}` | {report.get('precision', '–')} | {get('threads')} | "
            f"{cpu_text} | {stages} | {cell(get('stages_ms', 'total', 'median'), 2)} / "
            f"{cell(get('stages_ms', 'total', 'p95'), 2)} | {cell(get('fps'), 1)} | "
            f"{cell(report.get('prior_matching_s_per_1000_images'), 2)} |")


def speed_table(benches: list[tuple[str, dict[str, Any], Path]]) -> str:
    """One row per ``binpick bench`` report."""
    columns = ["run", "model", "precision", "threads", "CPU", *STAGES[:-1], "total median / p95", "fps",
               "prior matching (s / 1000 images)"]
    head = "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns) + "\n"
    return head + "\n".join(speed_row(*b) for b in benches) + "\n"


def accuracy_table(evals: list[tuple[str, dict[str, Any], Path]]) -> str:
    """The paper's row, then one row per ``binpick eval`` report."""
    return ACCURACY_HEADER + "\n".join([PAPER_ROW, *(accuracy_row(*e) for e in evals)]) + "\n"


def render(evals: list[tuple[str, dict[str, Any], Path]], benches: list[tuple[str, dict[str, Any], Path]],
           command: str) -> str:
    """docs/results.md: the command that made it, what each row ran, the accuracy table and the speed table."""
    table = accuracy_table(evals)
    runs = "\n".join(f"- {label}: `{Path(_field(r, ('model',), s)).name}`, pose method "
                     f"`{r.get('pose_method', 'metric')}`" for label, r, s in evals)
    text = (f"# Results\n\nMade by `make results`, which generates the sets, runs `binpick eval` and `binpick bench` "
            f"on them and then `{command}`. Do not edit by hand: regenerate.\n\n"
            f"## Accuracy (`binpick eval`)\n\nPens: the non-difficult ones (at least half visible). AP11 cannot "
            f"exceed 10/11 ≈ 0.909 unless every pen is found at some score (FORMATS.md §3); the all-point AP (VOC "
            f"2010+) charges a pen never found only its share of recall. Position: the pose "
            f"of each detection matched at ArIoU 0.5; first pick: the daemon's default pick rules' first pick per "
            f"frame, measured to the nearest labelled pen.\n\n{table}\n{runs}\n")
    if benches:
        text += (f"\n## Speed (`binpick bench`)\n\nMedian milliseconds per stage of the perception cycle "
                 f"(FORMATS.md §4), on the machine that ran `make results`.\n\n{speed_table(benches)}")
    return text


def with_table(readme: str, table: str, source: Path) -> str:
    """``readme`` with the lines between its results markers replaced by ``table``."""
    if readme.count(BEGIN) != 1 or readme.count(END) != 1 or readme.index(BEGIN) > readme.index(END):
        raise ReportError(f"{source}: needs one {BEGIN!r} line and, after it, one {END!r} line")
    head, rest = readme.split(BEGIN, 1)
    return head + BEGIN + "\n" + table + END + rest.split(END, 1)[1]


def _labelled(text: str) -> tuple[str, Path]:
    label, sep, path = text.partition("=")
    if not sep or not label.strip() or not path:
        raise argparse.ArgumentTypeError(f"expected LABEL=FILE, got {text!r}")
    return label.strip(), Path(path)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--eval", action="append", type=_labelled, required=True, metavar="LABEL=FILE",
                        help="a binpick eval --json report and its row's label; repeatable, rows in this order")
    parser.add_argument("--bench", action="append", type=_labelled, default=[], metavar="LABEL=FILE",
                        help="a binpick bench --json report and its row's label; repeatable")
    parser.add_argument("--out", required=True, type=Path, help="the Markdown file to write (docs/results.md)")
    parser.add_argument("--readme", type=Path,
                        help=f"also write the accuracy table into this file, between its {BEGIN} and {END} lines")


def main(args: argparse.Namespace) -> int:
    try:
        evals = [(label, load_report(path), path) for label, path in args.eval]
        benches = [(label, load_report(path), path) for label, path in args.bench]
        text = render(evals, benches, command_line("report"))
        readme = with_table(args.readme.read_text(), accuracy_table(evals), args.readme) if args.readme else None
    except OSError as e:
        print(f"error: {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_bytes_atomic(args.out, text.encode())
    print(f"results: {args.out}")
    if readme is not None:
        write_bytes_atomic(args.readme, readme.encode())
        print(f"table: {args.readme}")
    return 0
