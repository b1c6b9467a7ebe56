"""``binpick train --finetune``: a trained checkpoint's weights and model continued on real frames mixed with
generated ones (the real ones repeated), its refusals, leave-one-frame-out figures, and the whole loop on the
real D455 frame: labelled through the labeller's API, fine-tuned, exported and evaluated."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from helpers.labeller import copy_unlabelled, get_json, post, serving

from daemon.detect.model_card import card_path, load_card
from tools.synth.generate import generate

torch = pytest.importorskip("torch", reason="the train extra (PyTorch) is not installed")

from tools.cli import main as cli  # noqa: E402
from tools.train.trainer import TrainConfig, train  # noqa: E402


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three generated frames of the paper's cell."""
    data = tmp_path_factory.mktemp("gen") / "rec"
    generate(data, 3, seed=7, preset="paper", progress=False)
    return data


@pytest.fixture(scope="module")
def base(generated: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A width-8 height-channel model trained one epoch on the generated frames: the checkpoint to fine-tune."""
    out = tmp_path_factory.mktemp("base")
    train(TrainConfig(data=[str(generated)], val=[str(generated)], out=str(out), width=8, epochs=1, batch_size=4,
                      lr=3e-3, seed=1, threads=1, height_channel=True))
    return out / "last.pt"


def _train(monkeypatch: pytest.MonkeyPatch, *argv: str) -> int:
    """``binpick train ARGV`` with one thread, its command line in ``sys.argv`` as the console script has it."""
    args = ["train", "--threads", "1", "--batch-size", "4", *argv]
    monkeypatch.setattr(sys, "argv", ["binpick", *args])
    return cli(args)


def test_a_finetune_continues_the_checkpoints_model_on_repeated_real_frames(
        base: Path, generated: Path, real_scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    assert _train(monkeypatch, "--finetune", str(base), "--data", str(generated), str(real_scene), "--val",
                  str(generated), "--repeat-real", "3", "--epochs", "1", "--lr", "1e-9", "--out", str(run)) == 0
    assert "on 6 ROI images" in capsys.readouterr().out  # 3 generated + the real frame 3 times
    tuned, start = torch.load(run / "last.pt", weights_only=False), torch.load(base, weights_only=False)
    assert tuned["in_channels"] == 4 and tuned["classes"] == ["pen"] and tuned["width"] == 8  # the checkpoint's
    assert tuned["epoch"] == 1 and len(tuned["history"]) == 1  # a schedule of its own, not the base's continued
    learnt = [k for k in start["model"] if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    for name in learnt:  # at lr 1e-9, the weights are the checkpoint's (batch-norm statistics move regardless)
        torch.testing.assert_close(tuned["model"][name], start["model"][name], atol=1e-6, rtol=0)
    assert cli(["export", "--checkpoint", str(run / "last.pt"), "--out", str(tmp_path / "m")]) == 0
    training = load_card(card_path(tmp_path / "m.onnx")).training
    assert training["finetune"] == str(base) and training["repeat_real"] == 3
    assert training["data"] == [str(generated), str(real_scene)] and "--finetune" in training["command"]


def test_the_default_learning_rate_of_a_finetune_is_lower(base: Path, generated: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    assert _train(monkeypatch, "--finetune", str(base), "--data", str(generated), "--val", str(generated),
                  "--epochs", "1", "--out", str(tmp_path)) == 0
    assert torch.load(tmp_path / "last.pt", weights_only=False)["config"]["lr"] == 3e-4


def test_colour_dropout_takes_the_height_channel_of_the_checkpoint(base: Path, generated: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    assert _train(monkeypatch, "--finetune", str(base), "--data", str(generated), "--val", str(generated),
                  "--colour-dropout", "0.5", "--epochs", "1", "--out", str(tmp_path)) == 0
    assert torch.load(tmp_path / "last.pt", weights_only=False)["config"]["colour_dropout"] == 0.5


def _relabelled(src: Path, dst: Path, cls: str) -> Path:
    copy_unlabelled(src, dst, frames=())
    for path in (dst / "frames").glob("*.json"):
        meta = json.loads(path.read_text())
        meta["objects"][0]["class"] = cls
        path.write_text(json.dumps(meta))
    return dst


def test_a_checkpoint_that_does_not_fit_the_data_is_refused(
        base: Path, generated: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    bolts = _relabelled(generated, tmp_path / "bolts", "bolt")
    assert _train(monkeypatch, "--finetune", str(base), "--data", str(bolts), "--out", str(tmp_path / "a")) == 2
    assert f"--finetune {base}: its model detects pen; the data also labels bolt" in capsys.readouterr().err
    rbox = tmp_path / "set.rbox"
    rbox.mkdir()
    assert _train(monkeypatch, "--finetune", str(base), "--data", str(rbox), "--out", str(tmp_path / "b")) == 2
    assert f"takes the height channel, and {rbox} is no recording" in capsys.readouterr().err
    not_one = tmp_path / "notes.pt"
    not_one.write_text("not a checkpoint")
    assert _train(monkeypatch, "--finetune", str(not_one), "--data", str(generated), "--out", str(tmp_path)) == 2
    assert f"--finetune {not_one}: not a readable training checkpoint" in capsys.readouterr().err
    assert _train(monkeypatch, "--finetune", str(base), "--resume", str(base), "--data", str(generated),
                  "--out", str(tmp_path)) == 2
    assert "give one" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_leave_one_out_on_a_single_frame_says_there_is_nothing_to_train_on(
        base: Path, generated: Path, real_scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    assert _train(monkeypatch, "--finetune", str(base), "--data", str(generated), "--loo", str(real_scene),
                  "--out", str(tmp_path / "run")) == 2
    assert "1 labelled frame(s); leaving one out needs at least 2" in capsys.readouterr().err
    assert _train(monkeypatch, "--finetune", str(base), "--data", str(generated), "--loo", str(tmp_path / "none"),
                  "--out", str(tmp_path / "run")) == 2
    assert f"--loo {tmp_path / 'none'}" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_leave_one_out_holds_out_each_frame_and_reports_it(
        base: Path, generated: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """Three generated frames stand in for real ones: three folds, each evaluated on its own frame and trained on
    the others, never on the whole recording even where --data names it too."""
    real = tmp_path / "real"
    copy_unlabelled(generated, real, frames=())
    run = tmp_path / "run"
    assert _train(monkeypatch, "--finetune", str(base), "--data", str(generated), str(real), "--loo", str(real),
                  "--epochs", "1", "--out", str(run)) == 0
    summary = json.loads((run / "loo.json").read_text())
    assert [f["frame"] for f in summary["folds"]] == [0, 1, 2] and summary["frames"] == 3
    for f in summary["folds"]:
        report = json.loads((run / "loo" / f"frame_{f['frame']:06d}" / "eval.json").read_text())
        assert report["frames"] == 1 and f["objects"] == report["objects"] > 0
        assert f["ap11_50"] == report["ap11"]["0.5"]
        fold = run / "loo" / f"frame_{f['frame']:06d}"
        assert "objects" not in json.loads((fold / "train" / "frames" / f"{f['frame']:06d}.json").read_text())
        trained_on = torch.load(fold / "run" / "last.pt", weights_only=False)["config"]["data"]
        assert trained_on == [str(generated), str(fold / "train")]  # the held-out frame is not trained on
    assert summary["mean"]["ap11_50"] == pytest.approx(sum(f["ap11_50"] for f in summary["folds"]) / 3)
    out = capsys.readouterr().out
    assert "leave-one-frame-out frame 2 (" in out and "leave-one-frame-out mean over 3 held-out frames" in out
    final = torch.load(run / "last.pt", weights_only=False)["config"]
    assert final["data"] == [str(generated), str(real)]  # the model in --out trains on every frame, once


def test_the_whole_loop_on_the_real_frame(base: Path, generated: Path, real_scene: Path, tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Record (the D455 frame, its labels removed) → label through the labeller's API → fine-tune a few steps
    with generated frames → export → evaluate: the labels saved are the ones evaluated, the card says how."""
    real = tmp_path / "real"
    copy_unlabelled(real_scene, real, frames=(0,))
    with serving(real) as url:
        objects = get_json(url + "api/frames/0")["objects"]
        assert objects and get_json(url + "api/frames")["frames"] == [{"index": 0, "labelled": False}]
        status, answer = post(url + "api/frames/0", {"objects": objects})
    assert status == 200
    saved = json.loads((real / "frames" / "000000.json").read_text())["objects"]
    assert saved == answer["objects"]
    run = tmp_path / "run"
    assert _train(monkeypatch, "--finetune", str(base), "--data", str(generated), str(real), "--val", str(real),
                  "--repeat-real", "2", "--epochs", "2", "--out", str(run)) == 0
    # the labelled frame twice beside the 3 generated ones, with its height map (a frame without is left out)
    assert "on 5 ROI images, validating on 1" in capsys.readouterr().out
    model = tmp_path / "tuned"
    assert cli(["export", "--checkpoint", str(run / "last.pt"), "--out", str(model)]) == 0
    training = load_card(card_path(model.with_suffix(".onnx"))).training
    assert training["finetune"] == str(base) and training["data"] == [str(generated), str(real)]
    assert f"--finetune {base}" in training["command"] and "--repeat-real 2" in training["command"]
    report_path = tmp_path / "eval.json"
    assert cli(["eval", "--dataset", str(real), "--json", str(report_path), "--model",
                str(model.with_suffix(".onnx")), "--threads", "1"]) == 0
    report = json.loads(report_path.read_text())
    assert report["frames"] == 1 and report["objects"] == len(saved)  # the labels saved are the ones evaluated
    assert set(report["ap11"]) >= {"0.5", "0.7"} and report["model"].endswith("tuned.onnx")
