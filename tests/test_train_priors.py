"""Prior sizes chosen at training (``binpick train --priors``): they reach the checkpoint, the exported graph and
its card (with the families its data held), and a malformed list is a usage error."""

from __future__ import annotations

import sys
from pathlib import Path

import onnxruntime as ort
import pytest

from daemon.detect.detector import Detector
from daemon.detect.model_card import card_path, load_card
from daemon.detect.priors import prior_count
from tools.synth.generate import generate

torch = pytest.importorskip("torch", reason="the train extra (PyTorch) is not installed")

from tools.cli import main as cli  # noqa: E402


def test_priors_for_narrow_parts_reach_the_exported_model_and_its_card(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = tmp_path / "data"
    generate(data, 6, seed=8, preset="paper", progress=False)
    argv = ["train", "--data", str(data), "--out", str(tmp_path / "run"), "--width", "8", "--epochs", "1",
            "--batch-size", "4", "--threads", "1", "--priors", "76x18,82x9", "106x25"]
    monkeypatch.setattr(sys, "argv", ["binpick", *argv])
    assert cli(argv) == 0
    assert cli(["export", "--checkpoint", str(tmp_path / "run" / "last.pt"), "--out", str(tmp_path / "m")]) == 0
    card = load_card(card_path(tmp_path / "m.onnx"))
    assert card.priors.sizes == (((76.0, 18.0), (82.0, 9.0)), ((106.0, 25.0),))
    assert card.priors.strides == (4, 8) and card.priors.angle_step_deg == 20.0
    outputs = {o.name: o.shape for o in ort.InferenceSession(str(tmp_path / "m.onnx")).get_outputs()}
    # 75² cells × 2 sizes + 38² cells × 1 size, 9 angles each
    assert outputs["loc"][1] == prior_count(card.priors) == (75 * 75 * 2 + 38 * 38) * 9
    assert len(Detector(tmp_path / "m.onnx").priors) == prior_count(card.priors)
    assert "--priors 76x18,82x9 106x25" in card.training["command"]
    # the paper cell's own families: the families table marks every other one as never trained on
    assert card.training["families"] == {"bin": ["glossy_blue"], "distractors": ["none"], "light": ["standard"]}


@pytest.mark.parametrize("priors, message", [
    (["76x18"], "expected 2 arguments"),
    (["76x18,9x82", "106x25"], "each size LxW needs L >= W > 0"),
    (["76by18", "106x25"], "expected sizes like 15x15,90x90"),
])
def test_a_malformed_prior_list_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                 priors: list[str], message: str) -> None:
    with pytest.raises(SystemExit) as e:
        cli(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--priors", *priors])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
