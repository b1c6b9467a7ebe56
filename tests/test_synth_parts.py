"""``binpick synth --part``: every shape of a part spec renders, and its labels fit what was drawn.

Each check generates 1 to 3 small frames (about 0.2 s each).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from daemon.board import Board
from daemon.recording import Recording
from tools.cli import main as cli
from tools.synth.generate import SyntheticFrame, generate_frame
from tools.synth.groundtruth import pen_rbox, true_roi_homography
from tools.synth.part_spec import SHAPES, PartSpec, load_part_spec
from tools.synth.presets import PRESETS
from tools.synth.render import PEN_ID0, intersect_pen
from tools.synth.scene import Pen, PenPart, _drop_pen, _HeightField

ROOT = Path(__file__).resolve().parents[1]
PARTS = ROOT / "config" / "parts"


def _shape_spec(tmp_path: Path, shape: str) -> Path:
    """A spec of ``shape`` with a cap, sized like a small tool handle."""
    flat = "" if shape in ("cylinder", "capsule", "hex_prism") else "thickness_mm = [10.0, 12.0]\n"
    path = tmp_path / f"{shape}.toml"
    path.write_text(f'[part]\nname = "{shape.replace("_", "-")}"\nclass = "{shape}-part"\nshape = "{shape}"\n'
                    f"length_mm = [60.0, 70.0]\nwidth_mm = [16.0, 20.0]\n{flat}"
                    "colors = [[0.1, 0.6, 0.2], [0.7, 0.2, 0.1]]\n"
                    "[part.cap]\nlength_mm = [10.0, 14.0]\nwidth_mm = [20.0, 24.0]\ncolors = [[0.8, 0.8, 0.8]]\n"
                    "[part.grasp]\noffset_mm = -8.0\n")
    return path


def _frame(specs: list[PartSpec], seed: int, count: int = 4) -> SyntheticFrame:
    preset = replace(PRESETS["paper"], parts=tuple(specs), pen_count=(count, count))
    return generate_frame(seed, 0, preset, Board())


def _labels_against_the_spec(rec: Recording, index: int, spec: PartSpec) -> int:
    """Check frame ``index``'s labels with what the recording and the spec alone say; returns the labels checked.

    The ROI maps the board plane (``k`` ROI px per mm); a part ``h`` above it, seen from the camera ``D`` above
    the table, looks ``D / (D − h)`` larger. Its rbox, back in mm at its height, spans the spec's whole length
    (cap included, shortened by the tilt) and its widest section (a hexagon lying on a face: across corners),
    plus what of its sides the camera sees from off its axis. ``position_mm`` is where the depth map's surface is,
    and ``yaw_deg`` is the rbox's angle (the ROI's y runs down the board's +y).
    """
    f = rec.read(index)
    pose = f.extra["synthetic"]["camera_pose"]
    R, t = np.array(pose["R"]), np.array(pose["t"])
    C = -R.T @ t  # the camera centre, board mm, z into the table
    centres = rec.info.board.roi_centres_mm()
    k = rec.info.roi_size_px / float(np.linalg.norm(centres[1] - centres[0]))
    across = max(spec.width_mm[1], spec.cap.width_mm[1] if spec.cap else 0.0)
    across_min = max(spec.width_mm[0], spec.cap.width_mm[0] if spec.cap else 0.0)
    corners = 2 / np.sqrt(3) if spec.shape == "hex_prism" else 1.0
    cap = spec.cap.length_mm if spec.cap else (0.0, 0.0)
    height = max(spec.mean_height_mm * 1.2, across if spec.shape in ("cylinder", "capsule", "hex_prism") else 0.0)
    checked = 0
    for o in f.objects:
        assert o.class_name == spec.cls and 0.0 <= o.visible_fraction <= 1.0 and abs(o.tilt_deg) < 25.0
        x, y, h = o.position_mm
        mm = (-C[2] - (h - height / 2)) / -C[2] / k  # ROI px → mm at the part's axis
        side = height * (np.hypot(x - C[0], y - C[1]) / (-C[2] - h) + np.sin(np.deg2rad(abs(o.tilt_deg))))
        length, width = o.rbox[2] * mm, o.rbox[3] * mm
        cos = np.cos(np.deg2rad(o.tilt_deg))
        assert (spec.length_mm[0] + cap[0]) * cos - 1.0 <= length <= spec.length_mm[1] + cap[1] + side + 1.0, o
        assert across_min * corners - 1.0 <= width <= across * corners + side + 1.0, o
        if abs(o.tilt_deg) < 5.0:
            assert min(abs(o.rbox[4] + o.yaw_deg) % 180, 180 - abs(o.rbox[4] + o.yaw_deg) % 180) < 1.0, o
        cam = R @ np.array([x, y, -h]) + t
        u, v = np.rint((f.K @ cam)[:2] / cam[2]).astype(int)
        z = float(f.depth[v, u]) * rec.info.camera.depth_unit_mm
        if o.visible_fraction == 1.0 and z > 0:  # the grasp point seen: on the surface the depth map measures
            seen = R.T @ (np.linalg.inv(f.K) @ np.array([u, v, 1.0]) * z - t)
            assert abs(-seen[2] - h) < 3.0, (o, -seen[2])
            checked += 1
    return checked


@pytest.mark.parametrize("shape", SHAPES)
def test_each_shape_renders_and_the_recording_checks(shape: str, tmp_path: Path) -> None:
    out = tmp_path / "set"
    path = _shape_spec(tmp_path, shape)
    assert cli(["synth", "--out", str(out), "--frames", "2", "--seed", "3", "--quiet", "--part", str(path)]) == 0
    assert cli(["dataset", "check", str(out)]) == 0
    rec, spec = Recording(out), load_part_spec(path)
    assert all(rec.read(i).objects for i in range(2))
    assert sum(_labels_against_the_spec(rec, i, spec) for i in range(2)) >= 1


def test_a_mixed_bin_labels_each_part_with_its_class(tmp_path: Path) -> None:
    out = tmp_path / "mixed"
    argv = ["synth", "--out", str(out), "--frames", "2", "--seed", "5", "--quiet"]
    for name in ("pens", "aa-cell", "m8x40-hex-bolt"):
        argv += ["--part", str(PARTS / f"{name}.toml")]
    assert cli(argv) == 0
    assert cli(["dataset", "check", str(out)]) == 0
    rec = Recording(out)
    classes = {o.class_name for frame in rec for o in frame.objects}
    assert len(classes) >= 2 and classes <= {"pen", "battery", "bolt"}
    assert rec.read_meta(0)["synthetic"]["parts"] == ["pens", "aa-cell", "m8x40-hex-bolt"]


def _mask_extent_roi(f: SyntheticFrame, i: int, H: np.ndarray, rbox: tuple[float, ...]) -> tuple[float, float]:
    """Length and width in ROI px of the pixels drawn for part ``i``, along the axes of ``rbox``."""
    yy, xx = np.nonzero(f.ids == PEN_ID0 + i)
    roi = cv2.perspectiveTransform(np.c_[xx, yy].astype(np.float64)[None], H)[0]
    a = np.deg2rad(rbox[4])
    d = np.array([np.cos(a), -np.sin(a)])  # counter-clockwise on screen: y down
    n = np.array([-d[1], d[0]])
    pixel = float(np.sqrt(abs(np.linalg.det(H[:2, :2] / H[2, 2]))))  # one image pixel in ROI px, near the centre
    return float(np.ptp(roi @ d)) + pixel, float(np.ptp(roi @ n)) + pixel


@pytest.mark.parametrize("shape", SHAPES)
def test_the_labelled_box_fits_the_drawn_part(shape: str, tmp_path: Path) -> None:
    """The rbox of a part nothing covers is the extent of its drawn pixels, within 1.5 ROI px.

    The drawn extent is quantised to whole image pixels (a pixel is drawn when its centre's ray hits): up to one
    pixel is lost or gained across the two ends, and one image pixel is about 1.1 ROI px here.
    """
    spec = load_part_spec(_shape_spec(tmp_path, shape))
    f = _frame([spec], seed=11, count=3)
    H = true_roi_homography(f.scene, 300)
    checked = 0
    for i, pen in enumerate(f.scene.pens):
        box = pen_rbox(f.scene, pen, H)
        label = min(f.objects, key=lambda o: np.hypot(o.rbox[0] - box[0], o.rbox[1] - box[1]))
        assert label.rbox == pytest.approx(box, abs=1e-3)
        if label.visible_fraction < 1.0:
            continue
        length, width = _mask_extent_roi(f, i, H, box)
        assert abs(length - box[2]) <= 1.5 and abs(width - box[3]) <= 1.5, (shape, length, width, box)
        body, cap = max(pen.parts, key=lambda p: p.x1 - p.x0), min(pen.parts, key=lambda p: p.x1 - p.x0)
        assert spec.length_mm[0] <= body.x1 - body.x0 <= spec.length_mm[1]
        assert spec.cap.length_mm[0] <= cap.x1 - cap.x0 <= spec.cap.length_mm[1]
        checked += 1
    assert checked >= 1


def _grasp_checks(f: SyntheticFrame, pen: Pen, offset_mm: float) -> None:
    top = pen.top_centre()
    cam = f.scene.camera
    t, _, _, _ = intersect_pen(cam.C, (top - cam.C)[None], pen)
    assert t[0] == pytest.approx(1.0, abs=1e-6)  # the camera's ray meets this part first at the grasp point
    down = -pen.R[:, 2]
    t_down, _, _, _ = intersect_pen(top - 50.0 * down, down[None], pen)
    assert t_down[0] == pytest.approx(50.0, abs=1e-6)  # nothing of the part above it: it is its top
    cap = min(pen.parts, key=lambda p: p.x1 - p.x0)
    cap_end = cap.x0 if cap.x0 < 0 else cap.x1
    along = float((top - pen.centre) @ pen.R[:, 0])
    assert abs(along) == pytest.approx(abs(offset_mm), abs=1e-9)
    assert np.sign(along) == np.sign(cap_end) * np.sign(offset_mm)  # positive offsets go toward the cap


@pytest.mark.parametrize("shape", SHAPES)
def test_the_grasp_point_is_on_the_part_top_at_its_offset(shape: str, tmp_path: Path) -> None:
    spec = load_part_spec(_shape_spec(tmp_path, shape))
    f = _frame([spec], seed=2, count=2)
    assert f.scene.pens
    for pen in f.scene.pens:
        _grasp_checks(f, pen, spec.grasp.offset_mm)
    tops = np.array([(p.top_centre()[0], p.top_centre()[1], -p.top_centre()[2]) for p in f.scene.pens])
    for o in f.objects:  # each label's position_mm is one part's grasp point (h above the table)
        assert np.min(np.linalg.norm(tops - np.array(o.position_mm), axis=1)) < 2e-3


def test_the_pens_spec_covers_the_paper_pens() -> None:
    """config/parts/pens.toml draws the paper preset's pens: whole length, width and thickness ranges."""
    spec = load_part_spec(PARTS / "pens.toml")
    kind = PRESETS["paper"].pens[0]
    whole = (spec.length_mm[0] + spec.cap.length_mm[0], spec.length_mm[1] + spec.cap.length_mm[1])
    assert whole[0] <= kind.length_mm[0] and kind.length_mm[1] <= whole[1] <= kind.length_mm[1] + 2.0
    assert spec.width_mm == kind.width_mm and spec.thickness_mm == kind.thickness_mm
    assert set(spec.colors) == set(kind.body_colors) and set(spec.cap.colors) == set(kind.cap_colors)


def test_what_lies_on_an_l_profile_rests_on_its_legs() -> None:
    """An angle bar holds up what lies on it with its legs: a plate over the lying leg alone rests on that leg,
    a wall above the floor, not in the air at the height of the upright leg's edge; a plate across the upright
    leg rests on its edge."""
    grey = (0.5, 0.5, 0.5)
    hf = _HeightField((100.0, 100.0))
    angle = [PenPart(-30.0, 30.0, 20.0, 10.0, grey, section="l", wall=3.0)]  # lying leg 40 wide; upright at y < -17
    assert _drop_pen(hf, angle, np.zeros(2), 0.0) == pytest.approx((10.3, 0.0))  # on the floor, 0.3 mm clear
    plate = [PenPart(-8.0, 8.0, 6.0, 1.0, grey, section="box")]  # 16 × 12 × 2 mm
    on_leg = _drop_pen(hf, plate, np.array([0.0, 8.0]), 0.0)
    assert on_leg is not None and on_leg[0] - 1.0 == pytest.approx(3.3 + 0.3, abs=0.2)  # its underside on the leg
    on_edge = _drop_pen(hf, plate, np.array([0.0, -18.0]), np.pi / 2)
    assert on_edge is not None and on_edge[0] - 1.0 == pytest.approx(20.3 + 0.3, abs=0.2)
