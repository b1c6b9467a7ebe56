"""``binpick label``: the labeller's API against its real server on loopback, the JSON it writes, the saves it
refuses (the file then byte for byte as it was), the real D455 frame labelled through it, and the command."""

from __future__ import annotations

import http.client
import json
import subprocess
import sys
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from helpers.env import PROJECT_ROOT
from helpers.labeller import copy_unlabelled, get_json, post, serving, synth_recording
from helpers.processes import sigterm

from daemon.geometry.iou import ariou180_matrix
from daemon.recording import Recording


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_recording(tmp_path_factory.mktemp("synth") / "rec")


@pytest.fixture
def truth(generated: Path, tmp_path: Path) -> dict[int, list[dict[str, Any]]]:
    """A copy of the generated recording in ``tmp_path/rec`` whose frame 1 is not labelled yet; its true objects."""
    return copy_unlabelled(generated, tmp_path / "rec", frames=(1,))


@pytest.fixture
def url(truth: dict[int, list[dict[str, Any]]], tmp_path: Path) -> Iterator[str]:
    with serving(tmp_path / "rec") as base:
        yield base


def frame_json(root: Path, index: int) -> Path:
    return root / "frames" / f"{index:06d}.json"


def nearest(saved: list[dict[str, Any]], labels: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """For each saved object, the label it overlaps most (ArIoU180)."""
    iou = ariou180_matrix(np.array([o["rbox"] for o in saved]), np.array([o["rbox"] for o in labels]))
    return [labels[int(j)] for j in iou.argmax(axis=1)]


def position_errors_mm(saved: list[dict[str, Any]], labels: list[dict[str, Any]]) -> np.ndarray:
    return np.array([np.linalg.norm(np.subtract(s["position_mm"], t["position_mm"]))
                     for s, t in zip(saved, nearest(saved, labels), strict=True)])


def test_lists_frames_and_prefills_boxes(url: str, tmp_path: Path) -> None:
    meta = get_json(url + "api/frames")
    assert meta["classes"] == ["pen"] and meta["roi_size_px"] == 300
    assert meta["frames"] == [{"index": 0, "labelled": True}, {"index": 1, "labelled": False}]
    labelled = get_json(url + "api/frames/0")
    on_disk = json.loads(frame_json(tmp_path / "rec", 0).read_text())["objects"]
    assert labelled["source"] == "labels" and labelled["roi"] is True
    assert [o["rbox"] for o in labelled["objects"]] == [o["rbox"] for o in on_disk]
    assert [o["visible_fraction"] for o in labelled["objects"]] == [o["visible_fraction"] for o in on_disk]
    model = get_json(url + "api/frames/1")
    assert model["source"] == "model" and len(model["objects"]) >= 2
    assert all(o["class"] == "pen" and o["difficult"] is False for o in model["objects"])
    with urllib.request.urlopen(url + "api/frames/1/roi.png", timeout=30) as r:
        roi = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
    assert roi.shape == (300, 300, 3)


def test_prefilled_boxes_are_the_parts(url: str, truth: dict[int, list[dict[str, Any]]]) -> None:
    """The model's boxes on the unlabelled frame lie on the generated parts: a start, not noise."""
    boxes = np.array([o["rbox"] for o in get_json(url + "api/frames/1")["objects"]])
    iou = ariou180_matrix(boxes, np.array([o["rbox"] for o in truth[1] if o["visible_fraction"] >= 0.5]))
    assert (iou.max(axis=0) > 0.5).all()


def test_save_writes_posed_objects_and_keeps_the_other_keys(url: str, tmp_path: Path,
                                                            truth: dict[int, list[dict[str, Any]]]) -> None:
    path = frame_json(tmp_path / "rec", 1)
    before = json.loads(path.read_text())
    objects = get_json(url + "api/frames/1")["objects"]
    objects[0]["difficult"] = True
    status, answer = post(url + "api/frames/1", {"objects": objects})
    assert status == 200 and answer["saved"] == len(objects)
    after = json.loads(path.read_text())
    assert {k: v for k, v in after.items() if k != "objects"} == before  # timestamp, K, synthetic… as they were
    assert after["objects"] == answer["objects"]
    saved = after["objects"]
    np.testing.assert_allclose([o["rbox"] for o in saved], [o["rbox"] for o in objects], atol=1e-3)
    assert all(o["class"] == "pen" and o["visible_fraction"] == 1.0 for o in saved)
    assert [o.get("difficult", False) for o in saved] == [True] + [False] * (len(saved) - 1)
    # the daemon's own pose of each box: within a few mm of where the generator put the part
    assert position_errors_mm(saved, truth[1]).max() < 5.0
    frame = Recording(tmp_path / "rec").read(1)
    assert frame.objects is not None and frame.objects[0].difficult
    assert get_json(url + "api/frames")["frames"][1] == {"index": 1, "labelled": True}
    reopened = get_json(url + "api/frames/1")
    assert reopened["source"] == "labels" and [o["rbox"] for o in reopened["objects"]] == [o["rbox"] for o in saved]


def test_a_moved_box_is_posed_where_it_was_moved(url: str, tmp_path: Path) -> None:
    objects = get_json(url + "api/frames/0")["objects"]
    assert post(url + "api/frames/0", {"objects": objects})[0] == 200
    first = json.loads(frame_json(tmp_path / "rec", 0).read_text())["objects"]
    objects[0]["rbox"][0] += 10.0  # 10 ROI px along +x: about 20 mm along board +x in the paper's cell
    assert post(url + "api/frames/0", {"objects": objects})[0] == 200
    moved = json.loads(frame_json(tmp_path / "rec", 0).read_text())["objects"]
    dx, dy, _ = np.subtract(moved[0]["position_mm"], first[0]["position_mm"])
    assert 15.0 < dx < 25.0 and abs(dy) < 5.0


def box(**change: Any) -> Callable[[list[dict[str, Any]]], Any]:
    """A save body: the frame's boxes with the first one changed."""
    def body(objects: list[dict[str, Any]]) -> Any:
        objects[0].update(change)
        return {"objects": objects}
    return body


MALFORMED: list[tuple[str, Callable[[list[dict[str, Any]]], Any], str]] = [
    ("outside the ROI", box(rbox=[5.0, 150.0, 60.0, 16.0, 0.0]), "objects[0].rbox: the box"),
    ("past the far edge", box(rbox=[290.0, 290.0, 40.0, 12.0, 45.0]), "reaches outside the 300 x 300 px ROI"),
    ("unknown class", box(**{"class": "bolt"}), "objects[0].class: unknown class 'bolt'; the model's classes are pen"),
    ("no class", lambda o: {"objects": [{"rbox": o[0]["rbox"]}]}, "objects[0].class: unknown class None"),
    ("NaN", lambda o: '{"objects": [{"rbox": [NaN, 1, 2, 1, 0], "class": "pen"}]}', "NaN is not a finite number"),
    ("Infinity", lambda o: '{"objects": [{"rbox": [1, 1, Infinity, 1, 0], "class": "pen"}]}', "Infinity is not"),
    ("overflow", lambda o: '{"objects": [{"rbox": [150, 150, 1e999, 1, 0], "class": "pen"}]}',
     "objects[0].rbox: expected finite numbers"),
    ("four numbers", box(rbox=[150.0, 150.0, 60.0, 16.0]), "objects[0].rbox: expected 5 numbers"),
    ("a string", box(rbox=[150.0, "150", 60.0, 16.0, 0.0]), "objects[0].rbox: expected 5 numbers"),
    ("a boolean", box(rbox=[150.0, 150.0, 60.0, 16.0, True]), "objects[0].rbox: expected 5 numbers"),
    ("zero width", box(rbox=[150.0, 150.0, 60.0, 0.0, 0.0]), "length and width must be > 0"),
    ("difficult not a bool", box(difficult="yes"), "objects[0].difficult: expected true or false"),
    ("visible fraction", box(visible_fraction=1.5), "objects[0].visible_fraction: expected a number in [0, 1]"),
    ("not JSON", lambda o: b"{objects: []", "the body is not valid JSON"),
    ("no objects", lambda o: {"boxes": o}, 'expected a JSON object {"objects": [...]}'),
    ("objects not a list", lambda o: {"objects": o[0]}, 'expected a JSON object {"objects": [...]}'),
    ("an object not a dict", lambda o: {"objects": [o[0], 3]}, "objects[1]: expected an object"),
]


@pytest.mark.parametrize(("what", "make", "message"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_a_malformed_save_is_refused_and_changes_nothing(url: str, tmp_path: Path, what: str,
                                                         make: Callable[[list[dict[str, Any]]], Any],
                                                         message: str) -> None:
    files = sorted((tmp_path / "rec" / "frames").glob("*.json"))
    before = [p.read_bytes() for p in files]
    for index in (0, 1):
        status, answer = post(url + f"api/frames/{index}", make(get_json(url + f"api/frames/{index}")["objects"]))
        assert status == 400, answer
        assert message in answer["error"]
    assert [p.read_bytes() for p in files] == before
    assert not list((tmp_path / "rec" / "frames").glob(".*"))  # no temporary file left behind


@pytest.mark.parametrize("index", ["2", "-1", "999999"])
def test_a_bad_frame_index_is_refused(url: str, tmp_path: Path, index: str) -> None:
    files = sorted((tmp_path / "rec" / "frames").glob("*.json"))
    before = [p.read_bytes() for p in files]
    status, answer = post(url + f"api/frames/{index}", {"objects": []})
    assert status == 400
    assert f"frame {int(index)}: no such frame" in answer["error"] and "(frames 0 .. 1)" in answer["error"]
    with pytest.raises(urllib.error.HTTPError) as e:
        get_json(url + f"api/frames/{index}")
    assert e.value.code == 400
    assert [p.read_bytes() for p in files] == before


def test_an_empty_save_labels_the_frame_as_holding_nothing(url: str, tmp_path: Path) -> None:
    assert post(url + "api/frames/1", {"objects": []}) == (200, {"index": 1, "saved": 0, "objects": []})
    assert Recording(tmp_path / "rec").read(1).objects == []


def test_the_real_frame_labelled_through_the_api(real_scene: Path, tmp_path: Path) -> None:
    """The D455 frame of ../shared/real (copied): its own labels re-saved, and the model's boxes saved on the frame
    stripped of them, both posed within a few mm of the labels' positions."""
    labels = json.loads(frame_json(real_scene, 0).read_text())["objects"]
    labelled = tmp_path / "labelled"
    copy_unlabelled(real_scene, labelled, frames=())
    with serving(labelled) as base:
        frame = get_json(base + "api/frames/0")
        assert frame["source"] == "labels" and len(frame["objects"]) == len(labels)
        assert post(base + "api/frames/0", {"objects": frame["objects"]})[0] == 200
    resaved = json.loads(frame_json(labelled, 0).read_text())["objects"]
    assert [o["rbox"] for o in resaved] == [o["rbox"] for o in labels]
    assert position_errors_mm(resaved, labels).max() < 4.0

    unlabelled = tmp_path / "unlabelled"
    copy_unlabelled(real_scene, unlabelled, frames=(0,))
    with serving(unlabelled) as base:
        frame = get_json(base + "api/frames/0")
        assert frame["source"] == "model" and len(frame["objects"]) == len(labels)
        assert post(base + "api/frames/0", {"objects": frame["objects"]})[0] == 200
    saved = json.loads(frame_json(unlabelled, 0).read_text())["objects"]
    assert len({id(t) for t in nearest(saved, labels)}) == len(labels)  # one box per pen
    assert position_errors_mm(saved, labels).max() < 5.0
    assert Recording(unlabelled).read(0).objects is not None


def test_the_command_serves_on_a_free_port_until_sigterm(truth: dict[int, list[dict[str, Any]]],
                                                         tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "label", str(tmp_path / "rec"), "--port", "0"],
                            cwd=PROJECT_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "at http://127.0.0.1:" in line, line + proc.stderr.read() if proc.poll() is not None else line
        base = line.split(" at ", 1)[1].split()[0]
        assert [f["index"] for f in get_json(base + "api/frames")["frames"]] == [0, 1]
    finally:
        code, _, err = sigterm(proc, timeout_s=20)
    assert code == 0, err


def test_the_command_refuses_a_missing_recording(tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "tools.cli", "label", str(tmp_path / "nowhere"), "--port", "0"],
                            cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 1 and f"{tmp_path / 'nowhere'}: not a directory" in result.stderr


def test_a_frame_without_markers_has_no_roi_and_cannot_be_saved(truth: dict[int, list[dict[str, Any]]],
                                                                 tmp_path: Path) -> None:
    color = tmp_path / "rec" / "frames" / "000001.color.png"
    cv2.imwrite(str(color), np.full((480, 640, 3), 128, np.uint8))  # the markers gone: a plain grey frame
    before = frame_json(tmp_path / "rec", 1).read_bytes()
    with serving(tmp_path / "rec") as base:
        frame = get_json(base + "api/frames/1")
        assert frame["roi"] is False and frame["objects"] == []
        assert "frame 1: its markers cannot be resolved" in frame["message"]
        status, answer = post(base + "api/frames/1", {"objects": []})
        assert status == 400 and "frame 1: its markers cannot be resolved" in answer["error"]
    assert frame_json(tmp_path / "rec", 1).read_bytes() == before


@pytest.mark.parametrize("port", ["70000", "-1", "http"])
def test_the_command_refuses_a_port_out_of_range(port: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tools.cli import main as binpick

    with pytest.raises(SystemExit) as info:
        binpick(["label", str(tmp_path), "--port", port])
    assert info.value.code == 2 and "--port" in capsys.readouterr().err


def test_a_save_without_a_body_or_too_large_is_refused(url: str, tmp_path: Path) -> None:
    before = frame_json(tmp_path / "rec", 1).read_bytes()
    assert post(url + "api/frames/1", b"")[0] == 400
    host, port = urllib.parse.urlsplit(url).hostname, urllib.parse.urlsplit(url).port
    connection = http.client.HTTPConnection(str(host), port, timeout=30)
    try:  # a body announced larger than a save may be: refused before it is read
        connection.putrequest("POST", "/api/frames/1")
        connection.putheader("Content-Length", str((1 << 20) + 1))
        connection.endheaders()
        response = connection.getresponse()
        assert response.status == 400 and "JSON body of 1 .. 1048576 bytes" in json.load(response)["error"]
    finally:
        connection.close()
    assert frame_json(tmp_path / "rec", 1).read_bytes() == before
