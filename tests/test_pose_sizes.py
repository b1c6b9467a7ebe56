"""Each class's part sizes and grasp: from ``[pose]``, the model card's ``parts`` or ``[pose.classes.<class>]``,
checked where they are read, and applied to each detection by its class."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.env import PROJECT_ROOT
from helpers.model_copy import config_for, model_with_card

from daemon.config import Config, ConfigError, load_config
from daemon.detect.detector import Detector
from daemon.detect.model_card import ModelError, card_path, load_card
from daemon.markers import BoardPose, roi_homography
from daemon.perception import Perception, config_sizes
from daemon.pose import Pose
from daemon.pose.metric import metric_poses
from daemon.pose.sizes import ClassSizes, PartSizes, class_sizes, grasp_point
from daemon.projection import outlines_px
from daemon.recording import Recording
from tools.cli import main as cli
from tools.synth.generate import generate

MODEL = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"
K = np.array([[380.0, 0, 320.0], [0, 380.0, 240.0], [0, 0, 1]])
POSE = BoardPose(np.eye(3), np.array([-275.0, -275.0, 800.0]), 0.0)
"""The camera 800 mm straight above the board's centre (275, 275) mm."""


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One generated paper scene with pens on it."""
    out = tmp_path_factory.mktemp("sizes") / "rec"
    generate(out, 1, seed=77, preset="paper", progress=False)
    return out


def _h_inv() -> np.ndarray:
    centres = np.array([[0, 0, 0], [550, 0, 0], [0, 550, 0], [550, 550, 0.0]]) + POSE.t
    return np.linalg.inv(roi_homography((centres @ K.T)[:, :2] / centres[:, 2:3], 300))


def _seen_at(table_xy: tuple[float, float], h: float) -> tuple[float, float]:
    """Board x, y of a point at height h whose ray meets the table at ``table_xy``."""
    return tuple(275.0 + (v - 275.0) * (800.0 - h) / 800.0 for v in table_xy)


def test_each_key_takes_the_configurations_table_else_the_cards_else_pose() -> None:
    base = ClassSizes(130.0, 15.0, 20.0)
    card = {"battery": PartSizes(part_length_mm=50.5, part_thickness_mm=14.5, grasp_offset_mm=5.0)}
    config = {"battery": PartSizes(part_thickness_mm=14.0), "bolt": PartSizes(part_top_height_mm=12.0)}
    assert class_sizes(["pen", "battery", "bolt"], card, config, base) == {
        1: base, 2: ClassSizes(50.5, 14.0, 20.0, 5.0), 3: ClassSizes(130.0, 15.0, 12.0)}


def test_the_grasp_depth_takes_the_classs_table_else_the_cards_else_the_grippers_else_half_the_thickness() -> None:
    """Per class: the configuration's table, else the card's parts, else ``[picking.gripper] grasp_depth_mm`` when
    set, else half the class's own thickness (the pen: [pose]'s 15 mm, the bolt: the card's 8 mm)."""
    card = {"battery": PartSizes(part_thickness_mm=14.5, grasp_depth_mm=6.0),
            "bar": PartSizes(part_thickness_mm=5.0, grasp_depth_mm=2.0), "bolt": PartSizes(part_thickness_mm=8.0)}
    config = {"battery": PartSizes(grasp_depth_mm=5.0)}

    def depths(gripper_mm: float | None) -> list[float]:
        sizes = class_sizes(["pen", "battery", "bar", "bolt"], card, config,
                            ClassSizes(130.0, 15.0, 20.0, grasp_depth_mm=gripper_mm))
        return [s.fingertip_depth_mm for s in sizes.values()]

    assert depths(None) == [7.5, 5.0, 2.0, 4.0]
    assert depths(6.0) == [6.0, 5.0, 2.0, 6.0]


def test_the_shipped_model_keeps_its_pens_grasped_7_5_mm_down(tmp_path: Path) -> None:
    """No grasp depth anywhere: half the default 15 mm thickness, the single number the gripper had before;
    the pens' own thickness from the configuration changes it, the gripper's number sets it for every class."""
    card = load_card(card_path(MODEL))
    assert config_sizes(Config(), card, MODEL)[1].fingertip_depth_mm == 7.5
    thin = load_config(config_for(tmp_path, MODEL, "[pose.classes.pen]\npart_thickness_mm = 12.0\n"))
    assert config_sizes(thin, card, MODEL)[1].fingertip_depth_mm == 6.0
    fixed = load_config(config_for(tmp_path, MODEL, "[picking.gripper]\ngrasp_depth_mm = 5.5\n"))
    assert config_sizes(fixed, card, MODEL)[1].fingertip_depth_mm == 5.5


