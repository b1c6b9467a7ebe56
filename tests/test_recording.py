"""daemon.recording (binpick-recording/1): round trip, every malformed input, atomic writes, the real frame."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from daemon import atomic
from daemon.board import Board
from daemon.recording import (
    FORMAT,
    CameraInfo,
    GroundTruthObject,
    Recording,
    RecordingError,
    RecordingInfo,
    RecordingWriter,
)

W, H = 32, 24
K0 = np.array([[40.0, 0.0, 15.5], [0.0, 41.0, 11.5], [0.0, 0.0, 1.0]])
K1 = np.array([[42.0, 0.0, 16.0], [0.0, 42.5, 12.0], [0.0, 0.0, 1.0]])


def make_info(depth_unit_mm: float = 1.0) -> RecordingInfo:
    return RecordingInfo(
        source="synthetic",
        camera=CameraInfo(W, H, K0, np.array([0.1, -0.05, 0.001, 0.002, 0.0]), depth_unit_mm),
        board=Board(dictionary="DICT_4X4_50", marker_size_mm=40.0,
                    markers={0: (0.0, 0.0), 1: (600.0, 0.0), 2: (0.0, 590.0), 3: (600.0, 590.0)}),
        roi_size_px=256,
    )


def images(i: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(i)
    color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (H, W), dtype=np.uint16)
    depth[0, :4] = 0
    return color, depth


OBJECTS = [
    GroundTruthObject(rbox=(120.5, 80.25, 70.0, 18.0, 37.5), position_mm=(227.8, 425.7, 16.9), yaw_deg=142.5,
                      visible_fraction=0.93, class_name="pen", tilt_deg=-12.25),
    GroundTruthObject(rbox=(10.0, 20.0, 30.0, 10.0, 0.0), position_mm=None, yaw_deg=None, visible_fraction=0.4,
                      class_name="marker-cap"),
    GroundTruthObject(rbox=(50.0, 60.0, 40.0, 12.0, 90.0), visible_fraction=0.8, marked_difficult=True),
]


def make_recording(root: Path, n: int = 3, depth_unit_mm: float = 1.0) -> Path:
    """``n`` frames; frame 1 overrides K and has ground truth and extra keys."""
    writer = RecordingWriter(root, make_info(depth_unit_mm))
    for i in range(n):
        color, depth = images(i)
        if i == 1:
            writer.write(i, color, depth, timestamp_s=0.5 * i, K=K1, objects=OBJECTS,
                         extra={"exposure_us": 8000, "note": "gloves on", "tags": ["a", "b"]})
        else:
            writer.write(i, color, depth, timestamp_s=0.5 * i)
    return root


@pytest.fixture
def rec(tmp_path: Path) -> Path:
    return make_recording(tmp_path / "rec")


def frame_file(root: Path, i: int, suffix: str) -> Path:
    return root / "frames" / f"{i:06d}.{suffix}"


def expect_error(path: Path, fn: Any, *fragments: str) -> RecordingError:
    """``fn()`` raises a RecordingError naming ``path`` and containing every fragment."""
    with pytest.raises(RecordingError) as info:
        fn()
    e = info.value
    assert e.path == str(path)
    assert str(e).startswith(f"{path}: ")
    for f in fragments:
        assert f in str(e)
    return e


def edit_json(path: Path, change: Any) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


# --- round trip -----------------------------------------------------------------------------------------------------

def test_round_trip(rec: Path) -> None:
    r = Recording(rec)
    assert len(r) == 3 and r.indices == [0, 1, 2]
    info = r.info
    assert info.source == "synthetic"
    assert (info.camera.width, info.camera.height) == (W, H)
    np.testing.assert_array_equal(info.camera.K, K0)
    np.testing.assert_array_equal(info.camera.dist, [0.1, -0.05, 0.001, 0.002, 0.0])
    assert info.camera.depth_unit_mm == 1.0
    assert info.board == make_info().board
    assert info.roi_size_px == 256
    frames = list(r)
    assert [f.index for f in frames] == [0, 1, 2]
    for f in frames:
        color, depth = images(f.index)
        np.testing.assert_array_equal(f.color, color)
        np.testing.assert_array_equal(f.depth, depth)
        assert f.color.dtype == np.uint8 and f.depth.dtype == np.uint16
        assert f.timestamp_s == 0.5 * f.index
    np.testing.assert_array_equal(frames[0].K, K0)  # the recording's K ...
    np.testing.assert_array_equal(frames[1].K, K1)  # ... unless the frame overrides it
    assert frames[0].objects is None and frames[0].extra == {}
    assert frames[1].objects == OBJECTS
    assert [o.difficult for o in frames[1].objects] == [False, True, True]  # hidden, or marked by the labeller
    assert frames[1].extra == {"exposure_us": 8000, "note": "gloves on", "tags": ["a", "b"]}


def test_empty_objects_list_is_ground_truth_with_no_objects(tmp_path: Path) -> None:
    writer = RecordingWriter(tmp_path, make_info())
    writer.write(0, *images(0), timestamp_s=1.0, objects=[])
    assert Recording(tmp_path).read(0).objects == []


def test_json_on_disk_follows_formats_md(rec: Path) -> None:
    meta = json.loads((rec / "recording.json").read_text())
    assert meta["format"] == FORMAT == "binpick-recording/1"
    assert meta["board"]["markers"] == {"0": [0.0, 0.0], "1": [600.0, 0.0], "2": [0.0, 590.0], "3": [600.0, 590.0]}
    frame = json.loads(frame_file(rec, 1, "json").read_text())
    assert frame["objects"][0] == {"rbox": [120.5, 80.25, 70.0, 18.0, 37.5], "position_mm": [227.8, 425.7, 16.9],
                                   "yaw_deg": 142.5, "tilt_deg": -12.25, "visible_fraction": 0.93, "class": "pen"}
    assert set(frame["objects"][1]) == {"rbox", "visible_fraction", "class"}  # optional fields left out


def test_minimal_hand_written_recording(tmp_path: Path) -> None:
    """Optional keys (dist, depth_unit_mm, roi, source, timestamp_s, class) take their defaults."""
    (tmp_path / "frames").mkdir()
    (tmp_path / "recording.json").write_text(json.dumps({
        "format": FORMAT, "camera": {"width": W, "height": H, "K": K0.tolist()},
        "board": {"markers": {"0": [0, 0], "1": [5, 0], "2": [0, 5], "3": [5, 5]}}}))
    color, depth = images(0)
    cv2.imwrite(str(frame_file(tmp_path, 0, "color.png")), color)
    cv2.imwrite(str(frame_file(tmp_path, 0, "depth.png")), depth)
    frame_file(tmp_path, 0, "json").write_text(json.dumps({"objects": [{"rbox": [1, 2, 3, 1, 0]}]}))
    r = Recording(tmp_path)
    assert r.info.source == "unknown" and r.info.roi_size_px == 300 and r.info.camera.depth_unit_mm == 1.0
    np.testing.assert_array_equal(r.info.camera.dist, np.zeros(5))
    f = r.read(0)
    assert f.timestamp_s == 0.0
    assert f.objects == [GroundTruthObject(rbox=(1.0, 2.0, 3.0, 1.0, 0.0))]


def test_writer_refuses_wrong_images(tmp_path: Path) -> None:
    writer = RecordingWriter(tmp_path, make_info())
    color, depth = images(0)
    with pytest.raises(ValueError, match="colour"):
        writer.write(0, color.astype(np.uint16), depth, timestamp_s=0)
    with pytest.raises(ValueError, match="depth"):
        writer.write(0, color, depth[:-1], timestamp_s=0)
    assert len(Recording(tmp_path)) == 0


# --- malformed recording.json ---------------------------------------------------------------------------------------

def test_root_not_a_directory(tmp_path: Path) -> None:
    expect_error(tmp_path / "absent", lambda: Recording(tmp_path / "absent"), "not a directory")


def test_missing_recording_json(rec: Path) -> None:
    (rec / "recording.json").unlink()
    expect_error(rec / "recording.json", lambda: Recording(rec), "file missing")


@pytest.mark.parametrize("text", ["{", "", '{"format": "binpick-recording/1",}', "\xff"])
def test_bad_json(rec: Path, text: str) -> None:
    (rec / "recording.json").write_text(text, encoding="latin-1")
    expect_error(rec / "recording.json", lambda: Recording(rec))


def test_not_an_object(rec: Path) -> None:
    (rec / "recording.json").write_text("[1, 2]")
    expect_error(rec / "recording.json", lambda: Recording(rec), "expected a JSON object")


@pytest.mark.parametrize("tag", ["binpick-recording/2", None, 1])
def test_wrong_format_tag(rec: Path, tag: Any) -> None:
    edit_json(rec / "recording.json", lambda d: d.update(format=tag) if tag is not None else d.pop("format"))
    expect_error(rec / "recording.json", lambda: Recording(rec), "format: expected 'binpick-recording/1'")


@pytest.mark.parametrize(("change", "fragment"), [
    (lambda d: d.pop("camera"), "camera: missing"),
    (lambda d: d["camera"].pop("K"), "camera.K: expected"),
    (lambda d: d["camera"].update(K=[[1, 0, 0], [0, 1, 0]]), "camera.K: expected finite numbers of shape (3, 3)"),
    (lambda d: d["camera"].update(K=[1, 2, 3, 4, 5, 6, 7, 8, 9]), "shape (9,)"),
    (lambda d: d["camera"].update(K=[[1, 0, 0], [0, 1], [0, 0, 1]]), "camera.K: expected"),
    (lambda d: d["camera"].update(K=[["a", 0, 0], [0, 1, 0], [0, 0, 1]]), "camera.K: expected"),
    (lambda d: d["camera"].update(dist=[0, 0]), "camera.dist: expected"),
    (lambda d: d["camera"].pop("width"), "camera.width/height: expected integers"),
    (lambda d: d["camera"].update(depth_unit_mm=0), "camera.depth_unit_mm: expected a positive number"),
    (lambda d: d["camera"].update(depth_unit_mm="1"), "camera.depth_unit_mm: expected a positive number"),
    (lambda d: d["board"]["markers"].update({"1": [1]}), "board.markers.1: expected an array of 2 values"),
    (lambda d: d["board"].update(colour="red"), "board.colour: unknown key"),
    (lambda d: d.pop("board"), "board: expected a table"),
    (lambda d: d["board"].update(dictionary="DICT_NOPE"), "board.dictionary: unknown ArUco dictionary"),
    (lambda d: d["board"]["markers"].pop("3"), "board.markers: markers [3] missing"),
    (lambda d: d["roi"].update(size_px=8), "roi.size_px: expected an integer >= 32"),
])
def test_bad_recording_json(rec: Path, change: Any, fragment: str) -> None:
    edit_json(rec / "recording.json", change)
    expect_error(rec / "recording.json", lambda: Recording(rec), fragment)


def test_missing_frames_folder(rec: Path) -> None:
    for p in (rec / "frames").iterdir():
        p.unlink()
    (rec / "frames").rmdir()
    expect_error(rec / "frames", lambda: Recording(rec), "folder missing")


# --- malformed frames ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", ["color.png", "depth.png"])
def test_missing_image(rec: Path, suffix: str) -> None:
    frame_file(rec, 2, suffix).unlink()
    r = Recording(rec)
    assert r.indices == [0, 1, 2]  # the frame is listed (its json exists) ...
    expect_error(frame_file(rec, 2, suffix), lambda: r.read(2), "file missing")  # ... and reading it says why
    with pytest.raises(RecordingError):
        list(r)


def _replace_image(rec: Path, suffix: str, image: np.ndarray) -> Path:
    path = frame_file(rec, 0, suffix)
    assert cv2.imwrite(str(path), image)
    return path


def test_colour_saved_as_16_bit(rec: Path) -> None:
    path = _replace_image(rec, "color.png", images(0)[0].astype(np.uint16) * 257)
    expect_error(path, lambda: Recording(rec).read(0), "expected 8-bit samples, got uint16")


def test_colour_saved_as_grey(rec: Path) -> None:
    path = _replace_image(rec, "color.png", images(0)[0][:, :, 0])
    expect_error(path, lambda: Recording(rec).read(0), "expected 3 channel(s), got 1")


def test_colour_with_alpha(rec: Path) -> None:
    path = _replace_image(rec, "color.png", cv2.cvtColor(images(0)[0], cv2.COLOR_BGR2BGRA))
    expect_error(path, lambda: Recording(rec).read(0), "expected 3 channel(s), got 4")


def test_depth_saved_as_8_bit(rec: Path) -> None:
    path = _replace_image(rec, "depth.png", (images(0)[1] >> 8).astype(np.uint8))
    expect_error(path, lambda: Recording(rec).read(0), "expected 16-bit samples, got uint8")


def test_depth_saved_as_3_channels(rec: Path) -> None:
    path = _replace_image(rec, "depth.png", np.dstack([images(0)[1]] * 3))
    expect_error(path, lambda: Recording(rec).read(0), "expected 1 channel(s), got 3")


@pytest.mark.parametrize("suffix", ["color.png", "depth.png"])
def test_size_mismatch(rec: Path, suffix: str) -> None:
    color, depth = images(0)
    path = _replace_image(rec, suffix, (color if suffix == "color.png" else depth)[:-2, :-1])
    expect_error(path, lambda: Recording(rec).read(0), f"size {W - 1}x{H - 2} does not match",
                 f"camera {W}x{H}")


@pytest.mark.parametrize("data", [b"", b"not a png at all", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40])
@pytest.mark.parametrize("suffix", ["color.png", "depth.png"])
def test_garbage_bytes(rec: Path, suffix: str, data: bytes) -> None:
    path = frame_file(rec, 0, suffix)
    path.write_bytes(data)
    expect_error(path, lambda: Recording(rec).read(0), "not a readable PNG image")


def test_truncated_png(rec: Path) -> None:
    path = frame_file(rec, 0, "color.png")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    expect_error(path, lambda: Recording(rec).read(0))


@pytest.mark.parametrize(("change", "fragment"), [
    (lambda d: d["objects"][0].update(rbox=[1, 2, 3, 4]), "objects[0].rbox: expected finite numbers of shape (5,)"),
    (lambda d: d["objects"][1].update(rbox=[1, 2, 3, 4, 5, 6]), "objects[1].rbox: expected"),
    (lambda d: d["objects"][0].update(rbox=[1, 2, "x", 4, 5]), "objects[0].rbox: expected"),
    (lambda d: d["objects"][0].pop("rbox"), "objects[0]: expected an object with an 'rbox'"),
    (lambda d: d["objects"][0].update(visible_fraction=1.2),
     "objects[0].visible_fraction: expected a number in [0, 1]"),
    (lambda d: d["objects"][1].update(visible_fraction=-0.1), "objects[1].visible_fraction"),
    (lambda d: d["objects"][0].update(visible_fraction="all"), "objects[0].visible_fraction"),
    (lambda d: d["objects"][0].update(position_mm=[1, 2]), "objects[0].position_mm: expected"),
    (lambda d: d["objects"][0].update(yaw_deg="north"), "objects[0].yaw_deg: expected a number"),
    (lambda d: d["objects"][0].update(tilt_deg=90), "objects[0].tilt_deg: expected a number in (-90, 90)"),
    (lambda d: d["objects"][1].update(tilt_deg="up"), "objects[1].tilt_deg: expected a number in (-90, 90)"),
    (lambda d: d["objects"][0].update(tilt_deg=True), "objects[0].tilt_deg: expected a number"),
    (lambda d: d["objects"][2].update(difficult="yes"), "objects[2].difficult: expected true or false"),
    (lambda d: d.update(objects={"rbox": [1, 2, 3, 4, 5]}), "objects: expected an array"),
    (lambda d: d.update(K=[[1, 0], [0, 1]]), "K: expected finite numbers of shape (3, 3)"),
    (lambda d: d.update(timestamp_s="noon"), "timestamp_s: expected a number"),
])
def test_bad_frame_json(rec: Path, change: Any, fragment: str) -> None:
    path = frame_file(rec, 1, "json")
    edit_json(path, change)
    expect_error(path, lambda: Recording(rec).read(1), fragment)


@pytest.mark.parametrize("text", ["{", "[]", "null"])
def test_frame_json_malformed(rec: Path, text: str) -> None:
    path = frame_file(rec, 0, "json")
    path.write_text(text)
    expect_error(path, lambda: Recording(rec).read(0))


def test_unrelated_files_are_not_frames(rec: Path) -> None:
    for name in ("notes.json", "1.json", "0000001.json", ".000003.json.abc.tmp", "000004.json.bak"):
        (rec / "frames" / name).write_text("{}")
    assert Recording(rec).indices == [0, 1, 2]


# --- atomic writes ------------------------------------------------------------------------------------------------

def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_interrupted_replace_keeps_previous_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "state.json"
    atomic.write_json_atomic(target, {"version": 1})

    def fail(src: str, dst: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", fail)
    with pytest.raises(OSError, match="No space"):
        atomic.write_json_atomic(target, {"version": 2})
    assert json.loads(target.read_text()) == {"version": 1}
    assert leftovers(tmp_path) == []


class _HalfWriter:
    """A file that writes half of what it is given, then fails (a full disk or a kill mid-write)."""

    def __init__(self, f: Any, exc: BaseException) -> None:
        self._f, self._exc = f, exc

    def __enter__(self) -> _HalfWriter:
        return self

    def __exit__(self, *a: object) -> None:
        self._f.close()

    def write(self, data: bytes) -> int:
        self._f.write(data[: len(data) // 2])
        self._f.flush()
        raise self._exc

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_interrupted_write_keeps_previous_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               exc: BaseException) -> None:
    target = tmp_path / "000000.color.png"
    color = images(0)[0]
    atomic.write_png_atomic(target, color)
    before = target.read_bytes()
    real_fdopen = os.fdopen
    monkeypatch.setattr(atomic.os, "fdopen", lambda fd, *a, **k: _HalfWriter(real_fdopen(fd, *a, **k), exc))
    with pytest.raises(type(exc)):
        atomic.write_png_atomic(target, 255 - color)
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert leftovers(tmp_path) == []


def test_interrupted_frame_is_not_listed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = make_recording(tmp_path / "rec", n=2)
    real_replace = os.replace

    def replace(src: str, dst: str) -> None:
        if str(dst).endswith("000002.json"):
            raise KeyboardInterrupt  # killed after the images were in place, before the frame's json
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        RecordingWriter(root, make_info()).write(2, *images(2), timestamp_s=1.0)
    monkeypatch.undo()
    assert frame_file(root, 2, "color.png").is_file() and frame_file(root, 2, "depth.png").is_file()
    assert not frame_file(root, 2, "json").exists()
    assert leftovers(root / "frames") == [] and leftovers(root) == []
    r = Recording(root)
    assert r.indices == [0, 1]
    assert [f.index for f in r] == [0, 1]


def test_interrupted_image_write_leaves_no_frame(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = make_recording(tmp_path / "rec", n=1)
    real_fdopen = os.fdopen
    monkeypatch.setattr(atomic.os, "fdopen",
                        lambda fd, *a, **k: _HalfWriter(real_fdopen(fd, *a, **k), OSError(5, "I/O error")))
    with pytest.raises(OSError):
        RecordingWriter(root, make_info()).write(1, *images(1), timestamp_s=1.0)
    monkeypatch.undo()
    assert sorted(p.name for p in (root / "frames").iterdir()) == ["000000.color.png", "000000.depth.png",
                                                                   "000000.json"]
    assert Recording(root).indices == [0]


# --- the real frame of the paper's cell ----------------------------------------------------------------------------

def test_real_scene(real_scene: Path) -> None:
    r = Recording(real_scene)
    assert r.indices == [0]
    assert r.info.source == "realsense-d455"
    assert (r.info.camera.width, r.info.camera.height) == (640, 480)
    np.testing.assert_allclose(r.info.camera.K, [[379.5, 0, 319.9], [0, 379.2, 242.0], [0, 0, 1]])
    assert r.info.board.dictionary == "DICT_ARUCO_ORIGINAL" and r.info.board.marker_size_mm == 48.0
    assert r.info.board.markers == {0: (0.0, 0.0), 1: (550.0, 0.0), 2: (0.0, 550.0), 3: (550.0, 550.0)}
    f = r.read(0)
    assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
    assert f.depth.shape == (480, 640) and f.depth.dtype == np.uint16
    valid = f.depth[f.depth > 0]
    assert valid.size > 0.5 * f.depth.size
    assert 700 < np.median(valid) < 900  # the board is ~792 mm from the camera
    np.testing.assert_allclose(f.K, r.info.camera.K)
    assert f.objects is not None and len(f.objects) == 3
    assert [o.rbox[0] for o in f.objects] == pytest.approx([123.91, 207.0, 245.46])  # file order kept
    assert all(o.class_name == "pen" and o.position_mm is not None and o.yaw_deg is not None for o in f.objects)
    assert all(o.rbox[2] >= o.rbox[3] and 0 <= o.rbox[4] < 180 for o in f.objects)
    assert not any(o.difficult for o in f.objects)
