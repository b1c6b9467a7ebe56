"""``binpick eval`` per class: each class's AP and pose errors from its own detections and objects, label classes
mapped to the model card's, and objects of a class the model does not know counted as missed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers.env import PROJECT_ROOT

from daemon.detect.model_card import card_path, load_card
from daemon.pose.sizes import PartSizes
from tools.cli import main as cli
from tools.eval_cmd import class_ids
from tools.evaluation.ap import EvalFrame
from tools.evaluation.report import build_report, class_block, evaluate, per_class

MODEL = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"
PARTS = PROJECT_ROOT / "config" / "parts"


def _box(cx: float) -> list[float]:
    return [cx, 50.0, 40.0, 10.0, 0.0]


def _two_class_frame() -> EvalFrame:
    """Two pens (class 1), both found, one 3-4-0 mm off; two batteries (class 2), one found exactly, and a false
    battery far from everything, scored below the true one."""
    gt = np.array([_box(50.0), _box(100.0), _box(150.0), _box(200.0)])
    gt_pos = np.array([[10.0, 0.0, 5.0], [20.0, 0.0, 5.0], [30.0, 0.0, 5.0], [40.0, 0.0, 5.0]])
    det = np.array([_box(50.0), _box(100.0), _box(150.0), _box(260.0)])
    det_pos = gt_pos[[0, 1, 2, 3]] + [[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    return EvalFrame(det, np.array([0.9, 0.8, 0.7, 0.6]), gt, det_classes=np.array([1, 1, 2, 2]),
                     gt_classes=np.array([1, 1, 2, 2]), det_position_mm=det_pos, det_yaw_deg=np.zeros(4),
                     gt_position_mm=gt_pos, gt_yaw_deg=np.zeros(4))


def test_each_class_is_evaluated_on_its_own_detections_and_objects() -> None:
    frames = [_two_class_frame()]
    figures = {name: class_block(e) for name, e in per_class(frames, {1: "pen", 2: "battery"}).items()}
    assert list(figures) == ["pen", "battery"]
    pen, battery = figures["pen"], figures["battery"]
    assert (pen["objects"], pen["detections"], battery["objects"], battery["detections"]) == (2, 2, 2, 2)
    assert pen["ap11"]["0.5"] == pytest.approx(1.0)
    assert battery["ap11"]["0.5"] == pytest.approx(6 / 11)  # precision 1 up to recall 0.5, then none
    assert battery["never_found"]["0.5"] == 1 and pen["never_found"]["0.5"] == 0
    assert pen["pose"]["matched"] == 2 and pen["pose"]["position_error_mm"]["max"] == pytest.approx(5.0)
    assert battery["pose"]["matched"] == 1 and battery["pose"]["position_error_mm"]["max"] == 0.0
    whole = build_report(evaluate(frames), model="m", pose_method="metric")
    assert whole["ap11"]["0.5"] == pytest.approx((1.0 + 6 / 11) / 2)  # the §3 figure: the mean over classes


def test_a_class_without_detections_or_objects_reports_zero_and_nulls() -> None:
    figures = class_block(per_class([_two_class_frame()], {3: "bolt"})["bolt"])
    assert (figures["objects"], figures["detections"], figures["ap11"]["0.5"]) == (0, 0, 0.0)
    assert figures["pose"]["matched"] == 0 and figures["pose"]["position_error_mm"]["mean"] is None


def test_label_classes_take_the_cards_ids_and_an_unknown_one_a_class_of_its_own() -> None:
    classes = ["pen", "battery"]
    assert class_ids(["battery", "pen", "bolt", "battery", "bolt"], classes).tolist() == [2, 1, 3, 2, 3]
    assert classes == ["pen", "battery", "bolt"]
    assert class_ids([], classes).tolist() == []


@pytest.fixture(scope="module")
def mixed_bin(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two generated frames of pens and AA cells in one bin (``binpick synth --part … --part …``)."""
    out = tmp_path_factory.mktemp("mixed") / "rec"
    assert cli(["synth", "--out", str(out), "--frames", "2", "--seed", "5", "--quiet",
                "--part", str(PARTS / "pens.toml"), "--part", str(PARTS / "aa-cell.toml")]) == 0
    return out


