"""``binpick calibrate`` acceptance on generated cells with a known camera pose, and on the real frame.

A commissioned cell is static, so the recordings here are several frames of one generated scene (fresh sensor
noise per frame); the "bumped" recording is the same scene with the camera turned by 1° about its centre.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.env import PROJECT_ROOT

from daemon.board import Board
from daemon.calibration import Calibration, RobotTransform, load_calibration, save_calibration
from daemon.config import load_config
from daemon.recording import Recording, RecordingWriter
from daemon.service import Service
from daemon.states import State
from tools.cli import main as binpick
from tools.synth.generate import recording_info
from tools.synth.groundtruth import ground_truth
from tools.synth.presets import PRESETS
from tools.synth.render import render
from tools.synth.scene import CameraPose, sample_scene
from tools.synth.sensor import color_image, depth_image

pytestmark = pytest.mark.timeout(120)
MODEL = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"
BOARD_600 = ('[board.markers]\n0 = [0.0, 0.0]\n1 = [600.0, 0.0]\n2 = [0.0, 600.0]\n3 = [600.0, 600.0]\n')


def static_cell(out: Path, frames: int, seed: int, preset: str = "paper", turn_deg: float = 0.0) -> CameraPose:
    """``frames`` frames of one generated scene, the camera optionally turned by ``turn_deg`` about its x axis."""
    board = Board()
    scene = sample_scene(np.random.default_rng([seed, 0]), PRESETS[preset], board)
    if turn_deg:
        turn = cv2.Rodrigues(np.array([np.radians(turn_deg), 0.0, 0.0]))[0]
        scene = replace(scene, camera=replace(scene.camera, R=turn @ scene.camera.R))
    r = render(scene)
    writer = RecordingWriter(out, recording_info(PRESETS[preset], board))
    for k in range(frames):
        rng = np.random.default_rng([seed, 0, k])
        writer.write(k, color_image(rng, scene, r), depth_image(rng, scene, r), timestamp_s=k / 15,
                     K=scene.camera.K, objects=ground_truth(scene, r, 300))
    return scene.camera


@dataclass(frozen=True)
class Cells:
    paper: Path
    paper_camera: CameraPose
    tilted: Path
    tilted_camera: CameraPose
    bumped: Path


@pytest.fixture(scope="session")
def cells(tmp_path_factory: pytest.TempPathFactory) -> Cells:
    root = tmp_path_factory.mktemp("calibrate")
    paper = static_cell(root / "paper", 4, seed=61)
    tilted = static_cell(root / "tilted", 3, seed=62, preset="random")
    static_cell(root / "bumped", 2, seed=61, turn_deg=1.0)
    return Cells(root / "paper", paper, root / "tilted", tilted, root / "bumped")


def config(folder: Path, recording: Path, extra: str = "") -> Path:
    cfg = folder / "cell.toml"
    cfg.write_text(f'[camera.replay]\npath = "{recording}"\nloop = false\n[detector]\nmodel = "{MODEL}"\n'
                   f'[calibration]\npath = "{folder / "calibration.json"}"\n[status]\nenabled = false\n{extra}')
    return cfg


def run(*args: object) -> tuple[int, dict]:
    """``binpick calibrate …`` in-process; returns the exit code and the JSON report."""
    out = Path(str(args[args.index("--json") + 1])) if "--json" in args else None
    rc = binpick(["calibrate", *map(str, args)])
    return rc, (json.loads(out.read_text()) if out is not None and out.exists() else {})


def true_height_tilt(camera: CameraPose) -> tuple[float, float]:
    """Distance of the camera centre from the table (board z = 0) and the angle of its axis from the normal."""
    n = camera.R[:, 2]  # board z (into the table) in camera coordinates
    return float(n @ camera.t), float(np.degrees(np.arccos(abs(n[2]))))


@pytest.mark.parametrize("which", ["paper", "tilted"])
def test_table_recovers_camera_height_and_tilt(cells: Cells, tmp_path: Path, which: str) -> None:
    recording, camera = getattr(cells, which), getattr(cells, f"{which}_camera")
    cfg = config(tmp_path, recording)
    rc, report = run("table", "--config", cfg, "--yes", "--json", tmp_path / "t.json")
    assert rc == 0, report
    height, tilt = true_height_tilt(camera)
    got = report["figures"]
    print(f"table {which}: height {got['camera_height_mm']} vs {height:.2f} mm, tilt {got['tilt_deg']} vs {tilt:.3f}°")
    assert abs(got["camera_height_mm"] - height) <= 2.0
    assert abs(got["tilt_deg"] - tilt) <= 0.2
    cal = load_calibration(tmp_path / "calibration.json")
    assert cal.table is not None and cal.table.camera_height_mm == pytest.approx(got["camera_height_mm"], abs=0.01)
    assert cal.steps["table"].residual_unit == "mm" and cal.steps["table"].source == "camera:replay"


def test_markers_measure_the_spacing_and_flag_a_board_configured_50_mm_off(cells: Cells, tmp_path: Path) -> None:
    picture = tmp_path / "markers.png"
    rc, report = run("markers", "--recording", cells.paper, "--yes", "--picture", picture,
                     "--json", tmp_path / "m.json")
    assert rc == 0, report
    assert report["figures"]["ids_found"] == [0, 1, 2, 3]
    errors = {k: v["error"] for k, v in report["figures"]["spacing_mm"].items()}  # true = configured here
    print("markers spacing errors (mm):", errors)
    assert max(abs(e) for e in errors.values()) <= 2.0
    assert cv2.imread(str(picture)).shape == (960, 1280, 3)  # drawn at twice the camera resolution

    wrong = tmp_path / "wrong"
    wrong.mkdir()
    rc, report = run("markers", "--config", config(wrong, cells.paper, BOARD_600), "--recording", cells.paper, "--yes",
                     "--picture", picture, "--json", tmp_path / "w.json")
    assert rc == 1
    spacing = next(c for c in report["checks"] if c["name"] == "marker spacing")
    assert not spacing["ok"] and "configured 848.5" in spacing["detail"] and "[board.markers]" in spacing["detail"]
    assert report["figures"]["spacing_mm"]["0-1"]["error"] == pytest.approx(-50.0, abs=2.0)


def test_baseline_then_a_camera_turned_by_one_degree_is_drift(cells: Cells, tmp_path: Path) -> None:
    cfg = config(tmp_path, cells.paper)
    rc, report = run("baseline", "--config", cfg, "--yes", "--json", tmp_path / "b.json")
    assert rc == 0, report
    cal = load_calibration(tmp_path / "calibration.json")
    assert cal.baseline is not None and cal.baseline.frames == 4 and cal.baseline.spread_px < 0.75
    service = Service(load_config(cfg))
    same = Recording(cells.paper).read(3)
    assert service.process(same.color, same.depth, same.K, 0.0).state is not State.DRIFT
    moved = Recording(cells.bumped).read(0)
    cycle = service.process(moved.color, moved.depth, moved.K, 0.0)
    assert cycle.state is State.DRIFT and cycle.targets == []
    print(f"bumped by 1°: markers moved up to {cycle.markers.max_shift_px:.1f} px")


def test_verify_prints_board_and_robot_poses_and_the_tcp_pose(cells: Cells, tmp_path: Path) -> None:
    cfg = config(tmp_path, cells.paper)
    R = ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))  # board x → base y, board z (into table) → base −z
    robot = RobotTransform(R, (250.0, -300.0, 10.0))
    save_calibration(Calibration(robot=robot), tmp_path / "calibration.json")
    rc, report = run("verify", "--config", cfg, "--yes", "--json", tmp_path / "v.json")
    assert rc == 0, report
    truth = [o.position_mm for o in Recording(cells.paper).read(0).objects if o.visible_fraction > 0.5]
    for part in report["figures"]["parts"]:
        x, y, h = part["board_mm"]
        np.testing.assert_allclose(part["base_mm"], [y + 250.0, x - 300.0, h + 10.0], atol=0.02)
        np.testing.assert_allclose(part["tcp_pose"][:3], np.array(part["base_mm"]) / 1000, atol=1e-4)
        assert min(np.linalg.norm(np.subtract(t, part["board_mm"])) for t in truth) < 15.0
    assert report["figures"]["parts"], "no part detected"


def test_repeatability_reports_each_objects_spread(cells: Cells, tmp_path: Path) -> None:
    """Every object tracked over the frames, its spread reported, and the verdict the one its figures give.

    The static cell's positions are repeatable to well under the 3 mm limit. Its yaw need not be: a pen lying
    on one it crosses at 6° has its box pulled towards the lower pen in one of the four frames (5° with the
    shipped model, 2.07° RMS against the 2° limit; docs/design.md, known limitations), and the check must say so.
    """
    cfg = config(tmp_path, cells.paper)
    rc, report = run("repeatability", "--config", cfg, "--yes", "--json", tmp_path / "r.json")
    objects = report["figures"]["objects"]
    assert objects and all(o["seen"] >= 3 for o in objects)
    assert report["figures"]["max_spread_mm"] == max(o["spread_mm"] for o in objects) <= 3.0
    assert report["figures"]["max_spread_deg"] == max(o["yaw_spread_deg"] for o in objects)
    yaw_ok = report["figures"]["max_spread_deg"] <= 2.0
    assert [c["ok"] for c in report["checks"]] == [True, True, yaw_ok]
    assert rc == (0 if yaw_ok else 1) and report["ok"] == yaw_ok
    print(f"repeatability: {len(objects)} objects, max spread {report['figures']['max_spread_mm']} mm, "
          f"{report['figures']['max_spread_deg']}°")


def test_an_interrupted_calibration_write_keeps_the_previous_file(cells: Cells, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = config(tmp_path, cells.paper)
    assert run("table", "--config", cfg, "--yes")[0] == 0
    path = tmp_path / "calibration.json"
    before = path.read_text()
    import daemon.atomic

    real_replace = daemon.atomic.os.replace

    def crash(src: str, dst: str) -> None:
        if Path(dst) == path:  # the backup is written; the power fails before the new file is in place
            raise OSError("power failure")
        real_replace(src, dst)

    monkeypatch.setattr(daemon.atomic.os, "replace", crash)
    rc, report = run("baseline", "--config", cfg, "--yes", "--json", tmp_path / "b.json")
    assert rc == 1 and "power failure" in json.dumps(report["checks"])
    assert path.read_text() == before and load_calibration(path).table is not None
    assert not list(tmp_path.glob(".calibration.json.*.tmp"))


def test_usage_errors(tmp_path: Path) -> None:
    assert binpick(["calibrate", "table", "--yes"]) == 2  # neither a camera nor a recording
    (tmp_path / "bad.toml").write_text("[board]\nmarker_size_mm = -1\n")
    assert binpick(["calibrate", "markers", "--config", str(tmp_path / "bad.toml")]) == 2


def test_markers_on_the_real_frame_finds_ids_0_to_3(real_scene: Path, tmp_path: Path) -> None:
    rc, report = run("markers", "--recording", real_scene, "--yes", "--picture", tmp_path / "real.png",
                     "--json", tmp_path / "real.json")
    assert report["figures"]["ids_found"] == [0, 1, 2, 3]
    spacing = report["figures"]["spacing_mm"]
    print("real frame spacing (mm):", {k: v["measured"] for k, v in spacing.items()})
    for key in ("0-1", "2-3", "0-2", "1-3"):
        assert spacing[key]["measured"] == pytest.approx(550.0, abs=5.0)  # NOTES.md: 550 ± 8 mm
    assert rc == 0, report
