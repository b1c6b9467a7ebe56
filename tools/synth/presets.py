"""Scene presets and families: the ranges a generated scene is drawn from, all in this one module.

``paper`` resembles the reference cell (``../shared/real/paper_scene_1``): a D455 about 790 mm above a white
board, a glossy blue bin, black highlighters with yellow caps. ``random`` widens every range (camera model,
height, tilt, colours, lights, clutter) for transfer to cells that look different. ``wide`` draws every frame
from the **families** below, one axis at a time:

- ``bin``: the bin's material (glossy blue, black ESD, grey KLT, cardboard, white, transparent-looking);
- ``light``: standard, dim, uneven, one hard spot light, overexposed;
- ``pens``: flat highlighters, round markers, ballpoints (each pen of a frame draws its kind among them);
- ``camera``: D455, D435, OAK-D, OAK-D Pro, OAK-D Lite, with the makers' figures (see ``CAMERAS``);
- ``distractors``: none, or a few non-pen objects (tape roll, cable ties, a cloth, paper sheets).

A family sets some :class:`Preset` fields; families of different axes set disjoint fields. ``with_families``
narrows a preset to some families (an evaluation set of only black bins) or drops some (a training set without
them), so that held-out families never enter training. Pen kinds use the shapes of the part spec (FORMATS.md
§5): a highlighter is a ``flat_bar`` (its section is an ellipse), markers and ballpoints are ``cylinder``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from tools.synth.part_spec import PartSpec

Range = tuple[float, float]
Color = tuple[float, float, float]
"""Linear BGR reflectance in [0, 1]."""

PAPER_OBJECT_HEIGHTS_MM = (19.0, 55.0, 65.0, 83.0, 139.0)
"""The heights of the objects above the table in the paper's experiments (Table 3)."""


@dataclass(frozen=True)
class PenKind:
    """One kind of pen, drawn per pen: a body between a cap (or, uncapped, a writing tip) and an end plug.

    ``shape`` is a part-spec shape: ``flat_bar`` (elliptic section ``width_mm`` × ``thickness_mm``) or
    ``cylinder`` (round, ``width_mm`` is the diameter). The cap is wider than the body by ``cap_extra_mm``
    (on the diameter for a cylinder, on each of width and thickness for a flat bar).
    """

    name: str = "highlighter"
    shape: str = "flat_bar"
    length_mm: Range = (125.0, 135.0)
    width_mm: Range = (25.0, 29.0)
    thickness_mm: Range = (13.0, 16.0)
    body_colors: tuple[Color, ...] = ((0.02, 0.02, 0.02), (0.03, 0.03, 0.035))
    cap_colors: tuple[Color, ...] = ((0.05, 0.75, 0.70), (0.08, 0.80, 0.65))
    cap_share: Range = (0.26, 0.34)
    """Cap length as a share of the pen's length."""
    cap_extra_mm: tuple[Range, Range] = ((2.0, 5.0), (1.6, 3.6))
    uncapped_share: float = 0.0
    clip_share: float = 0.0
    """Share of pens with a clip on the cap (on the back end when uncapped)."""
    label_share: float = 0.0
    """Share of pens whose printed text sits on a light label patch."""