def test_eval_of_a_mixed_bin_reports_each_class_and_counts_an_unknown_one_as_missed(
        mixed_bin: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The shipped model knows pens only: the batteries are a class of their own in the report, every one missed,
    and the §3 ``ap11`` is the mean of the two classes' APs."""
    labels = [o["class"] for f in sorted((mixed_bin / "frames").glob("*.json"))
              for o in json.loads(f.read_text())["objects"]]
    assert {"pen", "battery"} <= set(labels)
    out = tmp_path / "eval.json"
    assert cli(["eval", "--dataset", str(mixed_bin), "--json", str(out), "--model", str(MODEL)]) == 0
    report = json.loads(out.read_text())
    pen, battery = report["per_class"]["pen"], report["per_class"]["battery"]
    assert list(report["per_class"]) == ["pen", "battery"]
    assert (pen["objects"], battery["objects"]) == (labels.count("pen"), labels.count("battery"))
    assert battery["detections"] == 0 and battery["ap11"]["0.5"] == 0.0 and battery["pose"]["matched"] == 0
    assert battery["never_found"]["0.5"] == battery["objects"] - battery["difficult"]
    assert pen["ap11"]["0.5"] > 0.5 and pen["pose"]["matched"] > 0
    assert pen["detections"] == report["detections"]
    for t, ap in report["ap11"].items():
        assert ap == pytest.approx((pen["ap11"][t] + battery["ap11"][t]) / 2)
    assert "battery: not a class of the model, counted as missed" in capsys.readouterr().out


@pytest.fixture(scope="module")
def tiny_mixed(mixed_bin: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A width-8 model trained one epoch on the mixed bin (two classes), exported fp32 with both part specs."""
    pytest.importorskip("torch", reason="the train extra (PyTorch) is not installed")
    from tools.train.trainer import TrainConfig, train

    root = tmp_path_factory.mktemp("tiny-mixed")
    best = train(TrainConfig(data=[str(mixed_bin)], out=str(root / "run"), width=8, epochs=1, batch_size=2,
                             lr=3e-3, val_fraction=0.5, seed=1))
    assert cli(["export", "--checkpoint", str(best), "--out", str(root / "tiny"),
                "--part", str(PARTS / "pens.toml"), "--part", str(PARTS / "aa-cell.toml")]) == 0
    return root / "tiny.onnx"


def test_export_writes_each_classs_sizes_from_its_part_spec(tiny_mixed: Path) -> None:
    card = load_card(card_path(tiny_mixed))
    assert sorted(card.classes) == ["battery", "pen"]
    # pens.toml: body 88-94 + cap 36-42 mm long, 13-16 mm thick; aa-cell.toml: 48.5-49.5 + 1 mm, 14-14.5 mm across
    assert card.parts == {"pen": PartSizes(part_length_mm=130.0, part_thickness_mm=14.5, part_top_height_mm=14.5),
                          "battery": PartSizes(part_length_mm=50.0, part_thickness_mm=14.25,
                                               part_top_height_mm=14.25)}


def test_export_refuses_a_spec_of_a_class_the_model_does_not_detect(tiny_mixed: Path, tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    bolt = PARTS / "m8x40-hex-bolt.toml"
    best = tiny_mixed.parent / "run" / "best.pt"
    assert best.is_file()
    assert cli(["export", "--checkpoint", str(best), "--out", str(tmp_path / "m"), "--part", str(bolt)]) == 2
    err = capsys.readouterr().err
    assert f"{bolt}: part.class: 'bolt' is none of the model's classes" in err
    assert not (tmp_path / "m.onnx").exists()


def test_eval_on_a_two_class_model_reports_its_classes_in_the_cards_order(
        tiny_mixed: Path, mixed_bin: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    assert cli(["eval", "--dataset", str(mixed_bin), "--json", str(out), "--model", str(tiny_mixed)]) == 0
    report = json.loads(out.read_text())
    classes = load_card(card_path(tiny_mixed)).classes
    assert list(report["per_class"]) == classes
    blocks = [report["per_class"][c] for c in classes]
    assert sum(b["objects"] for b in blocks) == report["objects"]
    assert sum(b["detections"] for b in blocks) == report["detections"]
    for t, ap in report["ap11"].items():
        assert ap == pytest.approx(np.mean([b["ap11"][t] for b in blocks]))
