"""Detector lifecycle: a tiny training run, export to ONNX fp32 + int8, the runtime's checks, decoding."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daemon.detect.detector import Detector
from daemon.detect.encoding import VARIANCES, encode
from daemon.detect.model_card import ModelError, card_path, load_card
from daemon.detect.postprocess import postprocess
from daemon.detect.priors import PriorConfig, make_priors, match_priors
from tools.synth.generate import generate

torch = pytest.importorskip("torch", reason="the train extra (PyTorch) is not installed")

from tools.cli import main as cli  # noqa: E402
from tools.train.trainer import TrainConfig, load_checkpoint, predict, train  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 12-frame recording, a width-8 model trained on it for 3 epochs, exported fp32 + int8."""
    root = tmp_path_factory.mktemp("detector")
    data = root / "data"
    generate(data, 12, seed=4, preset="paper", progress=False)
    cfg = TrainConfig(data=[str(data)], out=str(root / "run"), width=8, epochs=3, batch_size=4, lr=3e-3,
                      val_fraction=0.2, seed=1)
    best = train(cfg)
    assert cli(["export", "--checkpoint", str(best), "--out", str(root / "models" / "tiny"), "--calib", str(data),
                "--calib-images", "8"]) == 0
    return {"data": data, "run": root / "run", "best": best, "fp32": root / "models" / "tiny.onnx",
            "int8": root / "models" / "tiny.int8.onnx"}