@dataclass(frozen=True)
class Preset:
    """Ranges for every random choice of the generator."""

    name: str
    fx: Range = (376.0, 383.0)
    """Colour focal length in px at 640×480 (D455 colour ≈ 379.5)."""
    principal_jitter_px: float = 3.0
    camera_height_mm: Range = (780.0, 805.0)
    camera_tilt_deg: Range = (0.0, 1.5)
    camera_yaw_deg: Range = (-1.5, 1.5)
    camera_offset_mm: float = 20.0
    baseline_mm: Range = (95.0, 95.0)
    disparity_noise_px: Range = (0.05, 0.08)
    """σ_d of the stereo model, in pixels of the stereo imagers (of the colour camera when ``stereo_fx_px`` is 0)."""
    stereo_fx_px: float = 0.0
    """Focal length of the stereo imagers in px at their native resolution; 0 = the colour camera's."""
    projector: bool = True
    """Active stereo (an IR dot projector textures every surface); passive stereo loses plain surfaces."""
    object_heights_mm: tuple[float, ...] = PAPER_OBJECT_HEIGHTS_MM
    discrete_height_share: float = 0.6
    """Share of scenes whose pens sit at one of ``object_heights_mm``; the rest anywhere in between."""
    floor_tilt_deg: Range = (0.0, 2.0)
    bin_floor_mm: tuple[Range, Range] = ((300.0, 350.0), (210.0, 250.0))
    bin_wall_height_mm: Range = (110.0, 140.0)
    bin_wall_flare_deg: Range = (6.0, 12.0)
    bin_yaw_deg: Range = (-45.0, 45.0)
    bin_colors: tuple[Color, ...] = ((0.45, 0.16, 0.02), (0.55, 0.22, 0.03), (0.40, 0.12, 0.01))
    bin_specular: Range = (0.25, 0.6)
    bin_shininess: float = 40.0
    bin_opacity: Range = (1.0, 1.0)
    """Below 1 the bin looks transparent: the table shows through it and its depth has large holes."""
    pen_count: tuple[int, int] = (1, 8)
    pens: tuple[PenKind, ...] = (PenKind(),)
    """The kinds of pen; each pen draws one."""
    neighbour_share: float = 0.35
    """Share of pens placed next to or across an earlier pen (touching, crossing)."""
    board_color: Range = (0.62, 0.75)
    board_size_mm: tuple[Range, Range] = ((860.0, 900.0), (660.0, 700.0))
    background_colors: tuple[Color, ...] = ((0.05, 0.05, 0.05), (0.10, 0.10, 0.09), (0.03, 0.04, 0.05))
    light_offset_mm: float = 600.0
    light_height_mm: Range = (1400.0, 1800.0)
    light_intensity: Range = (0.85, 1.1)
    ambient: Range = (0.30, 0.40)
    spot_cone_deg: Range | None = None
    """Half-angle of a spot light's cone aimed into the bin; None = an open point light."""
    penumbra_px: float = 1.5
    shading_field: float = 0.0
    """Amplitude of a smooth multiplicative illumination field (uneven light); 0 = none."""
    white_balance_jitter: float = 0.06
    exposure: Range = (0.9, 1.15)
    sensor_gain: Range = (1.0, 1.0)
    """Analogue gain: brightens the image and multiplies its noise (a camera's answer to low light)."""
    shot_noise: float = 0.0
    """Photon noise: variance in (8-bit levels)² per level of signal, before gain; 0 = read noise only."""
    blur_sigma_px: Range = (0.5, 0.9)
    noise_sigma: Range = (1.0, 2.5)
    distractors: tuple[int, int] = (0, 0)
    """Flat scraps (labels, paper bits) of random colour on the bin floor."""
    clutter: tuple[int, int] = (0, 0)
    """Non-pen objects in the bin: tape rolls, cable ties, cloths, paper sheets (never ground truth)."""
    parts: tuple[PartSpec, ...] = ()
    """Part specs (``binpick synth --part``) whose parts fill the bin instead of ``pens``; each part draws one."""
    families: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """Per axis, the families a frame draws from (see ``FAMILIES``); empty = the fields above as they are."""


# ---------------------------------------------------------------------------------------------------------
# Cameras: the makers' figures, converted to the colour stream at 640×480.
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraModel:
    """A stereo camera's figures; ``fx_px`` is the colour stream's at 640×480 (4:3)."""

    fx_px: float
    baseline_mm: float
    stereo_fx_px: float
    subpixel_rms_px: float
    projector: bool
    height_mm: Range
    """Mounting height above the table at which the whole board is in view."""


def _fx(hfov_deg: float, width_px: float = 640.0) -> float:
    return round(width_px / 2 / float(np.tan(np.deg2rad(hfov_deg / 2))), 1)


