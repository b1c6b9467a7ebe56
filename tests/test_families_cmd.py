"""``binpick families``: one evaluation set per family of cells, one Markdown table."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest

from daemon.detect.model_card import card_path, load_card, write_card
from tools.cli import main as cli_main
from tools.families_cmd import family_sets, unseen_families
from tools.synth.presets import FAMILIES


def test_the_sets_are_the_paper_cell_and_each_family_that_differs_from_it() -> None:
    names = [s.name for s in family_sets()]
    assert names[0] == "paper" and len(names) == len(set(names))
    every = {f"{axis}={name}" for axis, families in FAMILIES.items() for name in families}
    assert {n for n in names[1:] if "+" not in n} <= every
    assert {"bin=black_esd", "light=dim", "pens=round_markers", "camera=oak_d_lite"} <= set(names)
    assert "bin=glossy_blue" not in names and "light=standard" not in names  # those are the paper cell
    dark = next(s for s in family_sets() if s.name == "bin=black_esd+light=dim")
    assert dict(dark.preset.families) == {"bin": ("black_esd",), "light": ("dim",)}


def test_the_table_is_written_for_the_sets_asked_and_the_sets_are_reused(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    model = _model_trained_on(tmp_path / "model", {"bin": ["glossy_blue", "grey_klt"], "light": ["standard"],
                                                   "distractors": ["none"]})
    table = tmp_path / "families.md"
    argv = ["families", "--data", str(tmp_path / "sets"), "--table", str(table), "--frames", "2", "--seed", "5",
            "--only", "paper", "--only", "bin=black_esd", "--workers", "1", "--model", str(model), "--update-card"]
    assert cli_main(argv) == 0
    metrics = load_card(card_path(model)).metrics
    assert {"paper/metric", "bin-black_esd/metric"} <= set(metrics)  # the model's card carries every set's figures
    assert metrics["bin-black_esd/metric"]["frames"] == 2
    rows = [ln for ln in table.read_text().splitlines() if ln.startswith("| ") and not ln.startswith("| set")]
    assert [r.split("|")[1].strip() for r in rows] == ["paper", "bin=black_esd"]
    assert [r.split("|")[2].strip() for r in rows] == ["none", "bin=black_esd"]  # what the model never saw
    for row in rows:
        cells = [c.strip() for c in row.split("|")[3:-1]]
        assert cells[0] == "2" and int(cells[1]) > 0 and 0.0 <= float(cells[2]) <= 1.0  # frames, pens, AP11
    frame = tmp_path / "sets" / "bin-black_esd" / "frames" / "000000.color.png"
    before = frame.stat().st_mtime_ns
    capsys.readouterr()
    assert cli_main(argv) == 0
    assert frame.stat().st_mtime_ns == before and "generating" not in capsys.readouterr().err


def _model_trained_on(folder: Path, families: dict[str, list[str]]) -> Path:
    """A copy of the shipped model whose card records these training families."""
    folder.mkdir()
    for f in Path("models").glob("binpick-pens*"):
        shutil.copy(f, folder / f.name)
    path = folder / "binpick-pens.int8.onnx"
    card = load_card(card_path(path))
    write_card(dataclasses.replace(card, training={**card.training, "families": families}), card_path(path))
    return path


def test_unseen_families_are_those_the_training_data_did_not_hold() -> None:
    trained = {"bin": ["glossy_blue"], "pens": ["ballpoints", "highlighters"]}
    assert unseen_families({"bin": ["glossy_blue"], "pens": ["highlighters"]}, trained) == "none"
    assert unseen_families({"bin": ["black_esd"], "pens": ["round_markers", "ballpoints"]},
                           trained) == "bin=black_esd, pens=round_markers"
    assert unseen_families({"camera": ["d435"]}, trained) == "camera=d435"
    assert unseen_families({"bin": ["black_esd"]}, None) == "–"  # the card does not say


def test_an_unknown_set_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["families", "--data", str(tmp_path), "--table", str(tmp_path / "t.md"),
                     "--only", "bin=velvet"]) == 2
    assert "unknown set 'bin=velvet'" in capsys.readouterr().err and not (tmp_path / "t.md").exists()
