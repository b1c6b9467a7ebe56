"""Rotated-box geometry, the .rbox image set, and the roLabelImg / DOTA importers (library and ``binpick import``)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from daemon.geometry.rbox import normalize_rbox, rbox_to_corners
from tools.cli import main as cli_main
from tools.labels.annotation import LabelError
from tools.labels.dota import quad_to_rbox, read_dota
from tools.labels.rbox_set import RboxSetWriter, label_path, read_rbox_file, read_rbox_set
from tools.labels.rolabelimg import bndbox_to_rbox, read_rolabelimg, robndbox_to_rbox


def angle_diff(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """Orientation error (FORMATS.md §1): a 180° flip is no error."""
    d = np.mod(np.abs(np.asarray(a) - np.asarray(b)), 180.0)
    return np.minimum(d, 180.0 - d)


def same_points(p: np.ndarray, q: np.ndarray, tol: float = 1e-6) -> bool:
    """True when the two (K, 2) point sets are equal as sets."""
    return all(np.min(np.linalg.norm(q - x, axis=1)) < tol for x in p) and len(p) == len(q)


def shoelace(c: np.ndarray) -> float:
    x, y = c[:, 0], c[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


# --- daemon.geometry.rbox -------------------------------------------------------------------------------------


@pytest.mark.parametrize(("box", "expected"), [
    ([10, 20, 30, 5, 10], [10, 20, 30, 5, 10]),          # already normalised
    ([10, 20, 5, 30, 10], [10, 20, 30, 5, 100]),         # width > length: swap, +90°
    ([10, 20, 5, 30, 135], [10, 20, 30, 5, 45]),         # swap and wrap
    ([1, 2, 30, 5, -30], [1, 2, 30, 5, 150]),
    ([1, 2, 30, 5, 180], [1, 2, 30, 5, 0]),
    ([1, 2, 30, 5, 370], [1, 2, 30, 5, 10]),
    ([1, 2, 30, 5, -1e-17], [1, 2, 30, 5, 0]),           # np.mod would give 180.0
    ([1, 2, 20, 20, 95], [1, 2, 20, 20, 95]),            # square: no swap
])
def test_normalize_rbox_single(box: list[float], expected: list[float]) -> None:
    out = normalize_rbox(box)
    assert out.shape == (5,)
    np.testing.assert_allclose(out, expected, atol=1e-12)
    assert 0.0 <= out[4] < 180.0


def test_normalize_rbox_batch_keeps_shape_and_input() -> None:
    boxes = np.array([[0, 0, 5, 30, 10], [0, 0, 30, 5, -90]], dtype=float)
    original = boxes.copy()
    out = normalize_rbox(boxes)
    np.testing.assert_allclose(out, [[0, 0, 30, 5, 100], [0, 0, 30, 5, 90]])
    np.testing.assert_array_equal(boxes, original)
    assert normalize_rbox(np.zeros((0, 5))).shape == (0, 5)
    assert normalize_rbox(np.ones((2, 3, 5))).shape == (2, 3, 5)
    with pytest.raises(ValueError, match="shape"):
        normalize_rbox([1, 2, 3, 4])


def test_corners_axis_aligned_order() -> None:
    c = rbox_to_corners([50, 40, 20, 10, 0])
    np.testing.assert_allclose(c, [[40, 35], [60, 35], [60, 45], [40, 45]])  # TL, TR, BR, BL
    c90 = rbox_to_corners([50, 40, 20, 10, 90])  # long axis vertical on screen
    np.testing.assert_allclose(c90[:, 1].max() - c90[:, 1].min(), 20, atol=1e-9)
    np.testing.assert_allclose(c90[:, 0].max() - c90[:, 0].min(), 10, atol=1e-9)


def test_corners_counter_clockwise_angle_and_turning_sense() -> None:
    box = np.array([100.0, 80.0, 60.0, 20.0, 30.0])
    c = rbox_to_corners(box)
    first_edge = c[1] - c[0]  # along the long axis
    np.testing.assert_allclose(first_edge, 60 * np.array([math.cos(math.radians(30)), -math.sin(math.radians(30))]))
    assert first_edge[1] < 0  # a positive CCW angle points the axis up the screen
    np.testing.assert_allclose(c.mean(axis=0), box[:2])
    assert shoelace(c) == pytest.approx(60 * 20)  # clockwise on screen = positive area with y down
    assert rbox_to_corners(np.tile(box, (2, 3, 1))).shape == (2, 3, 4, 2)


def test_corners_agree_for_unnormalised_and_normalised() -> None:
    raw = np.array([[30, 40, 10, 50, -20], [0, 0, 40, 8, 250]], dtype=float)
    for r, n in zip(rbox_to_corners(raw), rbox_to_corners(normalize_rbox(raw)), strict=True):
        assert same_points(r, n)


# --- .rbox image sets -----------------------------------------------------------------------------------------


def write_png(path: Path, h: int = 24, w: int = 32) -> Path:
    cv2.imwrite(str(path), np.full((h, w, 3), 127, np.uint8))
    return path


def test_rbox_set_round_trip(tmp_path: Path) -> None:
    src = write_png(tmp_path / "photo.jpg.png")
    writer = RboxSetWriter(tmp_path / "set", ["pen", "cap"])
    boxes = np.array([[10.5, 20.25, 5, 30, 10], [100, 50, 40, 8, 179.99999999]])
    writer.add("000000.png", np.zeros((30, 40, 3), np.uint8), boxes, [1, 2])
    writer.add("copied.png", src, np.zeros((0, 5)), [])
    s = read_rbox_set(tmp_path / "set")
    assert s.classes == ["pen", "cap"]
    assert [i.image.name for i in s.images] == ["000000.png", "copied.png"]
    first, second = s.images
    np.testing.assert_allclose(first.boxes[:, :4], normalize_rbox(boxes)[:, :4], atol=1e-6)
    assert np.all(angle_diff(first.boxes[:, 4], boxes[:, 4] + [90, 0]) < 1e-6)
    assert first.boxes[1, 4] == 0.0  # 179.99999999 rounds to 180 and wraps, never "180.000000"
    np.testing.assert_array_equal(first.class_ids, [1, 2])
    assert cv2.imread(str(first.image)).shape == (30, 40, 3)
    assert second.boxes.shape == (0, 5) and label_path(second.image).read_text() == ""
    assert (tmp_path / "set" / "copied.png").read_bytes() == src.read_bytes()
    line = label_path(first.image).read_text().splitlines()[0]
    assert line == "10.500000 20.250000 30.000000 5.000000 1 100.000000"  # DRBox-v2: single spaces, 6 columns
    assert (tmp_path / "set" / "classes.txt").read_text() == "pen\ncap\n"


def test_foreign_drbox_file_without_classes(tmp_path: Path) -> None:
    write_png(tmp_path / "001118.jpg")
    (tmp_path / "001118.jpg.rbox").write_text("389.41534 61.539048 6.40418 23.636169 1 -10.080598\n\n")
    s = read_rbox_set(tmp_path)
    assert s.classes == []
    np.testing.assert_allclose(s.images[0].boxes, [[389.41534, 61.539048, 23.636169, 6.40418, 79.919402]])


@pytest.mark.parametrize(("line", "message"), [
    ("1 2 3 4 1", "expected 6 values"),
    ("1 2 3 4 1 5 0.9", "expected 6 values"),
    ("1 2 3 4 pen 5", "integer class id"),
    ("1 2 3 4 1.5 5", "integer class id"),
    ("1 2 3 x 1 5", "numbers"),
    ("1 2 nan 4 1 5", "finite"),
    ("1 2 0 4 1 5", "positive"),
    ("1 2 3 4 0 5", "0 is the background"),
    ("1 2 3 4 3 5", r"1\.\.2 in classes\.txt"),
])
def test_rbox_file_malformed_line_names_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "a.png.rbox"
    path.write_text(f"10 10 20 5 1 0\n{line}\n")
    with pytest.raises(LabelError, match=message) as e:
        read_rbox_file(path, num_classes=2)
    assert str(e.value).startswith(f"{path}:2: ")
    assert e.value.line == 2


def test_rbox_set_inconsistencies(tmp_path: Path) -> None:
    write_png(tmp_path / "a.png")
    with pytest.raises(LabelError, match=r"a\.png: image without its label file a\.png\.rbox"):
        read_rbox_set(tmp_path)
    (tmp_path / "a.png.rbox").write_text("")
    (tmp_path / "b.png.rbox").write_text("")
    with pytest.raises(LabelError, match=r"b\.png\.rbox: label file without its image"):
        read_rbox_set(tmp_path)
    (tmp_path / "b.png.rbox").unlink()
    (tmp_path / "classes.txt").write_text("pen\ncap\npen\n")
    with pytest.raises(LabelError, match=r"classes\.txt:3: class name 'pen' given twice"):
        read_rbox_set(tmp_path)


def test_writer_refuses_used_folder_and_bad_input(tmp_path: Path) -> None:
    write_png(tmp_path / "x.png")
    with pytest.raises(LabelError, match="not an empty folder"):
        RboxSetWriter(tmp_path, ["pen"])
    with pytest.raises(LabelError, match="whitespace"):
        RboxSetWriter(tmp_path / "new", ["pen", "ball point"])
    w = RboxSetWriter(tmp_path / "set", ["pen"])
    w.add("a.png", np.zeros((4, 4, 3), np.uint8), [[1, 1, 2, 1, 0]], [1])
    with pytest.raises(LabelError, match="written twice"):
        w.add("a.png", np.zeros((4, 4, 3), np.uint8), [[1, 1, 2, 1, 0]], [1])
    with pytest.raises(ValueError, match="beyond"):
        w.add("b.png", np.zeros((4, 4, 3), np.uint8), [[1, 1, 2, 1, 0]], [2])


# --- roLabelImg -----------------------------------------------------------------------------------------------


def rolabelimg_corners(cx: float, cy: float, w: float, h: float, theta: float) -> np.ndarray:
    """Corners as roLabelImg's canvas builds them: w along (cos θ, sin θ), h along (−sin θ, cos θ), y down."""
    u = np.array([math.cos(theta), math.sin(theta)]) * w / 2
    v = np.array([-math.sin(theta), math.cos(theta)]) * h / 2
    c = np.array([cx, cy])
    return np.array([c - u - v, c + u - v, c + u + v, c - u + v])