CAMERAS: dict[str, CameraModel] = {
    "d455": CameraModel(379.5, 95.0, _fx(87.0, 1280), 0.08, True, (780.0, 805.0)),
    "d435": CameraModel(round(_fx(69.4, 1920) * 480 / 1080, 1), 50.0, _fx(87.0, 1280), 0.08, True, (960.0, 1040.0)),
    "oak_d": CameraModel(_fx(69.0), 75.0, 882.5, 0.1, False, (780.0, 860.0)),
    "oak_d_pro": CameraModel(_fx(66.0), 75.0, _fx(80.0, 1280), 0.1, True, (800.0, 880.0)),
    "oak_d_lite": CameraModel(_fx(69.0), 75.0, _fx(73.0, 640), 0.1, False, (780.0, 860.0)),
}
"""Figures used (colour fx at 640×480 from the colour HFOV unless measured; stereo fx at native resolution):

- **D455** (Intel RealSense D455 product page / D400 datasheet): baseline 95 mm, depth HFOV 87° at 1280×720
  (stereo fx 674.4), active IR projector, RMS error ≤ 2 % at 4 m; colour fx 379.5 measured on the reference
  cell's real frame (DESIGN.md).
- **D435**: baseline 50 mm, depth HFOV 87° (674.4 px at 1280×720), active IR projector, RMS ≤ 2 % at 2 m;
  colour OV2740 HFOV 69.4° at 1920×1080, whose 640×480 mode is the 1080p image scaled to 480 lines and cropped:
  fx ≈ 1386 · 480/1080 = 616.
- **OAK-D** (Luxonis OAK-D datasheet / docs): baseline 75 mm, OV9282 stereo pair with fx 882.5 px at 800P (the
  Luxonis stereo-depth FAQ), passive stereo (no projector); colour IMX378 HFOV 69° (4:3) → fx 465.7.
- **OAK-D Pro**: baseline 75 mm, OV9282 HFOV 80° at 1280×800 → 762.7 px, IR dot projector (AMS1.1); colour
  IMX378 (auto-focus) HFOV 66° → fx 492.8.
- **OAK-D Lite**: baseline 75 mm, OV7251 stereo pair 640×480 HFOV 73° → 432.5 px, passive; colour IMX214
  HFOV 69° → fx 465.7.
- Sub-pixel disparity noise σ_d: 0.08 px, Intel's nominal figure in its RMS formula RMS = z²·σ_d/(f·B) (at
  0.8 m a D455 gives 0.8 mm, as measured on the real frame); 0.1 px for the OAK cameras is nominal (Luxonis
  states < 2 % absolute error below 4 m, not a sub-pixel figure). The dot pattern of the OAK-D Pro only reaches
  the stereo pair (940 nm notch filters there; the colour camera does not see it): it shows in depth coverage
  on plain surfaces, not in the colour image.
"""


def _camera_values(c: CameraModel) -> dict[str, Any]:
    return {"fx": (round(c.fx_px * 0.99, 1), round(c.fx_px * 1.01, 1)), "baseline_mm": (c.baseline_mm, c.baseline_mm),
            "stereo_fx_px": c.stereo_fx_px, "disparity_noise_px": (c.subpixel_rms_px * 0.8, c.subpixel_rms_px * 1.2),
            "projector": c.projector, "camera_height_mm": c.height_mm}


# ---------------------------------------------------------------------------------------------------------
# Pens
# ---------------------------------------------------------------------------------------------------------

PEN_COLORS: tuple[Color, ...] = (
    (0.02, 0.02, 0.02), (0.03, 0.03, 0.035),  # two blacks: black caps on black bodies too
    (0.05, 0.75, 0.70), (0.45, 0.05, 0.75), (0.05, 0.45, 0.85), (0.70, 0.35, 0.05), (0.05, 0.55, 0.10),
    (0.04, 0.04, 0.55), (0.35, 0.08, 0.02), (0.40, 0.05, 0.30), (0.75, 0.75, 0.75), (0.45, 0.45, 0.45),
    (0.10, 0.70, 0.20), (0.60, 0.20, 0.60),
)
"""Every body and cap colour: black, yellow, pink, orange, blue, green, red, navy, purple, white, grey, ..."""

HIGHLIGHTER = PenKind("highlighter", "flat_bar", (120.0, 140.0), (24.0, 30.0), (12.0, 17.0), PEN_COLORS, PEN_COLORS,
                      uncapped_share=0.25, clip_share=0.6, label_share=0.3)
ROUND_MARKER = PenKind("round_marker", "cylinder", (120.0, 140.0), (15.0, 21.0), (0.0, 0.0), PEN_COLORS, PEN_COLORS,
                       cap_share=(0.25, 0.35), cap_extra_mm=((0.0, 1.0), (0.0, 0.0)), uncapped_share=0.25,
                       clip_share=0.6, label_share=0.4)
