"""The metric pose's tuning per part class: from the model card or the configuration, checked where it is read,
and applied to each detection by its class."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers.env import PROJECT_ROOT
from helpers.model_copy import config_for, model_with_card

from daemon.config import load_config
from daemon.detect.detector import Detector
from daemon.detect.model_card import ModelError, card_path, load_card
from daemon.markers import BoardPose, roi_homography
from daemon.perception import Perception
from daemon.pose.metric import metric_poses
from daemon.pose.tuning import DEFAULT_TUNING, PoseTuning, class_tunings
from daemon.recording import Recording
from tools.cli import main as cli
from tools.synth.generate import generate

MODEL = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"
K = np.array([[380.0, 0, 320.0], [0, 380.0, 240.0], [0, 0, 1]])
BLIND = PoseTuning(min_depth_pixels=10**9)
"""A tuning under which no part has enough depth: every pose falls back to the floor plane, flagged."""


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One generated paper scene with pens on it."""
    out = tmp_path_factory.mktemp("tuning") / "rec"
    generate(out, 1, seed=77, preset="paper", progress=False)
    return out


def test_a_class_takes_the_configurations_table_else_the_cards_else_the_defaults() -> None:
    card = {"pen": PoseTuning(end_search_mm=25.0), "bolt": PoseTuning(end_search_mm=10.0)}
    config = {"bolt": PoseTuning(shadow_mm=4.0)}
    assert class_tunings(["pen", "bolt", "nut"], card, config) == {1: card["pen"], 2: config["bolt"],
                                                                   3: DEFAULT_TUNING}


def test_each_box_is_measured_with_its_own_tuning() -> None:
    """Two pens on a flat 20 mm surface: the one whose tuning asks for more depth than there is falls back to
    the floor height, the other keeps its measured height."""
    pose = BoardPose(np.eye(3), np.array([-275.0, -275.0, 800.0]), 0.0)
    centres = np.array([[0, 0, 0], [550, 0, 0], [0, 550, 0], [550, 550, 0.0]]) + pose.t
    H_inv = np.linalg.inv(roi_homography((centres @ K.T)[:, :2] / centres[:, 2:3], 300))
    boxes = np.array([[100.0, 100.0, 70.0, 18.0, 0.0], [200.0, 200.0, 70.0, 18.0, 0.0]])
    depth = np.full((480, 640), 780, np.uint16)
    measured, blind = metric_poses(boxes, H_inv, depth, K, pose, fallback_height_mm=5.0, part_thickness_mm=15.0,
                                   tunings=[DEFAULT_TUNING, BLIND])
    assert not measured.low_confidence and measured.position_mm[2] == pytest.approx(20.0, abs=0.6)
    assert blind.low_confidence and blind.position_mm[2] == 5.0


def test_the_cards_tuning_reaches_the_pose_and_the_configurations_replaces_it(scene: Path, tmp_path: Path) -> None:
    model = model_with_card(tmp_path / "model", pose_tuning={"pen": {"min_depth_pixels": 10**9}})
    assert load_card(card_path(model)).pose_tuning == {"pen": BLIND}
    f = Recording(scene).read(0)
    detector = Detector(model)
    card_only = Perception.from_config(load_config(config_for(tmp_path, model)), detector=detector).process(
        f.color, f.depth, f.K)
    assert card_only.poses and all(p.low_confidence for p in card_only.poses)
    cfg = config_for(tmp_path, model, "[pose.tuning.pen]\nend_search_mm = 20.0\n")
    configured = Perception.from_config(load_config(cfg), detector=detector).process(f.color, f.depth, f.K)
    assert configured.poses and not any(p.low_confidence for p in configured.poses)


@pytest.mark.parametrize(("tuning", "key", "expected"), [
    ({"bolt": {}}, "pose_tuning.bolt", "expected one of the card's classes (pen)"),
    ({"pen": {"end_gap_mm": -1}}, "pose_tuning.pen.end_gap_mm", "expected a number >= 0, got -1.0"),
    ({"pen": {"inner_length": 0.9, "strip_length": 0.85}}, "pose_tuning.pen.inner_length",
     "at most strip_length (0.85), got 0.9"),
])
def test_a_card_with_a_bad_tuning_is_refused_naming_the_file_and_the_key(tmp_path: Path, tuning: dict, key: str,
                                                                        expected: str) -> None:
    card = card_path(model_with_card(tmp_path, pose_tuning=tuning))
    with pytest.raises(ModelError) as e:
        load_card(card)
    assert str(e.value).startswith(f"{card}: {key}: ") and expected in str(e.value)


def test_a_card_without_a_tuning_is_written_as_it_was() -> None:
    """``pose_tuning`` is optional: a card that has none is written without the key."""
    written = json.loads(json.dumps(load_card(card_path(MODEL)).to_json()))
    assert "pose_tuning" not in written and written == json.loads(card_path(MODEL).read_text())


def test_a_tuning_for_a_class_the_model_does_not_detect_is_refused(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """A misspelt class name would leave the class on the defaults without a word: the daemon's perception and
    ``config check`` refuse it, naming the key and the model's card."""
    cfg = config_for(tmp_path, MODEL, "[pose.tuning.pens]\nend_search_mm = 25.0\n")
    with pytest.raises(ModelError, match=r"pose\.tuning\.pens .*no class 'pens'.*binpick-pens\.int8\.json: pen\)"):
        Perception.from_config(load_config(cfg), detector=Detector(MODEL))
    assert cli(["config", "check", str(cfg)]) == 2
    assert "pose.tuning.pens" in capsys.readouterr().err
