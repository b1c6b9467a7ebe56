"""``binpick report``: the results table holds the figures of the ``binpick eval`` / ``bench`` reports it is given."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tools.cli import main as cli_main
from tools.report_cmd import BEGIN, END

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def reports(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Real ``binpick eval`` and ``binpick bench`` reports of the shipped model on three generated frames."""
    folder = tmp_path_factory.mktemp("report")
    data = folder / "set"
    assert cli_main(["synth", "--out", str(data), "--frames", "3", "--seed", "7777", "--preset", "paper",
                     "--workers", "1"]) == 0
    assert cli_main(["eval", "--dataset", str(data), "--json", str(folder / "eval.json")]) == 0
    assert cli_main(["bench", "--dataset", str(data), "--json", str(folder / "bench.json"), "--frames", "8"]) == 0
    return folder / "eval.json", folder / "bench.json"


def _rows(text: str, first_cell: str) -> list[list[str]]:
    """The cells of the Markdown table rows whose first cell is ``first_cell``."""
    rows = [[c.strip() for c in line.split("|")[1:-1]] for line in text.splitlines() if line.startswith("| ")]
    return [r for r in rows if r[0] == first_cell]


def test_the_table_holds_the_figures_of_the_reports(reports: tuple[Path, Path], tmp_path: Path) -> None:
    eval_json, bench_json = reports
    out = tmp_path / "results.md"
    assert cli_main(["report", "--eval", f"tiny set={eval_json}", "--bench", f"int8 run={bench_json}",
                     "--out", str(out)]) == 0
    text = out.read_text()
    assert "Made by `make results`" in text and "`binpick report " in text  # the header names its command
    e: dict[str, Any] = json.loads(eval_json.read_text())
    pose, first = e["pose"], e["picks"]["first"]["position_error_mm"]
    assert _rows(text, "tiny set") == [[
        "tiny set", str(e["frames"]), str(e["objects"] - e["difficult"]),
        " / ".join(f"{e['ap11'][t]:.3f}" for t in ("0.1", "0.5", "0.7", "0.9")),
        " / ".join(f"{e['ap_all_point'][t]:.3f}" for t in ("0.5", "0.7")), str(e["never_found"]["0.5"]),
        f"{pose['position_error_mm']['mean']:.2f} / {pose['position_error_mm']['median']:.2f} / "
        f"{pose['position_error_mm']['max']:.1f}",
        f"{pose['axis_abs_error_mm']['h']:.2f}", f"{pose['orientation_error_deg']['mean']:.2f}",
        f"{pose['tilt_error_deg']['mean']:.2f} / {pose['tilt_error_deg_leaning']['mean']:.2f}",
        str(pose["swapped_90"]), f"{first['max']:.1f}"]]
    b: dict[str, Any] = json.loads(bench_json.read_text())
    (row,) = _rows(text, "int8 run")
    stages = b["stages_ms"]
    assert row[1:4] == [f"`{Path(b['model']).name}`", b["precision"], str(b["threads"])]
    assert row[5:10] == [f"{stages[s]['median']:.2f}" for s in ("markers", "warp", "infer", "decode_nms", "pose")]
    assert row[10] == f"{stages['total']['median']:.2f} / {stages['total']['p95']:.2f}"
    assert row[11] == f"{b['fps']:.1f}"


def test_a_report_whose_truth_has_no_tilt_shows_none(reports: tuple[Path, Path], tmp_path: Path) -> None:
    """An eval of labels without ``tilt_deg`` has no tilt errors: the column says so (–), it does not fail."""
    e: dict[str, Any] = json.loads(reports[0].read_text())
    for key in ("tilt_error_deg", "tilt_error_deg_leaning"):
        e["pose"].pop(key)
    untilted = tmp_path / "eval.json"
    untilted.write_text(json.dumps(e))
    out = tmp_path / "results.md"
    assert cli_main(["report", "--eval", f"flat={untilted}", "--out", str(out)]) == 0
    assert _rows(out.read_text(), "flat")[0][9] == "– / –"


def test_the_readme_gets_the_accuracy_table_between_its_markers(reports: tuple[Path, Path], tmp_path: Path) -> None:
    eval_json, _ = reports
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n\n{BEGIN}\n| stale | table |\n{END}\n\nafter\n")
    out = tmp_path / "results.md"
    assert cli_main(["report", "--eval", f"tiny={eval_json}", "--out", str(out), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("# title\n\nbefore\n\n") and text.endswith(f"{END}\n\nafter\n") and "stale" not in text
    block = text.split(BEGIN)[1].split(END)[0]
    assert _rows(block, "tiny") == _rows(out.read_text(), "tiny") != []


def test_a_report_without_a_figure_is_refused_naming_the_file_and_the_field(tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture[str]) -> None:
    broken = tmp_path / "eval.json"
    broken.write_text(json.dumps({"frames": 1, "objects": 2, "difficult": 0, "ap11": {}}))
    out = tmp_path / "results.md"
    assert cli_main(["report", "--eval", f"x={broken}", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{broken}: no ['ap11']['0.1']" in err
    assert not out.exists()
    readme = tmp_path / "README.md"
    readme.write_text("no markers here\n")
    good = tmp_path / "good.json"
    good.write_text("{}")
    assert cli_main(["report", "--eval", f"x={good}", "--out", str(out), "--readme", str(readme)]) == 2
    assert not out.exists() and readme.read_text() == "no markers here\n"


def test_the_readme_table_is_the_one_in_docs_results() -> None:
    """README.md carries the accuracy table that `make results` wrote to docs/results.md, not a hand-edited one."""
    readme = (ROOT / "README.md").read_text()
    block = readme.split(BEGIN)[1].split(END)[0].strip()
    assert block and block in (ROOT / "docs" / "results.md").read_text()
