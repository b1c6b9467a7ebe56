"""``binpick dataset check`` / ``roi`` / ``show`` on the real frame of the paper's cell and on small made-up
recordings."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from daemon.annotate import scale_rboxes
from daemon.board import Board
from daemon.geometry.rbox import rbox_to_corners
from daemon.markers import MarkerDetector, locate_roi
from daemon.recording import CameraInfo, GroundTruthObject, Recording, RecordingInfo, RecordingWriter
from tools.cli import main as cli_main
from tools.dataset_cmd import CLASS_COLOURS, grasp_points_roi
from tools.labels.rbox_set import read_rbox_set

# A fronto-parallel board 800 mm in front of a 400 × 400 camera with f = 800 px: 1 mm on the board is 1 px, and
# board (X, Y) mm lands on pixel (X + 49.5, Y + 49.5), so marker 0's centre is at (49.5, 49.5) and the 300 px ROI
# is the image shifted by 49.5 px. Markers are 56 px (8 px per cell of the 7 × 7 ArUco original grid).
MARKER = 56
OFFSET = 49.5
BOARD = Board("DICT_ARUCO_ORIGINAL", float(MARKER), {0: (0, 0), 1: (300, 0), 2: (0, 300), 3: (300, 300)})
K = np.array([[800.0, 0.0, 200.0], [0.0, 800.0, 200.0], [0.0, 0.0, 1.0]])
PEN = (150.0, 140.0, 80.0, 20.0, 30.0)  # ground truth in ROI pixels


def rbox_mask(shape: tuple[int, ...], box: np.ndarray) -> np.ndarray:
    """Pixels inside rotated box ``box`` (vertices to 1/16 px)."""
    m = np.zeros(shape[:2], np.uint8)
    cv2.fillPoly(m, [np.round(rbox_to_corners(box) * 16).astype(np.int32)], 1, shift=4)
    return m.astype(bool)


def render(hidden: tuple[int, ...] = (), markers: bool = True) -> np.ndarray:
    """A white board with markers (except ``hidden``) and one dark pen at :data:`PEN`."""
    img = np.full((400, 400, 3), 235, np.uint8)
    for i, (x, y) in BOARD.markers.items():
        if markers and i not in hidden:
            m = cv2.aruco.generateImageMarker(BOARD.aruco_dictionary(), i, MARKER)
            r0, c0 = int(y + OFFSET - MARKER / 2 + 0.5), int(x + OFFSET - MARKER / 2 + 0.5)
            img[r0:r0 + MARKER, c0:c0 + MARKER] = m[..., None]
    img[rbox_mask(img.shape, np.add(PEN, [OFFSET, OFFSET, 0, 0, 0]))] = 40
    return img


def make_recording(root: Path) -> Path:
    """Frames: 0 all markers, 1 marker ID1 hidden, 2 no markers at all, 3 no ground truth."""
    info = RecordingInfo("synthetic", CameraInfo(400, 400, K), BOARD, 300)
    writer = RecordingWriter(root, info)
    depth = np.full((400, 400), 800, np.uint16)
    depth[:100] = 0  # a quarter invalid
    gt = [GroundTruthObject(PEN, (100.0, 90.0, 15.0), 150.0, 1.0),
          GroundTruthObject((20, 20, 10, 4, 0), visible_fraction=0.3)]
    for i, img in enumerate([render(), render(hidden=(1,)), render(markers=False)]):
        writer.write(i, img, depth, timestamp_s=i / 10, objects=gt)
    writer.write(3, render(), depth, timestamp_s=0.3)
    return root


def check_json(path: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    assert cli_main(["dataset", "check", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


# --- made-up recordings ---------------------------------------------------------------------------------------


def test_check_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = make_recording(tmp_path / "rec")
    s = check_json(rec, capsys)
    assert {k: s[k] for k in ("source", "frames", "frames_with_ground_truth", "objects", "difficult")} == {
        "source": "synthetic", "frames": 4, "frames_with_ground_truth": 3, "objects": 6, "difficult": 3}
    assert s["depth_valid_fraction"] == 0.75
    assert s["camera"] == {"width": 400, "height": 400, "K": K.tolist(), "depth_unit_mm": 1.0}
    assert s["board"] == BOARD.to_json()
    assert cli_main(["dataset", "check", str(rec)]) == 0
    text = capsys.readouterr().out
    assert "camera     400x400, K fx 800 fy 800 cx 200 cy 200" in text
    assert "frames     4, 3 with ground truth" in text and "objects    6, 3 difficult" in text
    assert "75.0 % of pixels valid" in text


def truncate_png(rec: Path) -> Path:
    path = rec / "frames" / "000001.color.png"
    path.write_bytes(path.read_bytes()[:200])
    return path


def break_json(rec: Path) -> Path:
    path = rec / "frames" / "000002.json"
    path.write_text('{"timestamp_s": 0.2, "objects": [')
    return path


def angle_180(rec: Path) -> Path:
    path = rec / "frames" / "000000.json"
    meta = json.loads(path.read_text())
    meta["objects"][0]["rbox"][4] = 180.0
    path.write_text(json.dumps(meta))
    return path


def width_over_length(rec: Path) -> Path:
    path = rec / "frames" / "000001.json"
    meta = json.loads(path.read_text())
    meta["objects"][1]["rbox"][2:4] = [4, 10]
    path.write_text(json.dumps(meta))
    return path


def drop_recording_json(rec: Path) -> Path:
    (rec / "recording.json").unlink()
    return rec / "recording.json"


def small_depth(rec: Path) -> Path:
    path = rec / "frames" / "000003.depth.png"
    cv2.imwrite(str(path), np.zeros((10, 10), np.uint16))
    return path


@pytest.mark.parametrize("corrupt", [truncate_png, break_json, angle_180, width_over_length, drop_recording_json,
                                     small_depth])
def test_check_malformed_recording_names_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  corrupt: Callable[[Path], Path]) -> None:
    rec = make_recording(tmp_path / "rec")
    bad = corrupt(rec)
    for argv in (["dataset", "check", str(rec)], ["dataset", "check", str(rec), "--json"]):
        assert cli_main(argv) == 1
        out, err = capsys.readouterr()
        assert out == ""
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: "), err


def test_roi_set_with_board_pose_fallback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = make_recording(tmp_path / "rec")
    out = tmp_path / "set"
    assert cli_main(["dataset", "roi", str(rec), "--out", str(out)]) == 0
    report = capsys.readouterr().out
    assert "wrote 2 ROI images (300x300 px, 4 objects)" in report and "1 with markers predicted" in report
    assert "skipped 1 frames without ground truth" in report
    assert "skipped 1 frames whose markers could not be resolved: 000002" in report
    s = read_rbox_set(out)
    assert s.classes == ["pen"] and [i.image.name for i in s.images] == ["000000.png", "000001.png"]
    expected = np.array([PEN, (20, 20, 10, 4, 0)])
    for item in s.images:  # frame 1 has marker ID1 hidden: its ROI corner comes from the board pose
        np.testing.assert_allclose(item.boxes, expected)
        np.testing.assert_array_equal(item.class_ids, [1, 1])
        roi = cv2.cvtColor(cv2.imread(str(item.image)), cv2.COLOR_BGR2GRAY)
        assert roi.shape == (300, 300)
        inner, near, far = (rbox_mask(roi.shape, np.add(PEN, [0, 0, 2 * g, 2 * g, 0])) for g in (-3, 2, 6))
        assert roi[inner].mean() < 60  # the pen is where its ground truth says
        assert roi[far & ~near].mean() > 200


def test_roi_size_scales_boxes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = make_recording(tmp_path / "rec")
    assert cli_main(["dataset", "roi", str(rec), "--out", str(tmp_path / "set"), "--size", "150"]) == 0
    item = read_rbox_set(tmp_path / "set").images[0]
    assert cv2.imread(str(item.image)).shape == (150, 150, 3)
    np.testing.assert_allclose(item.boxes[0], [75, 70, 40, 10, 30])
    assert cli_main(["dataset", "roi", str(rec), "--out", str(tmp_path / "x"), "--classes", "cap"]) == 1
    err = capsys.readouterr().err
    assert f"error: {rec / 'frames' / '000000.json'}: class 'pen' is not one of the set's classes (cap)" in err
    assert not (tmp_path / "x").exists()


def test_roi_without_any_resolvable_frame_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    writer = RecordingWriter(tmp_path / "rec", RecordingInfo("synthetic", CameraInfo(400, 400, K), BOARD, 300))
    writer.write(0, render(markers=False), np.zeros((400, 400), np.uint16), timestamp_s=0.0,
                 objects=[GroundTruthObject(PEN)])
    assert cli_main(["dataset", "roi", str(tmp_path / "rec"), "--out", str(tmp_path / "set")]) == 1
    assert "no frame with ground truth and resolvable markers" in capsys.readouterr().err


def test_show_draws_each_labelled_frame_with_its_classes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = make_recording(tmp_path / "rec")
    out = tmp_path / "pictures"
    assert cli_main(["dataset", "show", str(rec), "--out", str(out)]) == 0
    report = capsys.readouterr().out
    assert f"wrote 2 pictures (pen) to {out}" in report and "skipped 1 frames without ground truth" in report
    assert "skipped 1 frames whose markers could not be resolved: 000002" in report
    assert sorted(p.name for p in out.iterdir()) == ["000000.png", "000001.png"]
    img = cv2.imread(str(out / "000000.png"))
    assert img.shape == (600, 600, 3)  # the ROI x2
    edge = rbox_to_corners(scale_rboxes(np.array([PEN]), 2.0))[0][:2].mean(axis=0)
    x, y = np.rint(edge).astype(int)  # the middle of the pen's first side: drawn in the first class's colour
    assert (np.abs(img[y - 2:y + 3, x - 2:x + 3].astype(int) - CLASS_COLOURS[0]).sum(axis=-1) < 60).any()
    assert cli_main(["dataset", "show", str(rec), "--out", str(tmp_path / "one"), "--frames", "1"]) == 0
    assert [p.name for p in (tmp_path / "one").iterdir()] == ["000000.png"]


def test_show_sees_a_grasp_point_through_the_camera() -> None:
    """Fronto-parallel board 800 mm away, f = 800 px, camera above board (150.5, 150.5) mm: a point 80 mm above
    board (100, 90) lies at 800 · (X − 150.5) / (800 − 80) + 150.5 ROI px (higher: further from the centre)."""
    view = locate_roi(MarkerDetector(BOARD), render(), K, None, 300)
    assert view is not None
    (u, v), = grasp_points_roi(view, np.array([[100.0, 90.0, 80.0]]), K, None)
    assert (u, v) == pytest.approx((800 * (100 - 150.5) / 720 + 150.5, 800 * (90 - 150.5) / 720 + 150.5), abs=0.3)


def inside(points: np.ndarray, boxes: np.ndarray, margin: float) -> np.ndarray:
    """Whether each point lies in its rotated box, grown by ``margin`` px on every side."""
    cx, cy, length, width, angle = np.asarray(boxes, float).T
    a = np.radians(angle)
    dx, dy = points[:, 0] - cx, points[:, 1] - cy
    along, across = dx * np.cos(a) + dy * np.sin(a), -dx * np.sin(a) + dy * np.cos(a)
    return (np.abs(along) <= length / 2 + margin) & (np.abs(across) <= width / 2 + margin)


def test_shown_grasp_points_of_generated_parts_lie_on_them(tmp_path: Path) -> None:
    """A spec's scenes, as a reviewer checks them: each part's grasp point, seen through the camera, is in its box."""
    rec = tmp_path / "rec"
    assert cli_main(["synth", "--out", str(rec), "--frames", "2", "--seed", "5", "--quiet", "--part",
                     "config/parts/aa-cell.toml", "--part", "config/parts/m8x40-hex-bolt.toml"]) == 0
    recording = Recording(rec)
    detector, checked = MarkerDetector(recording.info.board), 0
    for frame in recording:
        view = locate_roi(detector, frame.color, frame.K, recording.info.camera.dist, recording.info.roi_size_px)
        assert view is not None and frame.objects
        grasp = grasp_points_roi(view, np.array([o.position_mm for o in frame.objects]), frame.K,
                                 recording.info.camera.dist)
        assert inside(grasp, np.array([o.rbox for o in frame.objects]), margin=0.5).all()
        checked += len(frame.objects)
    assert checked >= 4
    assert cli_main(["dataset", "show", str(rec), "--out", str(tmp_path / "pictures")]) == 0


# --- the real frame (../shared/real/paper_scene_1, read-only) -------------------------------------------------


def test_check_real_recording(real_scene: Path, capsys: pytest.CaptureFixture[str]) -> None:
    s = check_json(real_scene, capsys)
    assert s["source"] == "realsense-d455"
    assert (s["camera"]["width"], s["camera"]["height"]) == (640, 480)
    assert s["camera"]["K"][0] == [379.5, 0.0, 319.9]
    assert (s["frames"], s["frames_with_ground_truth"], s["objects"], s["difficult"]) == (1, 1, 3, 0)
    assert 0.7 < s["depth_valid_fraction"] < 0.9
    assert s["board"]["markers"]["1"] == [550.0, 0.0]
    assert cli_main(["dataset", "check", str(real_scene)]) == 0
    assert "source     realsense-d455" in capsys.readouterr().out


def test_roi_real_recording_with_marker_id1_hidden(real_scene: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "set"
    assert cli_main(["dataset", "roi", str(real_scene), "--out", str(out)]) == 0
    assert "wrote 1 ROI images (300x300 px, 3 objects)" in capsys.readouterr().out
    (item,) = read_rbox_set(out).images
    truth = [o.rbox for o in Recording(real_scene).read_meta(0)["objects"]]
    np.testing.assert_allclose(item.boxes, truth, atol=1e-6)
    roi = cv2.imread(str(item.image))
    assert roi.shape == (300, 300, 3)
    reference = cv2.imread(str(real_scene / "roi.png"))  # warped with ID1 recovered by hand (labelling_details)
    assert np.abs(roi.astype(int) - reference).mean() < 3.0


def test_show_real_recording_grasp_points_lie_on_the_pens(real_scene: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["dataset", "show", str(real_scene), "--out", str(tmp_path)]) == 0
    assert "wrote 1 pictures (pen)" in capsys.readouterr().out
    recording = Recording(real_scene)
    frame = recording.read(0)
    view = locate_roi(MarkerDetector(recording.info.board), frame.color, frame.K, recording.info.camera.dist, 300)
    assert view is not None and frame.objects
    grasp = grasp_points_roi(view, np.array([o.position_mm for o in frame.objects]), frame.K,
                             recording.info.camera.dist)
    assert inside(grasp, np.array([o.rbox for o in frame.objects]), margin=0.5).all()