"""Round markers: 15–22 mm across the widest part (the cap adds up to 1 mm to a 15–21 mm body)."""
BALLPOINT = PenKind("ballpoint", "cylinder", (130.0, 150.0), (8.0, 11.0), (0.0, 0.0), PEN_COLORS, PEN_COLORS,
                    cap_share=(0.3, 0.4), cap_extra_mm=((0.5, 1.0), (0.0, 0.0)), uncapped_share=0.4,
                    clip_share=0.8, label_share=0.2)
"""Ballpoints: 8–12 mm across the widest part."""

# ---------------------------------------------------------------------------------------------------------
# Families
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Family:
    """One family of one axis: what it is, and the preset fields it sets."""

    summary: str
    values: dict[str, Any]


_STANDARD_LIGHT = {"light_intensity": (0.85, 1.1), "ambient": (0.30, 0.40), "exposure": (0.9, 1.15),
                   "light_offset_mm": 600.0, "light_height_mm": (1400.0, 1800.0), "spot_cone_deg": None,
                   "penumbra_px": 1.5, "shading_field": 0.0, "sensor_gain": (1.0, 1.0), "shot_noise": 0.0}


def _light(**changes: Any) -> dict[str, Any]:
    return {**_STANDARD_LIGHT, **changes}


def _bin(colors: tuple[Color, ...], specular: Range, shininess: float, opacity: Range = (1.0, 1.0)) -> dict[str, Any]:
    return {"bin_colors": colors, "bin_specular": specular, "bin_shininess": shininess, "bin_opacity": opacity}


FAMILIES: dict[str, dict[str, Family]] = {
    "bin": {
        "glossy_blue": Family("glossy blue plastic (the reference cell)",
                              _bin(((0.45, 0.16, 0.02), (0.55, 0.22, 0.03), (0.40, 0.12, 0.01)), (0.25, 0.6), 40.0)),
        "black_esd": Family("black conductive (ESD) plastic, matt, nearly black",
                            _bin(((0.012, 0.012, 0.012), (0.018, 0.017, 0.016), (0.010, 0.010, 0.011)),
                                 (0.005, 0.02), 5.0)),
        "grey_klt": Family("grey KLT plastic, satin",
                           _bin(((0.30, 0.30, 0.30), (0.38, 0.38, 0.37), (0.22, 0.23, 0.24)), (0.1, 0.3), 20.0)),
        "cardboard": Family("brown cardboard, matt",
                            _bin(((0.22, 0.38, 0.52), (0.18, 0.32, 0.45), (0.28, 0.45, 0.58)), (0.0, 0.05), 5.0)),
        "white": Family("white plastic",
                        _bin(((0.78, 0.78, 0.78), (0.70, 0.72, 0.72), (0.85, 0.85, 0.83)), (0.1, 0.35), 30.0)),
        "transparent": Family("clear plastic: the table shows through, glossy, large depth holes",
                              _bin(((0.60, 0.60, 0.58), (0.62, 0.58, 0.50)), (0.4, 0.8), 80.0, (0.2, 0.4))),
    },
    "light": {
        "standard": Family("the reference cell's light", _light()),
        "dim": Family("a third of the standard light; the camera's gain (1-2×) amplifies sensor noise",
                      _light(light_intensity=(0.85 / 3, 1.1 / 3), ambient=(0.30 / 3, 0.40 / 3), sensor_gain=(1.0, 2.0),
                             shot_noise=0.6)),
        "uneven": Family("a low light from one side and a smooth illumination field across the bin",
                         _light(light_intensity=(0.9, 1.2), ambient=(0.12, 0.22), light_offset_mm=1300.0,
                                light_height_mm=(900.0, 1200.0), shading_field=0.35)),
        "spot": Family("one hard spot light aimed into the bin, little ambient light",
                       _light(light_intensity=(1.3, 1.8), ambient=(0.04, 0.09), light_offset_mm=500.0,
                              light_height_mm=(1200.0, 1600.0), spot_cone_deg=(16.0, 26.0), penumbra_px=0.6,
                              shot_noise=0.3)),
        "overexposed": Family("exposure 1.9-2.8× the standard: highlights and bright parts clip",
                              _light(light_intensity=(1.0, 1.3), ambient=(0.35, 0.5), exposure=(1.9, 2.8))),
    },
    "pens": {
        "highlighters": Family("flat highlighters 120-140 × 24-30 × 12-17 mm, every colour, capped or not",
                               {"pens": (HIGHLIGHTER,)}),
        "round_markers": Family("round markers 15-22 mm in diameter, 120-140 mm long", {"pens": (ROUND_MARKER,)}),
        "ballpoints": Family("round ballpoints 8-12 mm in diameter, 130-150 mm long", {"pens": (BALLPOINT,)}),
    },
    "camera": {name: Family(summary, _camera_values(CAMERAS[name])) for name, summary in (
        ("d455", "Intel RealSense D455: B 95 mm, active"), ("d435", "Intel RealSense D435: B 50 mm, active"),
        ("oak_d", "Luxonis OAK-D: B 75 mm, passive"), ("oak_d_pro", "Luxonis OAK-D Pro: B 75 mm, IR dot projector"),
        ("oak_d_lite", "Luxonis OAK-D Lite: B 75 mm, 640×480 stereo pair, passive"))},
    "distractors": {
        "none": Family("only pens in the bin", {"clutter": (0, 0)}),
        "clutter": Family("1-3 non-pen objects: tape roll, cable ties, cloth, paper sheet", {"clutter": (1, 3)}),
    },
}
"""Axis → family name → family. Each frame draws one family per axis; on ``pens`` every pen draws its kind."""