def test_robndbox_hand_drawn_pen() -> None:
    # A pen drawn on screen from (10, 50) down-right to (110, 150), 20 px wide: its axis points along (1, 1)
    # in pixels, i.e. 45° *below* +x, so counter-clockwise on screen it is at -45° = 135°.
    length = math.hypot(100, 100)
    pen_ends = np.array([[10, 50], [110, 150]])
    w_long = robndbox_to_rbox([60, 100, length, 20, math.pi / 4])     # w side along the pen
    h_long = robndbox_to_rbox([60, 100, 20, length, 3 * math.pi / 4])  # the same pen with w across it
    for box in (w_long, h_long):
        np.testing.assert_allclose(box, [60, 100, length, 20, 135], atol=1e-9)
        c = rbox_to_corners(box)
        ends = np.array([(c[0] + c[3]) / 2, (c[1] + c[2]) / 2])  # midpoints of the two short edges
        assert same_points(ends, pen_ends, tol=1e-9)


@pytest.mark.parametrize("params", [
    (60, 100, 80, 20, 0.001),             # w long, angle near 0
    (60, 100, 80, 20, math.pi - 0.001),   # w long, angle near π
    (60, 100, 20, 80, 0.001),             # h long, near 0
    (60, 100, 20, 80, math.pi - 0.001),   # h long, near π
    (60, 100, 20, 80, 1.0),
    (60, 100, 80, 20, 4.0),               # forks that write [0, 2π)
])
def test_robndbox_corners_match_rolabelimg_geometry(params: tuple[float, ...]) -> None:
    box = robndbox_to_rbox(params)
    assert box[2] >= box[3] and 0 <= box[4] < 180
    assert same_points(rbox_to_corners(box), rolabelimg_corners(*params), tol=1e-9)


