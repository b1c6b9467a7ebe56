"""One exit-code rule for every subcommand and the daemon: 2 for a usage or configuration error (the command line or
the file must change), 1 for a runtime failure (missing data or model)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from helpers.env import PROJECT_ROOT

from tools.cli import build_parser
from tools.cli import main as binpick
from tools.synth.generate import generate

MODEL = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"
BROKEN = "[detector]\nthreads = 0\n"
"""A configuration every subcommand refuses at load: a value out of its range."""

Argv = Callable[[Path, Path, Path], list[str]]
"""(configuration, recording, scratch folder) → a command line that would otherwise run."""

WITH_CONFIG: dict[str, Argv] = {
    "eval": lambda c, r, t: ["eval", "--dataset", str(r), "--json", str(t / "e.json"), "--config", str(c)],
    "bench": lambda c, r, t: ["bench", "--dataset", str(r), "--json", str(t / "b.json"), "--frames", "1",
                              "--config", str(c)],
    "synth": lambda c, r, t: ["synth", "--out", str(t / "s"), "--frames", "1", "--seed", "1", "--quiet",
                              "--config", str(c)],
    "record": lambda c, r, t: ["record", "--config", str(c), "--out", str(t / "rec"), "--frames", "1"],
    "calibrate": lambda c, r, t: ["calibrate", "markers", "--config", str(c), "--recording", str(r),
                                  "--picture", str(t / "m.png")],
    "soak": lambda c, r, t: ["soak", "--config", str(c), "--json", str(t / "soak.json"), "--minutes", "0.01"],
    "families": lambda c, r, t: ["families", "--data", str(t / "f"), "--table", str(t / "t.md"), "--frames", "1",
                                 "--only", "paper", "--config", str(c)],
    "label": lambda c, r, t: ["label", str(r), "--port", "0", "--config", str(c)],
}
"""Every in-process subcommand with a ``--config`` option (``run`` starts the daemon: a subprocess below)."""


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exit") / "rec"
    generate(out, 1, seed=5, preset="paper", progress=False)
    return out


def _options(parser: argparse.ArgumentParser) -> set[str]:
    """Every option string of ``parser`` and of its subcommands, however deep."""
    found: set[str] = set()
    for action in parser._actions:
        found.update(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                found |= _options(sub)
    return found


def test_the_list_covers_every_subcommand_that_takes_a_configuration() -> None:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    taking = {name for name, p in sub.choices.items() if "--config" in _options(p)}
    assert taking == set(WITH_CONFIG) | {"run"}


@pytest.mark.parametrize("name", sorted(WITH_CONFIG))
def test_a_configuration_error_exits_2(name: str, recording: Path, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "broken.toml"
    config.write_text(BROKEN)
    assert binpick(WITH_CONFIG[name](config, recording, tmp_path)) == 2
    assert f"{config}: detector.threads" in capsys.readouterr().err
    assert not (tmp_path / "f").exists()  # families: refused before generating any set


def test_config_check_of_a_broken_file_exits_2(tmp_path: Path) -> None:
    config = tmp_path / "broken.toml"
    config.write_text(BROKEN)
    assert binpick(["config", "check", str(config)]) == 2


@pytest.mark.parametrize("entry", [["-m", "tools.cli", "run"], ["-m", "daemon"]],
                         ids=["binpick run", "python -m daemon"])
@pytest.mark.parametrize(("text", "code"), [(BROKEN, 2), ('[detector]\nmodel = "missing.onnx"\n', 1)],
                         ids=["broken configuration", "missing model"])
def test_the_daemon(entry: list[str], text: str, code: int, tmp_path: Path) -> None:
    config = tmp_path / "cell.toml"
    config.write_text(text + "[status]\nenabled = false\n")
    done = subprocess.run([sys.executable, *entry, "--config", str(config)], cwd=PROJECT_ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == code, done.stderr
    assert "cannot start" in done.stderr


@pytest.mark.parametrize("argv", [
    lambda r, t: ["eval", "--dataset", str(t / "missing"), "--json", str(t / "e.json")],
    lambda r, t: ["eval", "--dataset", str(r), "--json", str(t / "e.json"), "--model", str(t / "missing.onnx")],
    lambda r, t: ["bench", "--dataset", str(t / "missing"), "--json", str(t / "b.json"), "--model", str(MODEL)],
    lambda r, t: ["calibrate", "markers", "--recording", str(t / "missing"), "--picture", str(t / "m.png")],
    lambda r, t: ["dataset", "check", str(t / "missing")],
    lambda r, t: ["label", str(t / "missing"), "--port", "0"],
    lambda r, t: ["label", str(r), "--port", "0", "--model", str(t / "missing.onnx")],
], ids=["eval: no dataset", "eval: no model", "bench: no dataset", "calibrate: no recording", "dataset: none",
        "label: no recording", "label: no model"])
def test_a_runtime_failure_exits_1(argv: Callable[[Path, Path], list[str]], recording: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert binpick(argv(recording, tmp_path)) == 1
    assert "missing" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["eval", "--dataset", "d", "--json", "e.json", "--score-threshold", "1.5"],
    ["bench", "--dataset", "d", "--json", "b.json", "--threads", "65"],
    ["bench", "--dataset", "d", "--json", "b.json", "--nms-iou", "nan"],
], ids=["eval --score-threshold", "bench --threads", "bench --nms-iou"])
def test_detector_options_are_checked_as_the_configuration_checks_them(argv: list[str],
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        binpick(argv)
    assert info.value.code == 2
    assert "expected a" in capsys.readouterr().err


def test_unknown_fault_rows_are_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert binpick(["soak", "--faults", "no-such-row", "--json", str(tmp_path / "f.json")]) == 2
    assert "unknown rows ['no-such-row']" in capsys.readouterr().err
