"""The generator's families (bins, light, pens, cameras, distractors): each is produced, valid and really there."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.synth_check import check_recording

from daemon.board import Board
from daemon.recording import Recording
from tools.cli import main as cli
from tools.synth.generate import SyntheticFrame, generate, generate_frame
from tools.synth.presets import (
    CAMERAS,
    FAMILIES,
    PRESETS,
    FamilyError,
    Preset,
    cell_families,
    draw_families,
    frame_families,
    with_families,
)
from tools.synth.raycast import EllipticCylinder, intersect_tube
from tools.synth.render import BIN, TABLE

ALL = [(axis, name) for axis, families in FAMILIES.items() for name in families]
ROI_PX_PER_MM = 300 / 550  # the default board: marker centres 550 mm apart, 300 px ROI


def _paper_with(axis: str, name: str) -> Preset:
    return with_families(PRESETS["paper"], {axis: [name]})


def _frame(axis: str, name: str, seed: int = 3, index: int = 0) -> SyntheticFrame:
    return generate_frame(seed, index, _paper_with(axis, name), Board())


@pytest.mark.parametrize(("axis", "name"), ALL)
def test_each_family_makes_a_valid_recording(axis: str, name: str, tmp_path: Path) -> None:
    """One frame of every family passes ``binpick dataset check`` and says which family it was drawn from."""
    out = tmp_path / f"{axis}-{name}"
    generate(out, 1, seed=21, preset=_paper_with(axis, name), progress=False)
    assert cli(["dataset", "check", str(out)]) == 0
    meta = json.loads((out / "frames" / "000000.json").read_text())
    drawn = meta["synthetic"]["families"][axis]
    assert drawn == ([name] if axis == "pens" else name)
    assert all(o["class"] == "pen" for o in meta["objects"])
    if axis == "camera":  # K and baseline as on the maker's data sheet (±1 % unit-to-unit spread on fx)
        cam = CAMERAS[name]
        assert np.array(meta["K"])[0, 0] == pytest.approx(cam.fx_px, rel=0.011)
        assert meta["synthetic"]["baseline_mm"] == cam.baseline_mm
        assert Recording(out).info.camera.K[0, 0] == pytest.approx(cam.fx_px, rel=0.011)


def test_camera_figures_follow_the_data_sheets() -> None:
    """Colour fx at 640×480 from each colour camera's HFOV (D455: measured), stereo fx from the stereo pair."""
    assert CAMERAS["d455"].fx_px == 379.5 and CAMERAS["d455"].baseline_mm == 95.0
    assert CAMERAS["d435"].fx_px == pytest.approx(616, abs=1) and CAMERAS["d435"].baseline_mm == 50.0
    for name, hfov in (("oak_d", 69.0), ("oak_d_pro", 66.0), ("oak_d_lite", 69.0)):
        assert CAMERAS[name].fx_px == pytest.approx(320 / np.tan(np.deg2rad(hfov / 2)), abs=0.1)
        assert CAMERAS[name].baseline_mm == 75.0
    assert CAMERAS["oak_d"].stereo_fx_px == 882.5
    assert [n for n, c in CAMERAS.items() if not c.projector] == ["oak_d", "oak_d_lite"]


def test_a_wide_set_draws_every_family_and_selections_hold_out() -> None:
    rng = np.random.default_rng(0)
    seen: dict[str, set[str]] = {axis: set() for axis in FAMILIES}
    for _ in range(300):
        _, drawn = draw_families(PRESETS["wide"], rng)
        for axis, value in drawn.items():
            seen[axis].update([value] if isinstance(value, str) else value)
    assert seen == {axis: set(families) for axis, families in FAMILIES.items()}

    train = with_families(PRESETS["wide"], exclude={"bin": ["black_esd"], "pens": ["round_markers"]})
    test = with_families(PRESETS["wide"], only={"bin": ["black_esd"]})
    for _ in range(100):
        p, drawn = draw_families(train, rng)
        assert drawn["bin"] != "black_esd" and "round_markers" not in drawn["pens"]
        assert all(k.name != "round_marker" for k in p.pens)
        assert draw_families(test, rng)[1]["bin"] == "black_esd"
    with pytest.raises(FamilyError, match="unknown bin family 'purple'"):
        with_families(PRESETS["paper"], {"bin": ["purple"]})
    with pytest.raises(FamilyError, match="no light family left"):
        with_families(PRESETS["wide"], exclude={"light": list(FAMILIES["light"])})