def test_robndbox_angles_near_the_ends() -> None:
    eps = math.degrees(0.001)
    np.testing.assert_allclose(robndbox_to_rbox([0, 0, 80, 20, 0.001])[4], 180 - eps)
    np.testing.assert_allclose(robndbox_to_rbox([0, 0, 80, 20, math.pi - 0.001])[4], eps)
    np.testing.assert_allclose(robndbox_to_rbox([0, 0, 20, 80, 0.001])[4], 90 - eps)
    np.testing.assert_allclose(robndbox_to_rbox([0, 0, 20, 80, math.pi - 0.001])[4], 90 + eps)


def test_bndbox_to_rbox() -> None:
    np.testing.assert_allclose(bndbox_to_rbox([[10, 20, 90, 40], [10, 20, 30, 100]]),
                               [[50, 30, 80, 20, 0], [20, 60, 80, 20, 90]])


ROLABELIMG_XML = """<annotation verified="no">
  <folder>imgs</folder>
  <filename>scene_7.png</filename>
  <size><width>320</width><height>240</height><depth>3</depth></size>
  <object>
    <type>robndbox</type>
    <name>pen</name>
    <difficult>0</difficult>
    <robndbox><cx>60</cx><cy>100</cy><w>20</w><h>141.4214</h><angle>2.356194</angle></robndbox>
  </object>
  <object>
    <type>bndbox</type>
    <name>cap</name>
    <difficult>1</difficult>
    <bndbox><xmin>200</xmin><ymin>20</ymin><xmax>220</xmax><ymax>70</ymax></bndbox>
  </object>
</annotation>
"""