PER_PART_AXES = frozenset({"pens"})
"""Axes whose families are merged within a frame (each part draws among them) instead of drawn per frame."""


def _all_families() -> tuple[tuple[str, tuple[str, ...]], ...]:
    return tuple((axis, tuple(names)) for axis, names in FAMILIES.items())


PRESETS: dict[str, Preset] = {
    "paper": Preset(name="paper"),
    "random": Preset(
        name="random",
        fx=(370.0, 500.0),
        principal_jitter_px=8.0,
        camera_height_mm=(700.0, 900.0),
        camera_tilt_deg=(0.0, 6.0),
        camera_yaw_deg=(-6.0, 6.0),
        camera_offset_mm=40.0,
        baseline_mm=(75.0, 95.0),
        disparity_noise_px=(0.05, 0.1),
        discrete_height_share=0.4,
        floor_tilt_deg=(0.0, 4.0),
        bin_floor_mm=((260.0, 350.0), (190.0, 260.0)),
        bin_wall_height_mm=(70.0, 150.0),
        bin_wall_flare_deg=(3.0, 15.0),
        bin_yaw_deg=(-90.0, 90.0),
        bin_colors=((0.45, 0.16, 0.02), (0.05, 0.30, 0.05), (0.05, 0.05, 0.45), (0.2, 0.2, 0.2),
                    (0.5, 0.5, 0.5), (0.05, 0.2, 0.5), (0.08, 0.08, 0.08), (0.6, 0.55, 0.45)),
        bin_specular=(0.05, 0.7),
        pen_count=(0, 12),
        pens=(PenKind(length_mm=(115.0, 145.0), width_mm=(22.0, 31.0), thickness_mm=(12.0, 17.0),
                      body_colors=((0.02, 0.02, 0.02), (0.05, 0.75, 0.70), (0.45, 0.05, 0.75), (0.05, 0.45, 0.85),
                                   (0.70, 0.35, 0.05), (0.05, 0.55, 0.10), (0.75, 0.75, 0.75), (0.5, 0.05, 0.05)),
                      cap_colors=((0.05, 0.75, 0.70), (0.45, 0.05, 0.75), (0.05, 0.45, 0.85), (0.70, 0.35, 0.05),
                                  (0.05, 0.55, 0.10), (0.02, 0.02, 0.02), (0.8, 0.8, 0.8))),),
        neighbour_share=0.3,
        board_color=(0.45, 0.85),
        background_colors=((0.05, 0.05, 0.05), (0.2, 0.25, 0.3), (0.1, 0.2, 0.3), (0.3, 0.3, 0.3)),
        light_offset_mm=900.0,
        light_height_mm=(1000.0, 2200.0),
        light_intensity=(0.6, 1.3),
        ambient=(0.15, 0.5),
        white_balance_jitter=0.15,
        exposure=(0.7, 1.3),
        blur_sigma_px=(0.3, 1.0),
        noise_sigma=(0.8, 4.0),
        distractors=(0, 3),
    ),
}
PRESETS["wide"] = replace(PRESETS["random"], name="wide", distractors=(0, 0), families=_all_families())
"""``wide``: the random preset's cell geometry and appearance, with every family of every axis."""