@pytest.fixture(scope="module")
def tiny_height(tiny: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The tiny recipe with the height channel and the quality focal loss (as the shipped model), 2 epochs,
    exported fp32 + int8."""
    root = tmp_path_factory.mktemp("height")
    cfg = TrainConfig(data=[str(tiny["data"])], out=str(root / "run"), width=8, epochs=2, batch_size=4, lr=3e-3,
                      val_fraction=0.2, seed=1, height_channel=True, quality_focal=True)
    best = train(cfg)
    assert cli(["export", "--checkpoint", str(best), "--out", str(root / "models" / "tiny"), "--calib",
                str(tiny["data"]), "--calib-images", "8"]) == 0
    return {"best": best, "fp32": root / "models" / "tiny.onnx", "int8": root / "models" / "tiny.int8.onnx"}


@pytest.fixture(scope="module")
def tiny_rebox(tiny: dict[str, Path], tiny_height: dict[str, Path], tmp_path_factory: pytest.TempPathFactory
               ) -> dict[str, Path]:
    """A second stage trained 40 steps on the tiny recording and added to copies of the height models."""
    from tools.train.rebox import ReboxConfig, train_rebox

    root = tmp_path_factory.mktemp("rebox")
    ck = train_rebox(ReboxConfig(data=[str(tiny["data"])], out=str(root / "run"), steps=40, batch_size=32, seed=3))
    fp32, int8 = (_copy_model(tiny_height[k], root / "models") for k in ("fp32", "int8"))
    assert cli(["export", "--rebox", str(ck), "--out", str(root / "models" / "tiny")]) == 0
    return {"run": root / "run", "checkpoint": ck, "fp32": fp32, "int8": int8,
            "rebox": root / "models" / "tiny.rebox.onnx"}


def _roi_and_height(data: Path, index: int = 0) -> tuple[np.ndarray, np.ndarray]:
    from daemon.height_map import roi_height_map
    from daemon.markers import MarkerDetector, locate_roi, warp_roi
    from daemon.recording import Recording

    rec = Recording(data)
    frame = rec.read(rec.indices[index])
    view = locate_roi(MarkerDetector(rec.info.board), frame.color, frame.K, rec.info.camera.dist, 300)
    return warp_roi(frame.color, view.H, 300), roi_height_map(frame.depth, view.H, frame.K, view.pose, 300)


@pytest.mark.slow
def test_the_second_stage_trains_and_is_named_in_both_cards(tiny_rebox: dict[str, Path]) -> None:
    history = json.loads((tiny_rebox["run"] / "history.json").read_text())
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    assert (tiny_rebox["run"] / "learning_curves.png").stat().st_size > 5000
    cards = [load_card(card_path(tiny_rebox[k])) for k in ("fp32", "int8")]
    assert cards[0].rebox == cards[1].rebox and cards[0].rebox is not None
    assert cards[0].rebox.file == "tiny.rebox.onnx" and cards[0].rebox.training["steps"] == 40
    assert "binpick train-rebox" not in cards[0].training["command"]  # the first stage's provenance is kept


@pytest.mark.slow
def test_the_second_stage_runs_in_the_detector_as_in_pytorch(tiny: dict[str, Path],
                                                            tiny_rebox: dict[str, Path]) -> None:
    from daemon.detect.rebox import box_crops
    from daemon.perception import Perception
    from daemon.recording import Recording
    from tools.train.rebox import load_rebox

    roi, height = _roi_and_height(tiny["data"])
    det = Detector(tiny_rebox["fp32"], score_threshold=1e-4)  # a barely trained model
    assert det.reboxer is not None and det.needs_height
    first = det.decode(*det.infer(roi, height))
    assert len(first) > 0
    model, _ = load_rebox(tiny_rebox["checkpoint"])
    crops = box_crops(roi, height, first.boxes, det.reboxer.card)
    with torch.no_grad():
        expected = model(torch.from_numpy(crops)).numpy()
    np.testing.assert_allclose(det.reboxer.session.run(None, {"crops": crops})[0], expected, atol=1e-4)
    second = det.detect(roi, height)
    np.testing.assert_array_equal(second.scores, first.scores)  # re-boxing moves boxes, never rescores them
    assert np.abs(second.boxes - first.boxes).max() > 1e-3
    with pytest.raises(ValueError, match="second stage needs the ROI height map"):
        det.rebox(roi, None, first)
    rec = Recording(tiny["data"])
    frame = rec.read(rec.indices[0])
    cycle = Perception(rec.info.board, det).process(frame.color, frame.depth, frame.K, rec.info.camera.dist)
    assert len(cycle.detections) > 0 and cycle.timings_ms["infer"] > 0


@pytest.mark.slow
def test_a_colour_only_first_stage_takes_a_second_stage(tiny: dict[str, Path], tiny_rebox: dict[str, Path],
                                                        tmp_path: Path) -> None:
    """The height map goes to the second stage only: the colour network is run without it."""
    model = _copy_model(tiny["fp32"], tmp_path / "colour")
    assert cli(["export", "--rebox", str(tiny_rebox["checkpoint"]), "--out", str(tmp_path / "colour" / "tiny")]) == 0
    det = Detector(model, score_threshold=1e-4)
    assert not det.takes_height and det.needs_height
    roi, height = _roi_and_height(tiny["data"])
    got = det.detect(roi, height)
    expected = det.rebox(roi, height, det.decode(*det.infer(roi)))
    assert len(got) > 0
    np.testing.assert_array_equal(got.boxes, expected.boxes)


@pytest.mark.slow
def test_runtime_refuses_a_bad_second_stage(tiny_rebox: dict[str, Path], tmp_path: Path) -> None:
    model = _copy_model(tiny_rebox["fp32"], tmp_path / "a")
    with pytest.raises(ModelError, match=r"second-stage \(rebox\) model file missing"):
        Detector(model)
    data = bytearray(tiny_rebox["rebox"].read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "a" / "tiny.rebox.onnx").write_bytes(bytes(data))
    with pytest.raises(ModelError, match=r"rebox\.sha256"):
        Detector(model)
    (tmp_path / "a" / "tiny.rebox.onnx").write_bytes(tiny_rebox["rebox"].read_bytes())
    card = json.loads(card_path(model).read_text())
    card["rebox"]["crop_length_px"] = 96
    card_path(model).write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"are not \[N, 4, 40, 96\]"):
        Detector(model)


@pytest.mark.slow
def test_the_second_stage_can_be_left_out(tiny: dict[str, Path], tiny_rebox: dict[str, Path], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """``detector.second_stage = false`` (or ``--no-second-stage``) runs the first stage alone, and then does not
    need the second stage's file."""
    from daemon.config import load_config
    from daemon.detect.detector import detector_for

    model = _copy_model(tiny_rebox["fp32"], tmp_path / "a")  # without its second stage's file
    config = tmp_path / "binpick.toml"
    config.write_text(f'[detector]\nmodel = "{model}"\nscore_threshold = 0.0001\nsecond_stage = false\n')
    det = detector_for(load_config(config).detector)
    assert det.reboxer is None
    roi, height = _roi_and_height(tiny["data"])
    first, both = det.detect(roi, height), Detector(tiny_rebox["fp32"], score_threshold=1e-4).detect(roi, height)
    np.testing.assert_array_equal(first.scores, both.scores)
    assert np.abs(first.boxes - both.boxes).max() > 1e-3
    assert cli(["eval", "--dataset", str(tiny["data"]), "--model", str(model), "--json", str(tmp_path / "e.json"),
                "--no-second-stage", "--update-card"]) == 2
    assert "not with --no-second-stage" in capsys.readouterr().err


@pytest.mark.slow
def test_export_writes_both_stages_at_once(tiny_height: dict[str, Path], tiny_rebox: dict[str, Path],
                                           tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "both" / "m"
    assert cli(["export", "--checkpoint", str(tiny_height["best"]), "--rebox", str(tiny_rebox["checkpoint"]),
                "--out", str(out)]) == 0
    card = load_card(card_path(out.with_suffix(".onnx")))
    assert card.rebox is not None and (out.parent / card.rebox.file).is_file()
    Detector(out.with_suffix(".onnx"))
    assert cli(["export", "--rebox", str(tiny_rebox["checkpoint"]), "--out", str(tmp_path / "none" / "m")]) == 1
    assert "no model card at" in capsys.readouterr().err
    assert cli(["export", "--out", str(out)]) == 2
    before = {p.name: p.read_bytes() for p in out.parent.iterdir()}
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert cli(["export", "--rebox", str(tmp_path / "bad.pt"), "--out", str(out)]) == 1
    assert "--rebox" in (err := capsys.readouterr().err) and "not a readable second-stage checkpoint" in err
    assert cli(["export", "--checkpoint", str(tiny_rebox["checkpoint"]), "--out", str(out)]) == 1  # the wrong kind
    assert "not a readable training checkpoint (KeyError" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.parent.iterdir()} == before  # nothing written


@pytest.mark.slow
def test_height_channel_models_export_and_run_on_colour_and_depth(tiny: dict[str, Path],
                                                                  tiny_height: dict[str, Path]) -> None:
    from daemon.height_map import roi_height_map
    from daemon.markers import MarkerDetector, locate_roi, warp_roi
    from daemon.perception import Perception
    from daemon.recording import Recording

    rec = Recording(tiny["data"])
    frame = rec.read(rec.indices[0])
    view = locate_roi(MarkerDetector(rec.info.board), frame.color, frame.K, rec.info.camera.dist, 300)
    roi, height = warp_roi(frame.color, view.H, 300), roi_height_map(frame.depth, view.H, frame.K, view.pose, 300)
    model, meta = load_checkpoint(tiny_height["best"])
    assert meta["in_channels"] == 4
    fp32, int8 = Detector(tiny_height["fp32"], score_threshold=0.05), Detector(tiny_height["int8"])
    assert fp32.takes_height and int8.card.input_channels == 4 and "height" in int8.card.input_layout
    loc_t, conf_t = predict(model, roi, height)
    loc_o, conf_o = fp32.infer(roi, height)
    np.testing.assert_allclose(loc_o, loc_t, atol=1e-3)
    np.testing.assert_allclose(conf_o, conf_t, atol=1e-3)
    _, flat_c = fp32.infer(roi, np.zeros_like(height))
    assert np.abs(flat_c - conf_o).max() > 1e-3  # the height does reach the network
    with pytest.raises(ValueError, match="needs the ROI height map"):
        int8.infer(roi)
    with pytest.raises(ValueError, match="takes no height map"):
        Detector(tiny["fp32"]).infer(roi, height)
    # the perception cycle feeds the height map itself
    result = Perception(rec.info.board, fp32).process(frame.color, frame.depth, frame.K, rec.info.camera.dist)
    expected = fp32.decode(loc_o, conf_o)
    assert len(result.detections) == len(expected)
    np.testing.assert_allclose(result.detections.scores, expected.scores)


@pytest.mark.slow
def test_height_channel_cards_and_data_are_checked(tiny_height: dict[str, Path], tmp_path: Path) -> None:
    from tools.train.data import load_datasets

    _refused_with_card(tiny_height["fp32"], tmp_path / "a", "input_channels: expected 3", input_channels=5)
    _refused_with_card(tiny_height["fp32"], tmp_path / "b", r"input shape .* is not \[1, 3, 300, 300\]",
                       input_channels=3)
    (tmp_path / "set").mkdir()
    with pytest.raises(ValueError, match="has no depth"):
        load_datasets([tmp_path / "set"], 300, with_height=True)


@pytest.mark.slow
def test_training_lowers_the_loss_and_writes_its_records(tiny: dict[str, Path]) -> None:
    history = json.loads((tiny["run"] / "history.json").read_text())
    assert len(history) == 3
    first, last = history[0], history[-1]
    assert last["train_conf"] + last["train_loc"] < first["train_conf"] + first["train_loc"]
    assert (tiny["run"] / "learning_curves.png").stat().st_size > 5000
    assert (tiny["run"] / "last.pt").is_file() and tiny["best"].is_file()


@pytest.mark.slow
def test_best_checkpoint_is_the_epoch_of_the_best_all_point_ap(tiny: dict[str, Path]) -> None:
    history = json.loads((tiny["run"] / "history.json").read_text())
    assert all(0 <= h[f"val_ap{t}_all_point"] <= 1 for h in history for t in (50, 70))
    chosen = max(history, key=lambda h: h["val_ap50_all_point"] + h["val_ap70_all_point"])  # the first of ties
    _, meta = load_checkpoint(tiny["best"])
    assert meta["epoch"] == chosen["epoch"]


@pytest.mark.slow
def test_exported_models_load_and_match_pytorch(tiny: dict[str, Path]) -> None:
    model, _ = load_checkpoint(tiny["best"])
    roi = np.random.default_rng(0).integers(0, 255, (300, 300, 3), dtype=np.uint8)
    loc_t, conf_t = predict(model, roi)
    fp32, int8 = Detector(tiny["fp32"]), Detector(tiny["int8"])
    loc_o, conf_o = fp32.infer(roi)
    np.testing.assert_allclose(loc_o, loc_t, atol=1e-3)
    np.testing.assert_allclose(conf_o, conf_t, atol=1e-3)
    assert int8.card.precision == "int8" and fp32.card.precision == "fp32"
    import onnx

    graph = onnx.load(str(tiny["int8"])).graph
    assert sum(n.op_type == "QuantizeLinear" for n in graph.node) > 5
    weights = [i for i in graph.initializer if len(i.dims) == 4 and i.dims[0] > 1]  # not the (1, C, 1, 1) mean
    assert weights and all(w.data_type == onnx.TensorProto.INT8 for w in weights)  # per-channel int8 weights
    from onnx.numpy_helper import to_array

    # 7-bit weights: a CPU without VNNI adds pairs of uint8 x int8 products in 16 bits, which 8-bit ones overflow
    assert all(int(abs(to_array(w).astype(int)).max()) <= 64 for w in weights)  # 2 x 255 x 64 < 2 ** 15
    assert int8.card.weight_bits == 7 and fp32.card.weight_bits is None
    loc_q, conf_q = int8.infer(roi)
    assert loc_q.shape == loc_o.shape and conf_q.shape == conf_o.shape
    assert np.corrcoef(conf_q[:, 1] - conf_q[:, 0], conf_o[:, 1] - conf_o[:, 0])[0, 1] > 0.9


def _copy_model(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    (dst / src.name).write_bytes(src.read_bytes())
    card_path(dst / src.name).write_text(card_path(src).read_text())
    return dst / src.name


@pytest.mark.slow
def test_full_range_int8_weights_are_reported_on_a_cpu_without_vnni(tiny: dict[str, Path], tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch,
                                                                    caplog: pytest.LogCaptureFixture) -> None:
    import daemon.detect.detector

    old = _copy_model(tiny["int8"], tmp_path / "old")  # a card from before weight_bits: 8-bit weights
    card = json.loads(card_path(old).read_text())
    del card["weight_bits"]
    card_path(old).write_text(json.dumps(card))
    for vnni, model, warned in ((False, old, True), (True, old, False), (False, tiny["int8"], False),
                                (False, tiny["fp32"], False)):
        monkeypatch.setattr(daemon.detect.detector, "this_cpu", lambda v=vnni: {"model": "test CPU", "vnni": v})
        caplog.clear()
        Detector(model)
        assert ("without VNNI (test CPU)" in caplog.text) == warned, (vnni, model)


def _refused_with_card(src: Path, folder: Path, match: str, **edits: object) -> None:
    """A copy of the model whose card has ``edits`` is refused at load time with ``match`` in the message."""
    model = _copy_model(src, folder)
    card = json.loads(card_path(model).read_text())
    card.update(edits)
    card_path(model).write_text(json.dumps(card))
    with pytest.raises(ModelError, match=match):
        Detector(model)


@pytest.mark.slow
def test_runtime_refuses_bad_models(tiny: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="model file missing"):
        Detector(tmp_path / "none.onnx")
    model = _copy_model(tiny["fp32"], tmp_path / "a")
    card_path(model).unlink()
    with pytest.raises(ModelError, match="card missing"):
        Detector(model)
    model = _copy_model(tiny["fp32"], tmp_path / "b")
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0xFF
    model.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="sha256"):
        Detector(model)
    model = _copy_model(tiny["fp32"], tmp_path / "c")
    card = json.loads(card_path(model).read_text())
    card["priors"]["angle_step_deg"] = 30.0
    card_path(model).write_text(json.dumps(card))
    with pytest.raises(ModelError, match="priors"):
        Detector(model)
    card["priors"]["angle_step_deg"] = 7.0
    card_path(model).write_text(json.dumps(card))
    with pytest.raises(ModelError, match="priors: angle_step_deg must divide 180"):
        Detector(model)
    card_path(model).write_text("{not json")
    with pytest.raises(ModelError, match="not a readable JSON"):
        Detector(model)
    card["priors"]["angle_step_deg"] = 20.0
    card["colour"] = "blue"
    card_path(model).write_text(json.dumps(card))
    with pytest.raises(ModelError, match="colour: unknown key"):
        Detector(model)
    _refused_with_card(tiny["fp32"], tmp_path / "d", "input shape", input_size_px=320)
    _refused_with_card(tiny["fp32"], tmp_path / "e", r"nms_iou_unsure: expected an IoU from nms_iou \(0.3\) to 1",
                       nms_iou=0.3, nms_iou_unsure=0.2)
    _refused_with_card(tiny["fp32"], tmp_path / "f", "score_threshold: expected a score between 0 and 1",
                       score_threshold=1.5)


@pytest.mark.slow
def test_export_refuses_thresholds_its_card_could_not_hold(tiny: dict[str, Path], tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """A looser-below-the-threshold NMS stricter than the NMS is refused before anything is written."""
    out = tmp_path / "models" / "bad"
    assert cli(["export", "--checkpoint", str(tiny["best"]), "--out", str(out), "--nms-iou", "0.5",
                "--nms-iou-unsure", "0.4"]) == 2
    assert "--nms-iou-unsure: expected an IoU from nms_iou (0.5) to 1, got 0.4" in capsys.readouterr().err
    assert not out.parent.exists()


@pytest.mark.slow
def test_the_unsure_nms_comes_from_the_card_and_is_never_stricter_than_the_nms(tiny: dict[str, Path]) -> None:
    card = load_card(card_path(tiny["fp32"]))
    assert card.nms_iou_unsure == 0.4  # export's default
    assert Detector(tiny["fp32"]).nms_iou_unsure == 0.4
    assert Detector(tiny["fp32"], nms_iou_unsure=0.6).nms_iou_unsure == 0.6
    assert Detector(tiny["fp32"], nms_iou=0.5).nms_iou_unsure == 0.5


def test_postprocess_recovers_boxes_from_ideal_outputs() -> None:
    """Offsets encoding the true boxes at the matched priors and confident logits there: NMS keeps one each."""
    cfg = PriorConfig.shipped()
    priors = make_priors(cfg)
    gt = np.array([[100.0, 120.0, 74.0, 19.0, 33.0], [200.0, 180.0, 70.0, 17.0, 120.0], [150, 150, 72, 18, 125]])
    matched, _ = match_priors(priors, gt)
    pos = matched >= 0
    loc = np.zeros((len(priors), 5), np.float32)
    loc[pos] = encode(gt[matched[pos]], priors[pos], VARIANCES)
    logits = np.zeros((len(priors), 2), np.float32)
    logits[:, 0] = 5.0
    logits[pos, 1] = 10.0
    det = postprocess(loc, logits, priors, VARIANCES, score_threshold=0.5, nms_iou=0.3, vote_iou=None)
    assert len(det) == 3
    order = np.argsort(det.boxes[:, 0])
    np.testing.assert_allclose(det.boxes[order], gt[np.argsort(gt[:, 0])], atol=1e-4)
    assert np.all(det.class_ids == 1) and np.all(det.scores > 0.99)
    # voting also averages in the few priors whose angle offset saturates (±5° off): within a fraction of a degree
    voted = postprocess(loc, logits, priors, VARIANCES, score_threshold=0.5, nms_iou=0.3)
    np.testing.assert_allclose(voted.boxes[np.argsort(voted.boxes[:, 0])], gt[np.argsort(gt[:, 0])], atol=0.5)


def test_runtime_never_imports_torch() -> None:
    code = ("import sys, daemon.detect.detector, daemon.pose.metric, daemon.markers, daemon.camera.replay; "
            "sys.exit('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


@pytest.mark.slow
def test_eval_command_writes_the_formats_report_and_plots(tiny: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    plots = tmp_path / "plots"
    assert cli(["eval", "--dataset", str(tiny["data"]), "--model", str(tiny["int8"]), "--json", str(out),
                "--plots", str(plots), "--annotate", "2", "--score-threshold", "0.2", "--update-card"]) == 0
    report = json.loads(out.read_text())
    assert set(report) >= {"frames", "objects", "difficult", "detections", "ap11", "ap11_polygon_iou50", "pose",
                           "model", "pose_method"}
    assert report["frames"] == 12 and report["pose_method"] == "metric"
    card = load_card(card_path(tiny["int8"]))
    assert report["score_threshold"] == 0.2 and report["nms_iou"] == card.nms_iou
    assert report["nms_iou_unsure"] == card.nms_iou_unsure
    assert sorted(report["ap11"]) == sorted(report["ap_all_point"]) == [f"0.{i}" for i in range(1, 10)]
    assert all(0.0 <= v <= 1.0 for v in report["ap_all_point"].values())
    assert (plots / "pr_curves.png").is_file() and len(list(plots.glob("detections_*.png"))) == 2
    # where to look first: the objects never found, each of their frames drawn (the worst matches: shipped model)
    missed = report["never_found_objects"]
    assert len(missed) == report["never_found"]["0.5"] > 0
    assert {p.name for p in plots.glob("missed_*.png")} == {f"missed_{m['frame']}.png" for m in missed}
    card = json.loads(card_path(tiny["int8"]).read_text())
    assert card["metrics"]["data/metric"]["frames"] == 12
    assert "never_found_objects" not in card["metrics"]["data/metric"]  # the card keeps figures, not lists
    Detector(tiny["int8"])  # recording metrics does not invalidate the model


def test_eval_command_reports_a_bad_model_clearly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["eval", "--dataset", str(tmp_path), "--model", str(tmp_path / "x.onnx"),
                "--json", str(tmp_path / "o.json")]) == 1
    assert "model file missing" in capsys.readouterr().err
    assert cli(["eval", "--dataset", str(tmp_path), "--json", str(tmp_path / "o.json"), "--worst", "-1"]) == 2
    assert "--worst -1" in capsys.readouterr().err and not (tmp_path / "o.json").exists()