def test_a_class_grasped_deeper_than_it_is_thick_is_refused_naming_the_key(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """The gripper's 7.5 mm for every class, and a pen the configuration makes 5 mm thick: its fingertips would
    go 2.5 mm under what it lies on. Refused by the daemon's perception and by ``config check`` (exit 2), naming
    the key that would fix it."""
    cfg = config_for(tmp_path, MODEL, "[picking.gripper]\ngrasp_depth_mm = 7.5\n[pose.classes.pen]\n"
                                      "part_thickness_mm = 5.0\n")
    with pytest.raises(ModelError, match=r"^pose\.classes\.pen\.grasp_depth_mm in the configuration: class 'pen' "
                                         r".*7\.5 mm is deeper than the part's thickness \(part_thickness_mm 5\)"):
        config_sizes(load_config(cfg), load_card(card_path(MODEL)), MODEL)
    assert cli(["config", "check", str(cfg)]) == 2
    assert "pose.classes.pen.grasp_depth_mm" in capsys.readouterr().err


def test_a_cards_grasp_depth_deeper_than_its_thickness_is_refused_naming_the_file_and_the_key(tmp_path: Path
                                                                                               ) -> None:
    card = card_path(model_with_card(tmp_path, parts={"pen": {"part_thickness_mm": 8.0, "grasp_depth_mm": 9.0}}))
    with pytest.raises(ModelError) as e:
        load_card(card)
    assert str(e.value).startswith(f"{card}: parts.pen.grasp_depth_mm: 9 mm is deeper than the part's thickness")


def test_each_box_is_measured_with_its_own_thickness_and_floor_height() -> None:
    """Two parts with 20 mm tops, off the camera's axis: each middle lies half its own thickness below its top,
    on its box centre's ray; a part without depth falls back to its own class's resting top height."""
    boxes = np.array([[80.0, 90.0, 70.0, 18.0, 0.0], [220.0, 200.0, 30.0, 10.0, 0.0], [150.0, 150.0, 30.0, 10.0, 0.0]])
    depth = np.full((480, 640), 780, np.uint16)
    cv2.fillConvexPoly(depth, np.rint(outlines_px(_h_inv(), boxes[2:])[0]).astype(np.int32), 0)  # no depth there
    thin, thick, blind = metric_poses(boxes, _h_inv(), depth, K, POSE, fallback_height_mm=[5.0, 5.0, 9.0],
                                      part_thickness_mm=[0.0, 20.0, 10.0], part_length_mm=[130.0, 50.0, 50.0])
    for p, box, middle in ((thin, boxes[0], 20.0), (thick, boxes[1], 10.0)):
        assert not p.low_confidence and p.position_mm[2] == pytest.approx(20.0, abs=0.6)
        assert p.position_mm[:2] == pytest.approx(_seen_at(tuple(box[:2] * 550 / 300), middle), abs=0.6)
    assert blind.low_confidence and blind.position_mm[2] == 9.0
    one, = metric_poses(boxes[1:2], _h_inv(), depth, K, POSE, fallback_height_mm=5.0, part_thickness_mm=20.0,
                        part_length_mm=50.0)
    assert one == thick


def _rbox_mm(x0: float, x1: float, y: float, width: float) -> list[float]:
    """An ROI box (px) along board x from ``x0`` to ``x1`` mm, centred on ``y``, ``width`` mm wide."""
    px = 300 / 550
    return [(x0 + x1) / 2 * px, y * px, (x1 - x0) * px, width * px, 0.0]


def test_a_part_whose_end_lies_under_another_is_placed_by_its_own_classs_length() -> None:
    """Two parts 14 mm thick, each seen from x = 200 mm to where a higher part (40 mm) lies across its other end,
    each box drawn 50 mm long from 190 mm: a part's middle lies half its own class's length from the end seen
    (50 mm: at 225, 80 mm: at 240), both in one call."""
    depth = np.full((480, 640), 800, np.uint16)
    boxes = []
    for y in (150.0, 400.0):
        part, over = _rbox_mm(200, 250, y, 14), _rbox_mm(245, 285, y, 60)
        for b, h in ((part, 14), (over, 40)):  # the table-plane outline of each, the upper one painted last
            cv2.fillConvexPoly(depth, np.rint(outlines_px(_h_inv(), np.array([b]))[0]).astype(np.int32), 800 - h)
        boxes += [_rbox_mm(190, 240, y, 14), over]
    short, _, long, _ = metric_poses(np.array(boxes), _h_inv(), depth, K, POSE, fallback_height_mm=5.0,
                                     part_thickness_mm=[14.0, 10.0, 14.0, 10.0],
                                     part_length_mm=[50.0, 130.0, 80.0, 130.0])
    assert not short.low_confidence and short.position_mm[0] == pytest.approx(225.0, abs=1.0)
    assert not long.low_confidence and long.position_mm[0] == pytest.approx(240.0, abs=1.0)


def test_a_size_per_box_must_give_one_for_every_box() -> None:
    boxes = np.tile([150.0, 150.0, 30.0, 10.0, 0.0], (2, 1))
    with pytest.raises(ValueError, match=r"one size or 2 \(one per box\)"):
        metric_poses(boxes, _h_inv(), np.full((480, 640), 780, np.uint16), K, POSE, fallback_height_mm=5.0,
                     part_thickness_mm=[15.0, 15.0, 15.0])


def test_the_grasp_offset_moves_the_pick_point_along_the_axis_toward_the_yaw() -> None:
    flat = Pose((100.0, 200.0, 20.0), 60.0, 1.0, False)
    moved = grasp_point(flat, 10.0)
    assert moved.position_mm == pytest.approx((105.0, 200.0 + 10.0 * math.sqrt(3) / 2, 20.0))
    tilted = Pose((100.0, 200.0, 20.0), 0.0, 1.0, False, tilt_deg=30.0)
    assert grasp_point(tilted, -10.0).position_mm == pytest.approx((100.0 - 10.0 * math.sqrt(3) / 2, 200.0, 15.0))
    assert grasp_point(flat, 0.0) is flat


def test_the_cards_parts_and_the_configurations_classes_reach_the_pose(scene: Path, tmp_path: Path) -> None:
    """The card's grasp offset moves every pen's pick point 25 mm along its axis; the configuration's table for the
    class replaces that key (back to the middle) and keeps the card's others."""
    model = model_with_card(tmp_path / "model", parts={"pen": {"grasp_offset_mm": 25.0, "part_length_mm": 130.0}})
    assert load_card(card_path(model)).parts == {"pen": PartSizes(part_length_mm=130.0, grasp_offset_mm=25.0)}
    f = Recording(scene).read(0)
    detector = Detector(model)
    plain = Perception.from_config(load_config(config_for(tmp_path, MODEL)), detector=Detector(MODEL)).process(
        f.color, f.depth, f.K)
    grasped = Perception.from_config(load_config(config_for(tmp_path, model)), detector=detector).process(
        f.color, f.depth, f.K)
    assert plain.poses and len(grasped.poses) == len(plain.poses)
    for p, g in zip(plain.poses, grasped.poses, strict=True):
        assert g.position_mm == pytest.approx(grasp_point(p, 25.0).position_mm, abs=1e-6)
    cfg = config_for(tmp_path, model, "[pose.classes.pen]\ngrasp_offset_mm = 0.0\n")
    middle = Perception.from_config(load_config(cfg), detector=detector).process(f.color, f.depth, f.K)
    assert [p.position_mm for p in middle.poses] == [p.position_mm for p in plain.poses]


def test_a_size_table_for_a_class_the_model_does_not_detect_is_refused(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    cfg = config_for(tmp_path, MODEL, "[pose.classes.pens]\npart_length_mm = 120.0\n")
    with pytest.raises(ModelError, match=r"pose\.classes\.pens .*no class 'pens'.*binpick-pens\.int8\.json: pen\)"):
        Perception.from_config(load_config(cfg), detector=Detector(MODEL))
    assert cli(["config", "check", str(cfg)]) == 2
    assert "pose.classes.pens" in capsys.readouterr().err


@pytest.mark.parametrize(("table", "key", "expected"), [
    ("part_length_mm = -1", "pose.classes.pen.part_length_mm", "expected a number >= 0"),
    ("length_mm = 50", "pose.classes.pen.length_mm", "unknown key"),
    ("grasp_offset_mm = 'x'", "pose.classes.pen.grasp_offset_mm", "expected a number"),
    ("grasp_depth_mm = -1", "pose.classes.pen.grasp_depth_mm", "expected a number >= 0"),
    ("part_thickness_mm = 8.0\ngrasp_depth_mm = 9.0", "pose.classes.pen.grasp_depth_mm",
     "9 mm is deeper than the part's thickness (part_thickness_mm 8)"),
])
def test_a_bad_size_table_is_refused_naming_the_file_and_the_key(tmp_path: Path, table: str, key: str,
                                                                 expected: str) -> None:
    cfg = config_for(tmp_path, MODEL, f"[pose.classes.pen]\n{table}\n")
    with pytest.raises(ConfigError) as e:
        load_config(cfg)
    assert e.value.file == str(cfg) and e.value.key == key and expected in e.value.message


def test_a_card_with_parts_for_an_unknown_class_is_refused_naming_the_file_and_the_key(tmp_path: Path) -> None:
    card = card_path(model_with_card(tmp_path, parts={"bolt": {"part_length_mm": 40.0}}))
    with pytest.raises(ModelError) as e:
        load_card(card)
    assert str(e.value).startswith(f"{card}: parts.bolt: expected one of the card's classes (pen)")