def test_read_rolabelimg(tmp_path: Path) -> None:
    path = tmp_path / "a.xml"
    path.write_text(ROLABELIMG_XML)
    ann = read_rolabelimg(path)
    assert ann.image_name == "scene_7.png" and ann.class_names == ["pen", "cap"]
    np.testing.assert_allclose(ann.boxes, [[60, 100, 141.4214, 20, 135], [210, 45, 50, 20, 90]], atol=1e-4)
    np.testing.assert_array_equal(ann.difficult, [False, True])


@pytest.mark.parametrize(("text", "message"), [
    ("<annotation><object><name>pen</name>", r"a\.xml:1: not valid XML"),
    ("<annotation><object><name>pen</name><robndbox><cx>1</cx><cy>2</cy><w>x</w><h>3</h><angle>0</angle>"
     "</robndbox></object></annotation>", r"a\.xml: object 0 \('pen'\): robndbox\.w: expected a number, got 'x'"),
    ("<annotation><object><name>pen</name><robndbox><cx>1</cx><cy>2</cy><w>3</w><h>3</h></robndbox>"
     "</object></annotation>", r"robndbox\.angle: expected a number, got None"),
    ("<annotation><object><name>pen</name></object></annotation>", "neither <robndbox> nor <bndbox>"),
    ("<annotation><object><bndbox/></object></annotation>", r"object 0: <name> missing"),
    ("<labels/>", "expected an <annotation> root"),
])
def test_rolabelimg_errors_name_the_file(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "a.xml"
    path.write_text(text)
    with pytest.raises(LabelError, match=message):
        read_rolabelimg(path)


# --- DOTA -----------------------------------------------------------------------------------------------------


DIAMOND = [[0, 30], [30, 0], [40, 10], [10, 40]]  # a 30√2 × 10√2 box, long axis up-right on screen: 45° CCW


@pytest.mark.parametrize("quad", [DIAMOND, DIAMOND[::-1], DIAMOND[2:] + DIAMOND[:2], DIAMOND[1::-1] + DIAMOND[:1:-1]])
def test_quad_to_rbox_any_vertex_order(quad: list[list[int]]) -> None:
    np.testing.assert_allclose(quad_to_rbox(quad), [20, 20, 30 * math.sqrt(2), 10 * math.sqrt(2), 45], atol=1e-9)


def test_quad_to_rbox_near_horizontal_and_skewed() -> None:
    slope = math.degrees(math.atan2(1, 100))
    boxes = quad_to_rbox([[[0, 0], [100, 1], [100, 21], [0, 20]],    # axis falls to the right: just below 180°
                          [[0, 1], [100, 0], [100, 20], [0, 21]]])   # rises: just above 0°
    np.testing.assert_allclose(boxes[:, 4], [180 - slope, slope])
    rng = np.random.default_rng(3)
    truth = np.array([70, 50, 60, 16, 33.0])
    noisy = rbox_to_corners(truth) + rng.uniform(-0.5, 0.5, (4, 2))  # a hand label, slightly off
    got = quad_to_rbox(noisy)
    np.testing.assert_allclose(got[:4], truth[:4], atol=0.6)
    assert angle_diff(got[4], truth[4]) < 1.0


def test_read_dota(tmp_path: Path) -> None:
    path = tmp_path / "P0001.txt"
    path.write_text("imagesource:GoogleEarth\ngsd:0.146\n"
                    "10 20 70 20 70 40 10 40 pen 0\n"
                    "\n"
                    "30 10 30 90 10 90 10 10 large-vehicle 1\n"
                    "0 30 30 0 40 10 10 40 pen\n")
    ann = read_dota(path)
    assert ann.class_names == ["pen", "large-vehicle", "pen"] and ann.image_name is None
    np.testing.assert_allclose(ann.boxes, [[40, 30, 60, 20, 0], [20, 50, 80, 20, 90],
                                           [20, 20, 30 * math.sqrt(2), 10 * math.sqrt(2), 45]], atol=1e-9)
    np.testing.assert_array_equal(ann.difficult, [False, True, False])


@pytest.mark.parametrize(("line", "message"), [
    ("10 20 70 20 70 40 10 40", "got 8 values"),
    ("10 20 70 20 70 x 10 40 pen 0", "must be numbers"),
    ("10 20 70 20 70 40 10 40 pen 2", "difficult must be 0 or 1"),
    ("10 20 70 20 70 20 10 20 pen 0", "degenerate"),
    ("10 20 70 20 70 inf 10 40 pen 0", "finite"),
])
def test_dota_errors_name_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "P0002.txt"
    path.write_text(f"gsd:0.1\n10 20 70 20 70 40 10 40 pen 0\n{line}\n")
    with pytest.raises(LabelError, match=message) as e:
        read_dota(path)
    assert str(e.value).startswith(f"{path}:3: ")


# --- binpick import -------------------------------------------------------------------------------------------


def test_import_rolabelimg_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "labels"
    src.mkdir()
    (src / "a.xml").write_text(ROLABELIMG_XML)            # names its image scene_7.png
    write_png(src / "scene_7.png")
    (src / "b.xml").write_text(ROLABELIMG_XML.replace("<filename>scene_7.png</filename>", ""))
    write_png(src / "b.jpg")                               # found by the annotation's stem
    out = tmp_path / "set"
    assert cli_main(["import", "rolabelimg", str(src), "--out", str(out), "--classes", "pen,cap"]) == 0
    assert "imported 2 images with 4 objects (2 marked difficult, kept)" in capsys.readouterr().out
    s = read_rbox_set(out)
    assert s.classes == ["pen", "cap"] and [i.image.name for i in s.images] == ["b.jpg", "scene_7.png"]
    for item in s.images:
        np.testing.assert_allclose(item.boxes, [[60, 100, 141.4214, 20, 135], [210, 45, 50, 20, 90]], atol=1e-4)
        np.testing.assert_array_equal(item.class_ids, [1, 2])
    assert (out / "b.jpg").read_bytes() == (src / "b.jpg").read_bytes()


def test_import_unknown_class_names_the_file_and_writes_nothing(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "labels"
    src.mkdir()
    (src / "a.xml").write_text(ROLABELIMG_XML)
    write_png(src / "scene_7.png")
    out = tmp_path / "set"
    assert cli_main(["import", "rolabelimg", str(src), "--out", str(out)]) == 1  # default classes: pen
    err = capsys.readouterr().err.strip()
    assert err == f"error: {src / 'a.xml'}: class 'cap' is not one of the set's classes (pen)"
    assert not out.exists()


def test_import_dota_cli_with_images_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "labelTxt").mkdir()
    (tmp_path / "images").mkdir()
    (tmp_path / "labelTxt" / "P0001.txt").write_text("imagesource:x\n10 20 70 20 70 40 10 40 pen 0\n"
                                                     "10 40 40 10 30 0 0 30 pen 1\n")
    write_png(tmp_path / "images" / "P0001.png")
    out = tmp_path / "set"
    argv = ["import", "dota", str(tmp_path / "labelTxt"), "--images", str(tmp_path / "images"), "--out", str(out)]
    assert cli_main(argv) == 0
    item = read_rbox_set(out).images[0]
    np.testing.assert_allclose(item.boxes, [[40, 30, 60, 20, 0], [20, 20, 30 * math.sqrt(2), 10 * math.sqrt(2), 45]])
    (tmp_path / "images" / "P0001.png").unlink()
    assert cli_main([*argv[:-1], str(tmp_path / "set2")]) == 1
    assert "P0001.txt: no image P0001.* in" in capsys.readouterr().err