def test_synth_cli_selects_and_refuses_families(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sel"
    assert cli(["synth", "--out", str(out), "--frames", "1", "--seed", "4", "--preset", "wide", "--family",
                "bin=black_esd,grey_klt", "--exclude", "pens=round_markers", "--quiet"]) == 0
    drawn = json.loads((out / "frames" / "000000.json").read_text())["synthetic"]["families"]
    assert drawn["bin"] in ("black_esd", "grey_klt") and drawn["pens"] == ["highlighters", "ballpoints"]
    assert cli(["synth", "--out", str(tmp_path / "bad"), "--frames", "1", "--seed", "4", "--family",
                "lamp=dim"]) == 2
    assert "unknown family axis 'lamp'" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_the_families_a_training_set_held_are_read_from_its_frames(tmp_path: Path) -> None:
    from tools.train.data import training_families

    wide, paper = tmp_path / "wide", tmp_path / "paper"
    generate(wide, 12, seed=9, preset=with_families(PRESETS["wide"], exclude={"bin": ["black_esd"]}),
             progress=False)
    generate(paper, 1, seed=9, preset="paper", progress=False)
    held = training_families([wide])
    assert "black_esd" not in held["bin"] and len(held["bin"]) >= 2 and held["distractors"] == ["clutter", "none"]
    assert set(held) == set(FAMILIES) and all(names == sorted(names) for names in held.values())
    assert cell_families(PRESETS["paper"]) == {"bin": ["glossy_blue"], "light": ["standard"], "distractors": ["none"]}
    both = training_families([wide, paper])
    assert "glossy_blue" in both["bin"] and both["pens"] == held["pens"]  # the paper pen is no family's
    assert frame_families({"preset": "paper", "families": {"bin": "black_esd"}})["bin"] == ["black_esd"]
    assert frame_families({"preset": "lab"}) == {}
    assert training_families([wide, tmp_path / "moved away"]) is None  # unknown, not "trained on no family"


def test_family_frames_are_deterministic_and_worker_independent(tmp_path: Path) -> None:
    generate(tmp_path / "a", 2, seed=8, preset="wide", progress=False)
    generate(tmp_path / "b", 2, seed=8, preset="wide", workers=2, progress=False)
    for name in ("000000.color.png", "000001.depth.png", "000001.json"):
        assert (tmp_path / "a" / "frames" / name).read_bytes() == (tmp_path / "b" / "frames" / name).read_bytes()


def _grey(f: SyntheticFrame) -> np.ndarray:
    return cv2.cvtColor(f.color, cv2.COLOR_BGR2GRAY).astype(np.float32)


def test_black_bin_is_nearly_black_and_transparent_bin_loses_depth() -> None:
    black, white, clear, blue = (_frame("bin", n) for n in ("black_esd", "white", "transparent", "glossy_blue"))
    assert np.median(_grey(black)[black.ids == BIN]) < 60
    assert np.median(_grey(white)[white.ids == BIN]) > 2.5 * np.median(_grey(black)[black.ids == BIN])
    assert np.mean(clear.depth[clear.ids == BIN] > 0) < 0.5 < np.mean(blue.depth[blue.ids == BIN] > 0)


def test_dim_light_is_darker_and_noisier() -> None:
    standard, dim = _frame("light", "standard"), _frame("light", "dim")
    table = standard.ids == TABLE
    assert _grey(dim)[table].mean() < 0.8 * _grey(standard)[table].mean()

    def grain(f: SyntheticFrame) -> float:  # robust σ of the pixel noise on the board (edges are outliers)
        g = _grey(f)
        return float(1.48 * np.median(np.abs(g - cv2.GaussianBlur(g, (0, 0), 2.0))[table]))

    assert grain(dim) > 2 * grain(standard)
    over = _frame("light", "overexposed")
    assert np.mean(over.color[table] == 255) > 0.2 > np.mean(standard.color[table] == 255)


def test_passive_stereo_loses_plain_surfaces_and_the_dot_projector_restores_them() -> None:
    """The OAK-D Pro's IR dots reach only its stereo pair (940 nm notch filters there; the colour camera has an
    IR-cut filter), so they show as depth coverage on the plain white board, never in the colour image."""
    coverage = {n: np.mean(f.depth[f.ids == TABLE] > 0) for n in ("oak_d", "oak_d_lite", "oak_d_pro")
                for f in [_frame("camera", n)]}
    assert coverage["oak_d_pro"] > 0.85 > 0.6 > max(coverage["oak_d"], coverage["oak_d_lite"])


def _widths_mm(axis: str, name: str, frames: int) -> list[tuple[float, float, float]]:
    """(labelled rbox width in ROI px, top height h, camera height) of fully visible, nearly flat pens."""
    out = []
    for i in range(frames):
        f = _frame(axis, name, seed=5, index=i)
        cam_h = float(np.array(f.extra["synthetic"]["camera_pose"]["t"])[2])
        for o, pen in zip(f.objects, f.scene.pens, strict=True):
            if o.visible_fraction > 0.97 and abs(pen.R[2, 0]) < 0.05:
                out.append((o.rbox[3], o.position_mm[2], cam_h))
    return out


@pytest.mark.parametrize(("name", "lo_mm", "hi_mm"), [("round_markers", 15.0, 22.0), ("ballpoints", 8.0, 12.0)])
def test_round_pens_are_labelled_with_their_own_width(name: str, lo_mm: float, hi_mm: float, tmp_path: Path) -> None:
    """The rbox of a round pen is its diameter (scaled by its height's magnification), not a highlighter's."""
    widths = _widths_mm("pens", name, 5)
    assert len(widths) >= 4
    for w, h, cam_h in widths:
        lo = lo_mm * ROI_PX_PER_MM * cam_h / (cam_h - (h - hi_mm))
        hi = hi_mm * ROI_PX_PER_MM * cam_h / (cam_h - h)
        assert 0.97 * lo <= w <= 1.06 * hi, (w, h)
    # pick points on the top surface, inside their boxes, at the depth the camera measures there
    out = tmp_path / name
    generate(out, 4, seed=5, preset=_paper_with("pens", name), progress=False)
    check = check_recording(out)
    assert check.pick_points == check.pick_points_inside > 4
    assert float(np.median(check.depth_abs_err_mm)) <= 3.0


def test_distractors_are_in_the_bin_but_never_labelled() -> None:
    """Tape rolls, cable ties, cloths and paper are seen (as bin pixels), and the labels stay one per pen."""
    shown = placed = 0
    for i in range(3):
        f = _frame("distractors", "clutter", seed=9, index=i)
        assert len(f.objects) == len(f.scene.pens) and f.scene.distractors + f.scene.clutter
        tops = [s.shape.origin + s.shape.R[:, 0] * s.shape.x1 + s.shape.R[:, 1] * (s.shape.a + s.hole_mm) / 2
                for s in f.scene.clutter]  # the top of a tie; the ring of a tape roll
        tops += [s.polygon.vertices.mean(axis=0) for s in f.scene.distractors]
        for u, v in np.rint(f.scene.camera.project(np.array(tops))[0]).astype(int):
            placed += 1
            shown += int(f.ids[v, u] == BIN)
    assert shown >= placed // 2 and placed >= 3


def test_the_reference_families_are_the_paper_cell(tmp_path: Path) -> None:
    """``glossy_blue`` bins and ``standard`` light are exactly paper's: the same seed gives the same images."""
    generate(tmp_path / "paper", 2, seed=12, preset="paper", progress=False)
    same = with_families(PRESETS["paper"], {"bin": ["glossy_blue"], "light": ["standard"]})
    generate(tmp_path / "same", 2, seed=12, preset=same, progress=False)
    for name in ("000000.color.png", "000001.color.png", "000001.depth.png"):
        assert (tmp_path / "paper" / "frames" / name).read_bytes() == (tmp_path / "same" / "frames" / name).read_bytes()


def test_a_tape_roll_is_a_tube() -> None:
    """Looking down a tape roll: the ring is hit on its top, the hole shows its inner wall or what lies below."""
    roll = EllipticCylinder(np.array([[0, 1.0, 0], [0, 0, 1.0], [-1.0, 0, 0]]), np.zeros(3), 0.0, 20.0, 30.0, 30.0)
    o = np.array([0.0, 0.0, -500.0])  # 500 mm above the roll (z into the table), looking down
    d = np.array([[25.0, 0, 500.0], [0, 0, 500.0]]) / 500.0
    t, n = intersect_tube(o, d, roll, inner=20.0)
    assert t[0] == pytest.approx(480.0) and n[0] @ d[0] < 0  # the ring's top, 20 mm tall
    assert np.isinf(t[1])  # straight down the middle: through
    side = np.array([-200.0, 0.0, -500.0])  # slanting into the hole through (15, 0) on its top: its inner wall
    t, n = intersect_tube(side, np.array([[215.0, 0.0, 480.0]]) / 480.0, roll, inner=20.0)
    assert 480.0 < t[0] < 500.0 and n[0] @ np.array([1.0, 0, 0]) < 0