class FamilyError(ValueError):
    """A family selection that names an unknown axis or family, or leaves an axis with none."""


def with_families(preset: Preset, only: dict[str, list[str]] | None = None,
                  exclude: dict[str, list[str]] | None = None) -> Preset:
    """``preset`` drawing, on each axis of ``only``, only those families, and never those of ``exclude``.

    An axis the preset does not draw yet starts from all its families when excluded from, so ``paper`` with
    ``only={"bin": ["black_esd"]}`` is the paper cell with a black bin.
    """
    axes = dict(preset.families)
    for source, keep in ((only or {}, True), (exclude or {}, False)):
        for axis, names in source.items():
            if axis not in FAMILIES:
                raise FamilyError(f"unknown family axis {axis!r} (choose from {', '.join(FAMILIES)})")
            for n in names:
                if n not in FAMILIES[axis]:
                    raise FamilyError(f"unknown {axis} family {n!r} (choose from {', '.join(FAMILIES[axis])})")
            current = axes.get(axis, tuple(FAMILIES[axis]))
            axes[axis] = tuple(n for n in current if (n in names) == keep)
            if not axes[axis]:
                raise FamilyError(f"no {axis} family left for preset {preset.name!r}")
    return replace(preset, families=tuple((a, axes[a]) for a in FAMILIES if a in axes))


def draw_families(preset: Preset, rng: np.random.Generator) -> tuple[Preset, dict[str, str | list[str]]]:
    """The preset of one frame: one family drawn per axis (merged on ``PER_PART_AXES``), and what was drawn."""
    if not preset.families:
        return preset, {}
    changes: dict[str, Any] = {}
    drawn: dict[str, str | list[str]] = {}
    for axis, names in preset.families:
        if axis in PER_PART_AXES:
            for field_name in FAMILIES[axis][names[0]].values:
                changes[field_name] = tuple(v for n in names for v in FAMILIES[axis][n].values[field_name])
            drawn[axis] = list(names)
        else:
            name = names[int(rng.integers(len(names)))]
            changes.update(FAMILIES[axis][name].values)
            drawn[axis] = name
    return replace(preset, families=(), **changes), drawn


def _check_families() -> None:
    """Families of different axes must set disjoint fields, and only fields a preset has."""
    known = {f.name for f in fields(Preset)}
    owner: dict[str, str] = {}
    for axis, families in FAMILIES.items():
        for fam in families.values():
            for key in fam.values:
                if key not in known or owner.setdefault(key, axis) != axis:
                    raise AssertionError(f"family field {key!r} of axis {axis!r} is unknown or shared")


_check_families()


def cell_families(preset: Preset) -> dict[str, list[str]]:
    """Per axis, the families whose fields equal the preset's own (``paper``: its glossy blue bin, standard light,
    D455, no distractors); an axis none of them matches is left out."""
    out: dict[str, list[str]] = {}
    for axis, families in FAMILIES.items():
        names = [n for n, fam in families.items() if all(getattr(preset, k) == v for k, v in fam.values.items())]
        if names:
            out[axis] = names
    return out


def frame_families(synthetic: dict[str, Any]) -> dict[str, list[str]]:
    """Per axis, the families one generated frame shows: those its ``synthetic.families`` records, and on the other
    axes its preset's own (:func:`cell_families`); empty for a frame of an unknown preset."""
    preset = PRESETS.get(synthetic.get("preset", ""))
    out = {} if preset is None else cell_families(replace(preset, families=()))
    for axis, names in (synthetic.get("families") or {}).items():
        out[axis] = [names] if isinstance(names, str) else list(names)
    return out
