"""The synthetic scene generator: determinism, ground-truth consistency, geometry, depth model, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers.synth_check import check_recording

from daemon.board import Board
from daemon.recording import Recording
from tools.cli import main as cli
from tools.synth.generate import generate, generate_frame
from tools.synth.presets import PRESETS
from tools.synth.scene import Pen, sample_scene
from tools.synth.sensor import stereo_invalid


@pytest.fixture(scope="module")
def paper_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "paper"
    generate(out, 14, seed=7, preset="paper", progress=False)
    return out


@pytest.fixture(scope="module")
def random_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "random"
    generate(out, 8, seed=11, preset="random", progress=False)
    return out


@pytest.mark.parametrize(("dataset", "marker_rate"), [("paper_set", 0.98), ("random_set", 0.75)])
def test_ground_truth_is_consistent_with_the_images(dataset: str, marker_rate: float,
                                                    request: pytest.FixtureRequest) -> None:
    """Acceptance check of the foundation issue, on a small set: markers, pick points, depth.

    The random preset may shadow or blur a marker (the daemon's board-pose fallback copes); the paper one not.
    """
    check = check_recording(request.getfixturevalue(dataset))
    assert check.frames_all_markers / check.frames >= marker_rate
    assert check.pick_points > 10
    assert check.pick_points_inside == check.pick_points
    assert len(check.depth_abs_err_mm) > 5
    assert float(np.median(check.depth_abs_err_mm)) <= 3.0


def test_recording_validates_and_carries_ground_truth(paper_set: Path) -> None:
    assert cli(["dataset", "check", str(paper_set)]) == 0
    rec = Recording(paper_set)
    assert len(rec) == 14 and rec.info.source == "synthetic"
    frame = rec.read(0)
    assert frame.color.shape == (480, 640, 3) and frame.depth.dtype == np.uint16
    assert 700 < np.median(frame.depth[frame.depth > 0]) < 920
    for o in (obj for f in rec for obj in f.objects):
        _, _, length, width, angle = o.rbox
        assert length >= width > 0 and 0 <= angle < 180
        assert 0 <= o.visible_fraction <= 1
        assert o.class_name == "pen"
        assert 50 < length < 110 and 10 < width < 30  # a 115-145 x 22-34 mm pen at ~1.8 mm/px (or raised)


def test_rbox_angle_follows_the_screen_convention(paper_set: Path) -> None:
    """Camera nearly straight down, image x along board x: the on-screen CCW angle is minus the board yaw."""
    for f in Recording(paper_set):
        for o in f.objects:
            diff = (o.rbox[4] + o.yaw_deg) % 180.0
            assert min(diff, 180 - diff) < 4.0


def test_tilt_follows_the_pens_end_points_and_the_yaw_direction(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """FORMATS.md §2: the tilt is the axis's angle above the table, positive when the end at position + ½L·(cos yaw,
    sin yaw) is the higher one; frame 3 of seed 7 has pens leaning across others, both ways along their yaw."""
    generate(tmp_path, 4, seed=7, preset="paper", progress=False)
    assert cli(["dataset", "check", str(tmp_path)]) == 0
    capsys.readouterr()
    written = Recording(tmp_path).read(3).objects
    pens = generate_frame(7, 3, PRESETS["paper"], Board()).scene.pens
    leaning = {1.0: 0, -1.0: 0}
    for o in written:
        pen = min(pens, key=lambda p: float(np.linalg.norm(p.top_centre()[:2] - np.array(o.position_mm[:2]))))
        ends = pen.centre + np.outer([-pen.half_length, pen.half_length], pen.R[:, 0])
        yaw = np.deg2rad(o.yaw_deg)
        ahead = np.array(o.position_mm[:2]) + pen.half_length * np.array([np.cos(yaw), np.sin(yaw)])
        far, near = sorted(ends, key=lambda e: -float(np.linalg.norm(e[:2] - ahead)))
        rise = float(-near[2] - -far[2])  # heights are −z: the end toward the yaw's direction minus the other
        assert o.tilt_deg == pytest.approx(np.degrees(np.arcsin(rise / (2 * pen.half_length))), abs=2e-3)
        assert -90 < o.tilt_deg < 90
        if abs(o.tilt_deg) >= 5:
            leaning[float(np.sign(o.tilt_deg))] += 1
    assert leaning[1.0] and leaning[-1.0]


def test_generation_is_deterministic_and_worker_independent(tmp_path: Path) -> None:
    generate(tmp_path / "a", 3, seed=5, preset="random", progress=False)
    generate(tmp_path / "b", 3, seed=5, preset="random", workers=2, progress=False)
    generate(tmp_path / "c", 3, seed=6, preset="random", progress=False)
    for name in ("000000.color.png", "000001.depth.png", "000002.json"):
        a = (tmp_path / "a" / "frames" / name).read_bytes()
        assert a == (tmp_path / "b" / "frames" / name).read_bytes()
        assert a != (tmp_path / "c" / "frames" / name).read_bytes()


def _inside(pen: Pen, pts: np.ndarray, shrink: float = 0.0) -> np.ndarray:
    local = (pts - pen.centre) @ pen.R
    inside = np.zeros(len(pts), bool)
    for p in pen.parts:
        inside |= ((local[:, 0] >= p.x0 + shrink) & (local[:, 0] <= p.x1 - shrink)
                   & ((local[:, 1] / (p.a - shrink)) ** 2 + (local[:, 2] / (p.b - shrink)) ** 2 <= 1))
    return inside


def test_pens_never_interpenetrate_and_lie_in_the_bin() -> None:
    board = Board()
    rng = np.random.default_rng(0)
    crossings = 0
    for _ in range(25):
        scene = sample_scene(rng, PRESETS["random"], board)
        samples = []
        for pen in scene.pens:
            local = rng.uniform(-1, 1, (3000, 3)) * [pen.half_length, max(p.a for p in pen.parts),
                                                     max(p.b for p in pen.parts)]
            pts = pen.centre + local @ pen.R.T
            samples.append(pts[_inside(pen, pts, shrink=0.4)])
        for i, a in enumerate(scene.pens):
            # every pen is above the bin floor
            above = (samples[i] - scene.bin.floor_origin) @ scene.bin.frame[:, 2]
            assert above.min() > -0.5
            for j, b in enumerate(scene.pens):
                if i != j:
                    assert not _inside(b, samples[i], shrink=0.4).any(), "pens interpenetrate"
            tilt = np.degrees(np.arcsin(abs(a.R[:, 0] @ scene.bin.frame[:, 2])))
            crossings += tilt > 2.0
    assert crossings > 0, "no pen ever rests across another"


def test_stereo_model_left_band_and_occlusion_shadow() -> None:
    fx, baseline = 380.0, 95.0
    flat = np.full((20, 200), 800.0)
    band = stereo_invalid(flat, fx, baseline)
    width = fx * baseline / 800.0  # 45.1 px: columns 0..45 see nothing in the other imager
    assert band[:, : int(width)].all() and not band[:, int(width) + 1:].any()
    step = flat.copy()
    step[:, 120:160] = 700.0  # a raised block: the floor just left of it is hidden from the other imager
    shadow = stereo_invalid(step, fx, baseline)[0]
    expected = fx * baseline * (1 / 700.0 - 1 / 800.0)  # 6.4 px
    hidden = np.flatnonzero(shadow[60:120]) + 60
    assert len(hidden) == pytest.approx(expected, abs=1.0) and hidden.max() == 119
    assert not shadow[120:].any()


def test_frame_json_records_true_camera_pose(tmp_path: Path) -> None:
    f = generate_frame(3, 0, PRESETS["paper"], Board())
    pose = f.extra["synthetic"]["camera_pose"]
    R = np.array(pose["R"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert 770 < np.array(pose["t"])[2] < 830  # board ~790 mm in front of the camera


def test_synth_cli_writes_a_valid_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    assert cli(["synth", "--out", str(out), "--frames", "2", "--seed", "1", "--preset", "paper", "--quiet"]) == 0
    assert "wrote 2 frames" in capsys.readouterr().out
    meta = json.loads((out / "frames" / "000001.json").read_text())
    assert meta["synthetic"]["seed"] == 1 and "objects" in meta
    assert cli(["synth", "--out", str(out), "--frames", "0", "--seed", "1"]) == 2


def test_synth_cli_takes_the_board_from_a_config(tmp_path: Path) -> None:
    cfg = tmp_path / "cell.toml"
    cfg.write_text('[board]\ndictionary = "DICT_4X4_50"\nmarker_size_mm = 40.0\n'
                   '[board.markers]\n0 = [0, 0]\n1 = [500, 0]\n2 = [0, 500]\n3 = [500, 500]\n')
    out = tmp_path / "cfg"
    assert cli(["synth", "--out", str(out), "--frames", "2", "--seed", "2", "--config", str(cfg), "--quiet"]) == 0
    info = Recording(out).info
    assert info.board.dictionary == "DICT_4X4_50" and info.board.markers[1] == (500.0, 0.0)
    assert check_recording(out).frames_all_markers == 2
