"""Colour dropout in training (``binpick train --colour-dropout``): a tiny run learns with every image made
colour-blind, the card records the switch, and a model without the height channel refuses it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from daemon.detect.model_card import card_path, load_card
from tools.synth.generate import generate

torch = pytest.importorskip("torch", reason="the train extra (PyTorch) is not installed")

from tools.cli import main as cli  # noqa: E402


def _train(monkeypatch: pytest.MonkeyPatch, data: Path, out: Path, *extra: str) -> int:
    """``binpick train`` with the tiny recipe (a width-8 model, 12 epochs of 4 steps, one thread), its command
    line in ``sys.argv`` as the console script has it."""
    argv = ["train", "--data", str(data), "--out", str(out), "--width", "8", "--epochs", "12", "--batch-size", "4",
            "--lr", "3e-3", "--seed", "1", "--threads", "1", *extra]
    monkeypatch.setattr(sys, "argv", ["binpick", *argv])
    return cli(argv)


@pytest.mark.slow
def test_a_tiny_run_with_every_image_colour_blind_lowers_the_loss_and_its_card_says_so(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = tmp_path / "data"
    generate(data, 16, seed=5, preset="paper", progress=False)
    run = tmp_path / "run"
    assert _train(monkeypatch, data, run, "--height-channel", "--colour-dropout", "1") == 0
    history = json.loads((run / "history.json").read_text())
    assert len(history) == 12
    first, last = history[0], history[-1]
    assert last["train_conf"] + last["train_loc"] < 0.9 * (first["train_conf"] + first["train_loc"])
    assert last["val_conf"] + last["val_loc"] < first["val_conf"] + first["val_loc"]
    assert cli(["export", "--checkpoint", str(run / "last.pt"), "--out", str(tmp_path / "m")]) == 0
    card = load_card(card_path(tmp_path / "m.onnx"))
    assert card.input_channels == 4 and card.training["colour_dropout"] == 1.0
    assert "--colour-dropout 1" in card.training["command"]


def test_colour_dropout_needs_the_height_channel_and_a_probability(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    assert _train(monkeypatch, tmp_path / "none", tmp_path / "run", "--colour-dropout", "0.5") == 1
    assert "--colour-dropout needs --height-channel" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    with pytest.raises(SystemExit):
        _train(monkeypatch, tmp_path / "none", tmp_path / "run", "--height-channel", "--colour-dropout", "1.5")
    assert "--colour-dropout: expected a number in 0 .. 1, got '1.5'" in capsys.readouterr().err


def test_the_second_stage_makes_the_asked_share_of_its_crops_colour_blind(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from daemon.detect.model_card import ReboxCard
    from tools.train import rebox
    from tools.train.data import load_datasets

    generate(tmp_path, 4, seed=6, preset="paper", progress=False)
    samples = load_datasets([tmp_path], 300, with_height=True)[0]
    targets = [rebox.stack_targets(s.boxes, s.visible) for s in samples]
    calls = []

    def black(_rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
        calls.append(1)
        return np.zeros_like(image)

    monkeypatch.setattr(rebox, "colour_blind", black)
    card = ReboxCard(file="rebox.onnx", sha256="")
    for share, blind in ((0.0, 0), (1.0, 64)):
        calls.clear()
        x, t = rebox.crop_batch(np.random.default_rng(2), samples, targets, 64, card, colour_dropout=share)
        assert (len(calls) >= 64) == (share == 1.0) and (len(calls) == 0) == (share == 0.0)
        assert (x[:, :3].max(axis=(1, 2, 3)) == 0).sum() == blind
        assert (x[:, 3] > 0).any(axis=(1, 2)).all() and len(t) == 64  # the height channel is kept
