"""Random scene layout: camera, board, a bin raised on a wedge, pens (or parts of part specs) stacked without
interpenetration.

World coordinates are the board frame made right-handed (FORMATS.md §1): x toward marker ID1, y toward ID2,
z *into* the table, so a height above the table is h = −z. A camera with R = I looks straight down with its
image x along board x. Pens are placed by dropping them one by one onto a height field of the bin floor: each
rests on the highest support under it (floor or earlier pens), tilting when it lies across another pen. Parts of
a spec (``--part``) are built of the same sections (:class:`PenPart`, of any shape of FORMATS.md §5) and dropped
the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import cv2
import numpy as np

from daemon.board import Board
from tools.synth.part_spec import ROUND_SHAPES, PartSpec
from tools.synth.presets import Color, PenKind, Preset
from tools.synth.raycast import EllipticCylinder, Polygon, Prism, Sphere

WIDTH, HEIGHT = 640, 480
FLOOR_THICKNESS_MM = 4.0
_HF_CELL_MM = 1.5


@dataclass(frozen=True)
class CameraPose:
    """Pinhole colour camera; X_cam = R · (X_world − C)."""

    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    baseline_mm: float

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and depths z (N,) of world points (N, 3)."""
        pc = (np.asarray(points, float) - self.C) @ self.R.T
        uv = pc @ self.K.T
        return uv[:, :2] / uv[:, 2:3], pc[:, 2]

    @property
    def t(self) -> np.ndarray:
        """Translation of the board → camera transform."""
        return -self.R @ self.C


@dataclass(frozen=True)
class Surface:
    """A flat surface of the bin with its material."""

    polygon: Polygon
    color: Color
    specular: float
    shininess: float
    opacity: float = 1.0
    """Below 1 the surface is see-through: what lies behind it (the table) shows in its colour."""


@dataclass(frozen=True)
class Bin:
    """An open bin with sloped walls, raised on a wedge; ``frame`` columns are its u, v, up axes in world."""

    frame: np.ndarray
    floor_origin: np.ndarray
    floor_half: tuple[float, float]
    floor: Surface
    walls: list[Surface]
    rims: list[Surface]
    wedge: list[Surface]
    """The sides of the wedge under the floor, down to the table."""

    def all_surfaces(self) -> list[Surface]:
        return [self.floor, *self.walls, *self.rims, *self.wedge]

    def vertices(self) -> np.ndarray:
        return np.concatenate([s.polygon.vertices for s in self.all_surfaces()])


Section = Literal["ellipse", "capsule", "box", "hex", "l"]
"""A section's cross-section: an ellipse a × b (a pen, a flat bar, a cylinder), a round bar with ball ends, a
rectangle 2a × 2b, a hexagon lying on a face (a = half across corners, b = half across flats), an L of legs ``wall``
thick (its horizontal leg on the support, its upright leg at −y)."""

_ROUND: frozenset[str] = frozenset({"ellipse", "capsule"})


@dataclass(frozen=True)
class PenPart:
    """One section of a part along its axis (a pen's cap, body, end plug or clip; a bolt's shank or head).

    ``z`` lifts the section's axis above the part's (a clip lies on top of the cap); ``a``, ``b`` are its half
    extents across (y) and up (z).
    """

    x0: float
    x1: float
    a: float
    b: float
    color: Color
    z: float = 0.0
    section: Section = "ellipse"
    wall: float = 0.0
    """The legs' thickness of an L section."""
    rounded: tuple[bool, bool] = (True, True)
    """Which ends (at x0, at x1) of a capsule section are balls: a capsule part's outer ends, not the cap's joint."""

    @property
    def round(self) -> bool:
        """Whether the top is curved across (an ellipse), rather than flat at ``b``."""
        return self.section in _ROUND

    def solids(self, R: np.ndarray, origin: np.ndarray) -> list[EllipticCylinder | Prism | Sphere]:
        """The ray-castable solids of the section, ``origin`` its axis point at x = 0 (world)."""
        a, b, x0, x1 = self.a, self.b, self.x0, self.x1
        if self.section == "ellipse":
            return [EllipticCylinder(R, origin, x0, x1, a, b)]
        if self.section == "capsule":
            (c0, c1), r = self.straight, self.ball
            return [EllipticCylinder(R, origin, c0, c1, a, b), *[Sphere(R, origin, c, r) for c, _ in self.balls()]]
        return [Prism(R, origin, x0, x1, q) for q in self.polygons()]

    def polygons(self) -> list[np.ndarray]:
        """The convex pieces (K, 2) of a flat-sided section, counter-clockwise in local (y, z)."""
        a, b, w = self.a, self.b, self.wall
        if self.section == "box":
            return [np.array([[-a, -b], [a, -b], [a, b], [-a, b]])]
        if self.section == "hex":
            ang = np.deg2rad(np.arange(0, 360, 60))
            return [np.stack([a * np.cos(ang), a * np.sin(ang)], axis=1)]
        return [np.array([[-a, -b], [a, -b], [a, -b + w], [-a, -b + w]]),  # l: horizontal leg, upright leg
                np.array([[-a, -b + w], [-a + w, -b + w], [-a + w, b], [-a, b]])]

    @property
    def ball(self) -> float:
        """A capsule's end radius: its own, or less when the section is too short for its balls."""
        return min(self.a, (self.x1 - self.x0) / max(sum(self.rounded), 1))

    @property
    def straight(self) -> tuple[float, float]:
        """The x range of a capsule section's cylinder, between its balls."""
        r = self.ball
        return self.x0 + r * self.rounded[0], self.x1 - r * self.rounded[1]

    def balls(self) -> list[tuple[float, float]]:
        """A capsule section's balls: (centre x, −1 or +1 the way it faces)."""
        c0, c1 = self.straight
        return [(c, side) for c, side, on in ((c0, -1.0, self.rounded[0]), (c1, 1.0, self.rounded[1])) if on]

    def top(self, x: float) -> float:
        """Height of the section's top above its axis on the centre line (y = 0) at ``x``."""
        if self.section == "capsule":
            c0, c1 = self.straight
            beyond = max(c0 - x, x - c1, 0.0)
            r = self.ball
            return self.b if beyond == 0.0 else float(np.sqrt(max(r * r - beyond * beyond, 0.0)))
        return -self.b + self.wall if self.section == "l" else self.b

    def top_across(self, s: np.ndarray) -> np.ndarray:
        """Height of the section's top above its axis at ``s`` half widths across (−1..1): what a part dropped on it
        rests on. Curved across an ellipse or capsule; an L's upright leg at −y, its lying leg a wall high."""
        if self.round:
            return self.b * np.sqrt(np.clip(1 - s**2, 0, 1))
        if self.section == "l":
            return np.where(s * self.a <= -self.a + self.wall, self.b, -self.b + self.wall)
        return np.full(np.shape(s), self.b)

    def outline(self, n: int) -> list[np.ndarray]:
        """Local points (with ``z``) whose projected hull covers the section's image."""
        if self.section in _ROUND:
            ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
            rims: list[tuple[float, float, float]] = [(x, self.a, self.b) for x in (self.x0, self.x1)]
            if self.section == "capsule":  # the rims, and rings over the balls widened to enclose them
                r, grow = self.ball, 1.0 / np.cos(np.pi / 16)
                rims = [(x, self.a, self.b) for x in self.straight] + [
                    (c + side * r * np.cos(phi) * grow, r * np.sin(phi) * grow, r * np.sin(phi) * grow)
                    for c, side in self.balls() for phi in np.linspace(0, np.pi / 2, 5)[:-1]]
            return [np.stack([np.full(n, x), a * np.cos(ang), self.z + b * np.sin(ang)], axis=1) for x, a, b in rims]
        q = np.concatenate(self.polygons())
        return [np.c_[np.full(len(q), x), q[:, 0], self.z + q[:, 1]] for x in (self.x0, self.x1)]


@dataclass(frozen=True)
class Pen:
    """A part lying in the bin (a pen, or a part of a spec): its local frame (x along the axis, y across, z up
    away from its support) and sections.

    A pen's ``parts`` are the coaxial sections in order along x, the body always second, with its printed
    ``text``; ``clip`` is an optional extra. A part of a spec has its body and its optional cap, no text.
    """

    R: np.ndarray
    centre: np.ndarray
    parts: list[PenPart]
    text: np.ndarray | None = None
    """Greyscale label printed on the body's top (values 0..1, 1 = ink)."""
    text_span: tuple[float, float] = (0.0, 0.0)
    text_color: Color = (0.0, 0.0, 0.0)
    clip: PenPart | None = None
    label_color: Color | None = None
    """The colour of a label patch under the text, or None (text printed on the body)."""
    cls: str = "pen"
    """The class written to the labels."""
    grasp_x: float = 0.0
    """Where along the axis the gripper takes the part."""
    specular: float = 0.25

    def all_parts(self) -> list[PenPart]:
        return [*self.parts, self.clip] if self.clip else list(self.parts)

    def solids(self) -> list[list[EllipticCylinder | Prism | Sphere]]:
        """Per section (``all_parts`` order), its ray-castable solids."""
        return [p.solids(self.R, self.centre + self.R[:, 2] * p.z) for p in self.all_parts()]

    @property
    def half_length(self) -> float:
        return max(max(abs(p.x0), abs(p.x1)) for p in self.parts)

    def top_centre(self) -> np.ndarray:
        """The pick point: the top surface at the grasp point along the axis (world)."""
        x = self.grasp_x
        p = next(p for p in self.parts if p.x0 <= x <= p.x1)
        return self.centre + self.R[:, 0] * x + self.R[:, 2] * (p.z + p.top(x))

    def outline_points(self, n: int = 24) -> np.ndarray:
        """Points on the rims of every section's ends: their projected hull is the silhouette."""
        return np.concatenate([self.centre + local @ self.R.T for p in self.all_parts() for local in p.outline(n)])


@dataclass(frozen=True)
class Light:
    """A point light with an ambient term; with ``spot_axis`` a spot light whose cone ends at ``spot_cos``."""

    position: np.ndarray
    intensity: float
    ambient: float
    penumbra_px: float = 1.5
    spot_axis: np.ndarray | None = None
    spot_cos: float = -1.0


@dataclass(frozen=True)
class Appearance:
    """Image-formation parameters."""

    board_color: float
    board_half: tuple[float, float]
    board_centre: np.ndarray
    background: Color
    white_balance: np.ndarray
    exposure: float
    blur_sigma_px: float
    noise_sigma: float
    disparity_noise_px: float
    stereo_fx_px: float = 0.0
    projector: bool = True
    sensor_gain: float = 1.0
    shot_noise: float = 0.0
    shading_field: float = 0.0


@dataclass(frozen=True)
class Solid:
    """A non-pen object made of one elliptic cylinder, with its material."""

    shape: EllipticCylinder
    color: Color
    specular: float
    hole_mm: float = 0.0
    """Radius of a coaxial hole (a tape roll's core); 0 = solid."""


@dataclass(frozen=True)
class Scene:
    """Everything needed to render one frame."""

    camera: CameraPose
    board: Board
    bin: Bin
    pens: list[Pen]
    distractors: list[Surface]
    light: Light
    look: Appearance
    clutter: list[Solid] = field(default_factory=list)
    """Non-pen solids in the bin (tape rolls, cable ties); never ground truth."""


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, float) * angle_rad)[0]


def _random_tilt(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    phi = rng.uniform(0, 2 * np.pi)
    return _rotation(np.array([np.cos(phi), np.sin(phi), 0.0]), np.deg2rad(_uniform(rng, (0.0, max_deg))))


def sample_camera(rng: np.random.Generator, preset: Preset, board: Board) -> CameraPose:
    """A camera above the board centre, looking down, with small tilt and yaw."""
    fx = _uniform(rng, preset.fx)
    fy = fx * rng.uniform(0.998, 1.002)
    j = preset.principal_jitter_px
    K = np.array([[fx, 0, (WIDTH - 1) / 2 + rng.uniform(-j, j)], [0, fy, (HEIGHT - 1) / 2 + rng.uniform(-j, j)],
                  [0, 0, 1.0]])
    centre = board.roi_centres_mm().mean(axis=0) + rng.uniform(-1, 1, 2) * preset.camera_offset_mm
    height = _uniform(rng, preset.camera_height_mm)
    yaw = _rotation(np.array([0, 0, 1.0]), np.deg2rad(_uniform(rng, preset.camera_yaw_deg)))
    tilt = _random_tilt(rng, preset.camera_tilt_deg[1])
    R = (tilt @ yaw).T  # world → camera; the camera axes are the columns of tilt @ yaw
    # keep the board centre near the image centre despite the tilt: the camera moves opposite to its tilt
    C = np.array([centre[0], centre[1], -height])
    look_at = C + (tilt @ yaw)[:, 2] * height
    C[:2] -= (look_at[:2] - centre) * 0.8
    return CameraPose(K, R, C, _uniform(rng, preset.baseline_mm))


def _make_bin(frame: np.ndarray, origin: np.ndarray, half: tuple[float, float], wall_h: float,
              flare_deg: float, color: Color, specular: float, gloss: float = 40.0, opacity: float = 1.0) -> Bin:
    A, B = half
    grow = wall_h * np.tan(np.deg2rad(flare_deg))
    rim = 10.0

    def world(u: float, v: float, w: float) -> np.ndarray:
        return origin + frame @ np.array([u, v, w])

    floor = [world(-A, -B, 0), world(A, -B, 0), world(A, B, 0), world(-A, B, 0)]
    top = [world(-A - grow, -B - grow, wall_h), world(A + grow, -B - grow, wall_h),
           world(A + grow, B + grow, wall_h), world(-A - grow, B + grow, wall_h)]
    lip = [world(-A - grow - rim, -B - grow - rim, wall_h), world(A + grow + rim, -B - grow - rim, wall_h),
           world(A + grow + rim, B + grow + rim, wall_h), world(-A - grow - rim, B + grow + rim, wall_h)]

    def band(inner: list[np.ndarray], outer: list[np.ndarray], c: Color, spec: float, shin: float,
             alpha: float = opacity) -> list[Surface]:
        return [Surface(Polygon(np.array([inner[k], inner[(k + 1) % 4], outer[(k + 1) % 4], outer[k]])), c, spec, shin,
                        alpha) for k in range(4)]

    bottom = [p + frame[:, 2] * -FLOOR_THICKNESS_MM for p in floor]
    on_table = [np.array([p[0], p[1], 0.0]) for p in bottom]
    wedge_color = tuple(min(1.0, c * 0.8) for c in color)
    return Bin(frame, origin, half, Surface(Polygon(np.array(floor)), color, specular, gloss, opacity),
               band(floor, top, color, specular, gloss), band(top, lip, color, specular, gloss),
               band(bottom, on_table, wedge_color, 0.1, 10.0, 1.0))


def _inside_convex(points: np.ndarray, hull: np.ndarray) -> np.ndarray:
    hull = cv2.convexHull(hull.astype(np.float32)).reshape(-1, 2).astype(float)
    inside = np.ones(len(points), dtype=bool)
    for k in range(len(hull)):
        e = hull[(k + 1) % len(hull)] - hull[k]
        rel = points - hull[k]
        cross = e[0] * rel[:, 1] - e[1] * rel[:, 0]
        inside &= cross >= 0 if cv2.contourArea(hull.astype(np.float32), oriented=True) > 0 else cross <= 0
    return inside


def sample_bin(rng: np.random.Generator, preset: Preset, board: Board, camera: CameraPose,
               floor_height_mm: float, aux: np.random.Generator | None = None) -> Bin:
    """A bin inside the marker square whose image does not cover any marker (quiet zone included).

    ``aux`` draws what the original presets do not vary (the opacity), leaving ``rng``'s stream as it was.
    """
    opacity = _uniform(aux or np.random.default_rng(0), preset.bin_opacity)
    centres = board.roi_centres_mm()
    # each marker with a quiet zone of a third of its size around it must stay visible
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)
    marker_pts = np.concatenate([board.centre_mm(i) + signs * board.marker_size_mm * 0.85 for i in board.markers])
    marker_px, _ = camera.project(np.c_[marker_pts, np.zeros(len(marker_pts))])
    scale = 1.0
    for attempt in range(200):
        if attempt and attempt % 40 == 0:
            scale *= 0.9
        half = (_uniform(rng, preset.bin_floor_mm[0]) / 2 * scale, _uniform(rng, preset.bin_floor_mm[1]) / 2 * scale)
        yaw = np.deg2rad(_uniform(rng, preset.bin_yaw_deg))
        centre = centres.mean(axis=0) + rng.uniform(-1, 1, 2) * 40.0
        e_u = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        e_v = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        frame = _random_tilt(rng, preset.floor_tilt_deg[1]) @ np.stack([e_u, e_v, np.cross(e_u, e_v)], axis=1)
        origin = np.array([centre[0], centre[1], -floor_height_mm])
        b = _make_bin(frame, origin, half, _uniform(rng, preset.bin_wall_height_mm),
                      _uniform(rng, preset.bin_wall_flare_deg), preset.bin_colors[rng.integers(len(preset.bin_colors))],
                      _uniform(rng, preset.bin_specular), preset.bin_shininess, opacity)
        bin_px, z = camera.project(b.vertices())
        if np.all(z > 0) and not _inside_convex(marker_px, bin_px).any():
            return b
    raise RuntimeError("could not place the bin clear of the markers; check the board and preset sizes")


def _text_texture(rng: np.random.Generator) -> np.ndarray:
    letters = "ABCDEFGHKLMNOPRSTUVWXYZ0123456789"
    word = "".join(letters[i] for i in rng.integers(len(letters), size=int(rng.integers(5, 10))))
    img = np.zeros((20, 12 * len(word) + 4), np.uint8)
    cv2.putText(img, word, (2, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 255, 1, cv2.LINE_AA)
    return img.astype(np.float32) / 255.0


def _pen_parts(rng: np.random.Generator, aux: np.random.Generator, kind: PenKind
               ) -> tuple[list[PenPart], Color, PenPart | None]:
    """The coaxial sections of one pen of ``kind`` (cap or tip, body, end plug), its body colour and its clip."""
    L = _uniform(rng, kind.length_mm)
    a = _uniform(rng, kind.width_mm) / 2
    b = _uniform(rng, kind.thickness_mm) / 2 if kind.shape == "flat_bar" else a
    body = kind.body_colors[rng.integers(len(kind.body_colors))]
    caps = [c for c in kind.cap_colors if c != body] or list(kind.cap_colors)
    cap = caps[rng.integers(len(caps))]
    cap_len = _uniform(rng, kind.cap_share) * L
    plug_len = rng.uniform(0.04, 0.07) * L
    h = L / 2
    capped = aux.random() >= kind.uncapped_share
    if capped:
        ca = a + _uniform(rng, kind.cap_extra_mm[0]) / 2
        cb = b + _uniform(rng, kind.cap_extra_mm[1]) / 2 if kind.shape == "flat_bar" else ca
        first = PenPart(-h, -h + cap_len, ca, cb, cap)
    else:  # uncapped: a short writing tip in the cap's colour instead of the cap
        tip = aux.uniform(0.35, 0.55)
        first = PenPart(-h, -h + aux.uniform(0.04, 0.07) * L, a * tip, b * tip, cap)
    pa = a - rng.uniform(1.0, 2.5)
    pb = b - rng.uniform(0.5, 1.5) if kind.shape == "flat_bar" else pa
    parts = [first, PenPart(first.x1, h - plug_len, a, b, body), PenPart(h - plug_len, h, max(pa, 0.5 * a),
                                                                          max(pb, 0.5 * b), cap)]
    clip = None
    if aux.random() < kind.clip_share:  # on the cap, or on the back end of an uncapped pen
        x0, x1 = (first.x0, first.x1) if capped else (h - 0.3 * L, h - 0.02 * L)
        under = first.b if capped else b
        cb = aux.uniform(0.4, 0.8)
        clip = PenPart(x0 + 0.15 * (x1 - x0), x1 - 0.05 * (x1 - x0), aux.uniform(1.2, 2.5), cb,
                       cap if aux.random() < 0.6 else (0.6, 0.6, 0.6), z=under + cb - 0.3)
    if rng.random() < 0.5:  # cap at the other end
        parts = [PenPart(-p.x1, -p.x0, p.a, p.b, p.color) for p in reversed(parts)]
        if clip:
            clip = PenPart(-clip.x1, -clip.x0, clip.a, clip.b, clip.color, clip.z)
    return parts, body, clip


_SECTIONS: dict[str, Section] = {"flat_bar": "ellipse", "cylinder": "ellipse", "capsule": "capsule", "box": "box",
                                  "hex_prism": "hex", "l_profile": "l"}


@dataclass(frozen=True)
class DrawnPart:
    """One part drawn from a spec: its sections along x (body and optional cap), grasp point and material."""

    sections: list[PenPart]
    grasp_x: float
    specular: float


def _section(spec_shape: str, x0: float, x1: float, width: float, thickness: float, color: Color, wall: float,
             rounded: tuple[bool, bool]) -> PenPart:
    """One section of a spec's part; ``rounded``: its outer ends, which a capsule rounds."""
    section = _SECTIONS[spec_shape]
    if section == "hex":  # lying on a face: half across corners wide, half across flats high
        return PenPart(x0, x1, width / np.sqrt(3.0), width / 2, color, section=section)
    height = width if spec_shape in ROUND_SHAPES else thickness
    return PenPart(x0, x1, width / 2, height / 2, color, section=section, wall=wall, rounded=rounded)


def draw_part(rng: np.random.Generator, spec: PartSpec) -> DrawnPart:
    """Draw one part of ``spec``: sizes, colours and material, the cap at a random end, centred on the whole part."""
    length = _uniform(rng, spec.length_mm)
    width = _uniform(rng, spec.width_mm)
    thickness = _uniform(rng, spec.thickness_mm) if spec.thickness_mm else width
    wall = _uniform(rng, spec.wall_mm) if spec.wall_mm else min(width, thickness) / 8
    color = spec.colors[int(rng.integers(len(spec.colors)))]
    specular = _uniform(rng, spec.specular)
    cap = spec.cap
    cap_len = _uniform(rng, cap.length_mm) if cap else 0.0
    h = (length + cap_len) / 2
    sections = [_section(spec.shape, -h + cap_len, h, width, thickness, color, wall, (not cap, True))]
    if cap:
        cap_w = _uniform(rng, cap.width_mm)
        cap_t = _uniform(rng, cap.thickness_mm) if cap.thickness_mm else thickness * cap_w / width
        colors = cap.colors or spec.colors
        cap_wall = wall * min(cap_w, cap_t) / min(width, thickness)
        sections.insert(0, _section(spec.shape, -h, -h + cap_len, cap_w, cap_t,
                                    colors[int(rng.integers(len(colors)))], cap_wall, (True, False)))
    grasp = -spec.grasp.offset_mm  # toward the cap, which is at −x
    if rng.random() < 0.5:  # the cap at the other end
        sections = [replace(p, x0=-p.x1, x1=-p.x0, rounded=p.rounded[::-1]) for p in reversed(sections)]
        grasp = -grasp
    return DrawnPart(sections, grasp, specular)


class _HeightField:
    """Top height above the bin floor on a grid over the floor rectangle (bin u, v coordinates)."""

    def __init__(self, half: tuple[float, float]) -> None:
        self.half = half
        self.nu = int(np.ceil(2 * half[0] / _HF_CELL_MM)) + 1
        self.nv = int(np.ceil(2 * half[1] / _HF_CELL_MM)) + 1
        self.h = np.zeros((self.nv, self.nu), np.float32)

    def cells(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        iu = np.clip(np.rint((uv[..., 0] + self.half[0]) / _HF_CELL_MM).astype(int), 0, self.nu - 1)
        iv = np.clip(np.rint((uv[..., 1] + self.half[1]) / _HF_CELL_MM).astype(int), 0, self.nv - 1)
        return iv, iu

    def support(self, uv: np.ndarray) -> np.ndarray:
        dilated = cv2.dilate(self.h, np.ones((3, 3), np.uint8))
        return dilated[self.cells(uv)]


def _drop_pen(hf: _HeightField, parts: list[PenPart], centre_uv: np.ndarray, yaw: float,
              clip: PenPart | None = None) -> tuple[float, float] | None:
    """Rest a pen on the height field: (axis height at the centre, slope) or None if it would stand too steep."""
    t = np.arange(parts[0].x0, parts[-1].x1 + 0.5, 1.0)
    part_of = np.searchsorted([p.x1 for p in parts], t, side="left").clip(0, len(parts) - 1)
    a = np.array([p.a for p in parts])[part_of]
    b = np.array([p.b for p in parts])[part_of]
    # across: 15 samples, or for an L at least two in its upright leg, so that its edge is in the height field
    s = np.linspace(-1, 1, max([15] + [int(np.ceil(4 * p.a / p.wall)) + 1 for p in parts if p.section == "l"]))
    d = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-d[1], d[0]])
    uv = centre_uv + t[:, None, None] * d + (s[None, :, None] * a[:, None, None]) * n
    q = hf.support(uv).max(axis=1) + b + 0.3
    # the axis line rests on the upper convex hull of q(t): find the hull edge above t = 0
    pts = np.stack([t, q], axis=1)
    hull: list[np.ndarray] = []
    for p in pts:
        while len(hull) >= 2 and ((hull[-1][0] - hull[-2][0]) * (p[1] - hull[-2][1])
                                  - (hull[-1][1] - hull[-2][1]) * (p[0] - hull[-2][0])) >= 0:
            hull.pop()
        hull.append(p)
    hull_arr = np.array(hull)
    k = int(np.clip(np.searchsorted(hull_arr[:, 0], 0.0) - 1, 0, len(hull_arr) - 2))
    (t0, q0), (t1, q1) = hull_arr[k], hull_arr[k + 1]
    slope = (q1 - q0) / (t1 - t0)
    if abs(slope) > np.tan(np.deg2rad(22)):
        return None
    centre_h = q0 - slope * t0
    top = (centre_h + slope * t)[:, None] + np.stack([p.top_across(s) for p in parts])[part_of]
    if clip is not None:  # the clip raises the top where it lies
        on = ((t >= clip.x0) & (t <= clip.x1))[:, None] & (np.abs(s[None, :] * a[:, None]) <= clip.a)
        top = np.where(on, (centre_h + slope * t)[:, None] + clip.z + clip.b, top)
    iv, iu = hf.cells(uv)
    np.maximum.at(hf.h, (iv, iu), top.astype(np.float32))
    return float(centre_h), float(slope)


def _place(rng: np.random.Generator, preset: Preset, b: Bin, hf: _HeightField,
           placed: list[tuple[np.ndarray, float, float]], parts: list[PenPart], clip: PenPart | None = None
           ) -> tuple[np.ndarray, np.ndarray] | None:
    """Drop one part (its sections along x) into the bin: random, or next to / across an earlier one, resting on
    what lies there; its world rotation and centre, or None after 40 tries. ``placed`` and ``hf`` take it in."""
    half_len = parts[-1].x1
    a_max = max(p.a for p in parts)
    for _attempt in range(40):
        if placed and rng.random() < preset.neighbour_share:
            c0, yaw0, w0 = placed[rng.integers(len(placed))]
            if rng.random() < 0.5:  # alongside, touching or nearly
                yaw = yaw0 + rng.normal(0, np.deg2rad(8))
                side = rng.choice([-1.0, 1.0]) * (w0 + a_max + rng.uniform(0.0, 3.0))
                along = rng.uniform(-0.6, 0.6) * half_len
                centre = c0 + side * np.array([-np.sin(yaw0), np.cos(yaw0)]) + along * np.array(
                    [np.cos(yaw0), np.sin(yaw0)])
            else:  # across
                yaw = yaw0 + rng.uniform(np.deg2rad(25), np.deg2rad(155))
                centre = c0 + rng.uniform(-0.5, 0.5, 2) * half_len
        else:
            yaw = rng.uniform(0, np.pi)
            centre = rng.uniform(-1, 1, 2) * np.array(b.floor_half)
        d = np.array([np.cos(yaw), np.sin(yaw)])
        n = np.array([-d[1], d[0]])
        corners = centre + np.array([[sx * half_len, sy * a_max] for sx in (-1, 1) for sy in (-1, 1)]) @ np.stack(
            [d, n])
        if np.any(np.abs(corners) > np.array(b.floor_half) - 2.0):
            continue
        rest = _drop_pen(hf, parts, centre, yaw, clip)
        if rest is None:
            continue
        h, slope = rest
        axis_local = np.array([np.cos(yaw), np.sin(yaw), slope]) / np.hypot(1.0, slope)
        across_local = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        up_local = np.cross(axis_local, across_local)
        placed.append((centre, yaw, a_max))
        return b.frame @ np.stack([axis_local, across_local, up_local], axis=1), b.floor_origin + b.frame @ np.array(
            [centre[0], centre[1], h])
    return None


def sample_pens(rng: np.random.Generator, preset: Preset, b: Bin, aux: np.random.Generator | None = None,
                hf: _HeightField | None = None) -> list[Pen]:
    """Drop pens into the bin: random, or next to / across an earlier one; never through one another.

    Each pen draws its kind among ``preset.pens``; ``hf`` holds what already lies in the bin (clutter).
    """
    aux = aux or np.random.default_rng(0)
    count = int(rng.integers(preset.pen_count[0], preset.pen_count[1] + 1))
    hf = hf or _HeightField(b.floor_half)
    pens: list[Pen] = []
    placed: list[tuple[np.ndarray, float, float]] = []  # centre uv, yaw, half width
    for _ in range(count):
        kind = preset.pens[int(aux.integers(len(preset.pens)))]
        parts, body, clip = _pen_parts(rng, aux, kind)
        pose = _place(rng, preset, b, hf, placed, parts, clip)
        if pose is None:
            continue
        R, centre_w = pose
        text = _text_texture(rng)
        body_part = parts[1]
        span_len = body_part.x1 - body_part.x0
        span = (body_part.x0 + 0.1 * span_len, body_part.x1 - 0.15 * span_len)
        label: Color | None = None
        if aux.random() < kind.label_share:
            label = tuple(float(v) for v in aux.uniform(0.7, 0.9) * np.ones(3) + aux.uniform(-0.05, 0.05, 3))
        ink: Color = (0.85, 0.85, 0.85) if np.mean(label or body) < 0.3 else (0.03, 0.03, 0.03)
        pens.append(Pen(R, centre_w, parts, text, span, ink, clip, label))
    return pens


def sample_spec_parts(rng: np.random.Generator, preset: Preset, b: Bin, hf: _HeightField) -> list[Pen]:
    """Drop parts of ``preset.parts`` (part specs) into the bin, each drawing its spec, as pens are dropped."""
    count = int(rng.integers(preset.pen_count[0], preset.pen_count[1] + 1))
    out: list[Pen] = []
    placed: list[tuple[np.ndarray, float, float]] = []
    for _ in range(count):
        spec = preset.parts[int(rng.integers(len(preset.parts)))]
        drawn = draw_part(rng, spec)
        pose = _place(rng, preset, b, hf, placed, drawn.sections)
        if pose is not None:
            out.append(Pen(pose[0], pose[1], drawn.sections, cls=spec.cls, grasp_x=drawn.grasp_x,
                           specular=drawn.specular))
    return out


def sample_distractors(rng: np.random.Generator, preset: Preset, b: Bin) -> list[Surface]:
    """Flat clutter on the bin floor (labels, paper scraps): thin quads just above the floor."""
    out = []
    for _ in range(int(rng.integers(preset.distractors[0], preset.distractors[1] + 1))):
        c = rng.uniform(-0.7, 0.7, 2) * np.array(b.floor_half)
        s = rng.uniform(10, 35, 2)
        ang = rng.uniform(0, np.pi)
        R2 = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        quad = [c + R2 @ (s * np.array(sg)) for sg in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        verts = np.array([b.floor_origin + b.frame @ np.array([q[0], q[1], 0.2]) for q in quad])
        out.append(Surface(Polygon(verts), tuple(rng.uniform(0.1, 0.9, 3)), 0.05, 10.0))
    return out


def _footprint(hf: _HeightField, b: Bin, uv: np.ndarray, height: float, stack: bool = False) -> float:
    """Raise the height field over the convex polygon ``uv`` (bin floor mm) to ``height`` above the floor, or
    with ``stack`` above what lies there already; returns that support's height (0 without ``stack``)."""
    mask = np.zeros(hf.h.shape, np.uint8)
    grid = (uv + np.array(b.floor_half)) / _HF_CELL_MM
    cv2.fillConvexPoly(mask, np.rint(grid * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    inside = mask > 0
    base = float(hf.h[inside].max()) if stack and inside.any() else 0.0
    hf.h[inside] = np.maximum(hf.h[inside], base + height)
    return base


def _floor_frame(b: Bin, centre_uv: np.ndarray, yaw: float, lift: float) -> tuple[np.ndarray, np.ndarray]:
    """World rotation (columns: along, across, up) and origin of an object lying on the bin floor."""
    local = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return b.frame @ local, b.floor_origin + b.frame @ np.array([centre_uv[0], centre_uv[1], lift])


def sample_clutter(aux: np.random.Generator, preset: Preset, b: Bin, hf: _HeightField
                   ) -> tuple[list[Surface], list[Solid]]:
    """Non-pen objects on the bin floor, written into ``hf`` so that pens rest on them.

    A tape roll (a tube lying flat), a few cable ties, a cloth, a paper sheet.
    """
    surfaces: list[Surface] = []
    solids: list[Solid] = []
    half = np.array(b.floor_half)
    for _ in range(int(aux.integers(preset.clutter[0], preset.clutter[1] + 1))):
        kind = aux.choice(["tape", "ties", "cloth", "paper"])
        yaw = aux.uniform(0, np.pi)
        if kind == "tape":
            r, h = aux.uniform(22.0, 40.0), aux.uniform(12.0, 25.0)
            c = aux.uniform(-1, 1, 2) * np.maximum(half - r - 3.0, 1.0)
            ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
            base = _footprint(hf, b, c + r * np.stack([np.cos(ang), np.sin(ang)], axis=1), h, stack=True)
            R, origin = _floor_frame(b, c, 0.0, base)
            color = [(0.25, 0.45, 0.60), (0.55, 0.60, 0.62), (0.04, 0.04, 0.04), (0.8, 0.8, 0.8), (0.1, 0.6, 0.7)]
            solids.append(Solid(EllipticCylinder(R[:, [2, 0, 1]], origin, 0.0, h, r, r),
                                color[aux.integers(len(color))], 0.3, r * aux.uniform(0.55, 0.75)))
        elif kind == "ties":
            shade = (0.8, 0.8, 0.78) if aux.random() < 0.6 else (0.03, 0.03, 0.03)
            for _tie in range(int(aux.integers(2, 6))):
                half_len, w = aux.uniform(50.0, 100.0), aux.uniform(2.5, 4.8)
                yaw = aux.uniform(0, np.pi)
                d = np.array([np.cos(yaw), np.sin(yaw)])
                c = aux.uniform(-1, 1, 2) * np.maximum(half - half_len * np.abs(d) - 3.0, 1.0)
                R, origin = _floor_frame(b, c, yaw, 0.6)
                solids.append(Solid(EllipticCylinder(R, origin, -half_len, half_len, w / 2, 0.6), shade, 0.2))
                n = np.array([-d[1], d[0]])
                _footprint(hf, b, np.array([c + sx * half_len * d + sy * w / 2 * n for sx, sy in
                                            ((-1, -1), (1, -1), (1, 1), (-1, 1))]), 1.2)
        else:
            size = aux.uniform(100.0, 170.0, 2) if kind == "cloth" else np.array([105.0, 148.0]) * aux.uniform(0.7, 1.0)
            lift = 2.0 if kind == "cloth" else 0.3
            size = np.minimum(size, 2 * half - 10.0)
            c = aux.uniform(-1, 1, 2) * np.maximum(half - size.max() / 2, 1.0)
            R2 = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            quad = np.array([c + R2 @ (size / 2 * np.array(sg)) for sg in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
            verts = np.array([b.floor_origin + b.frame @ np.array([q[0], q[1], lift]) for q in quad])
            color = tuple(aux.uniform(0.05, 0.7, 3)) if kind == "cloth" else tuple(aux.uniform(0.78, 0.9) * np.ones(3))
            surfaces.append(Surface(Polygon(verts), color, 0.02 if kind == "cloth" else 0.08, 5.0))
            _footprint(hf, b, quad, lift)
    return surfaces, solids


def sample_scene(rng: np.random.Generator, preset: Preset, board: Board) -> Scene:
    """Draw a whole scene from ``preset``.

    What the original presets do not vary is drawn from a child generator of ``rng`` (``spawn`` leaves
    ``rng``'s own stream untouched), so ``paper`` and ``random`` scenes stay exactly what they were.
    """
    aux = rng.spawn(1)[0]
    camera = sample_camera(rng, preset, board)
    if rng.random() < preset.discrete_height_share:
        object_h = float(rng.choice(preset.object_heights_mm))
    else:
        object_h = _uniform(rng, (min(preset.object_heights_mm), max(preset.object_heights_mm)))
    if preset.parts:
        pen_thickness = float(np.mean([spec.mean_height_mm for spec in preset.parts])) + 1.5
    else:
        pen_thickness = float(np.mean([np.mean(k.thickness_mm if k.shape == "flat_bar" else k.width_mm)
                                       for k in preset.pens])) + 1.5
    floor_h = max(FLOOR_THICKNESS_MM, object_h - pen_thickness)
    b = sample_bin(rng, preset, board, camera, floor_h, aux)
    hf = _HeightField(b.floor_half)
    clutter_surfaces, clutter = sample_clutter(aux, preset, b, hf)
    pens = sample_spec_parts(rng, preset, b, hf) if preset.parts else sample_pens(rng, preset, b, aux, hf)
    distractors = sample_distractors(rng, preset, b) + clutter_surfaces
    centre = board.roi_centres_mm().mean(axis=0)
    phi = rng.uniform(0, 2 * np.pi)
    light_pos = np.array([centre[0] + np.cos(phi) * rng.uniform(0.3, 1.0) * preset.light_offset_mm,
                          centre[1] + np.sin(phi) * rng.uniform(0.3, 1.0) * preset.light_offset_mm,
                          -_uniform(rng, preset.light_height_mm)])
    spot_axis, spot_cos = None, -1.0
    if preset.spot_cone_deg is not None:  # aimed at a point of the bin floor
        aim = b.floor_origin + b.frame @ np.r_[aux.uniform(-0.5, 0.5, 2) * np.array(b.floor_half), 0.0]
        spot_axis = (aim - light_pos) / np.linalg.norm(aim - light_pos)
        spot_cos = float(np.cos(np.deg2rad(_uniform(aux, preset.spot_cone_deg))))
    light = Light(light_pos, _uniform(rng, preset.light_intensity), _uniform(rng, preset.ambient),
                  preset.penumbra_px, spot_axis, spot_cos)
    wb = 1.0 + rng.uniform(-1, 1, 3) * preset.white_balance_jitter
    look = Appearance(
        board_color=_uniform(rng, preset.board_color),
        board_half=(_uniform(rng, preset.board_size_mm[0]) / 2, _uniform(rng, preset.board_size_mm[1]) / 2),
        board_centre=centre + rng.uniform(-15, 15, 2),
        background=preset.background_colors[rng.integers(len(preset.background_colors))],
        white_balance=wb / wb.mean(),
        exposure=_uniform(rng, preset.exposure),
        blur_sigma_px=_uniform(rng, preset.blur_sigma_px),
        noise_sigma=_uniform(rng, preset.noise_sigma),
        disparity_noise_px=_uniform(rng, preset.disparity_noise_px),
        stereo_fx_px=preset.stereo_fx_px,
        projector=preset.projector,
        sensor_gain=_uniform(aux, preset.sensor_gain),
        shot_noise=preset.shot_noise,
        shading_field=preset.shading_field,
    )
    return Scene(camera, board, b, pens, distractors, light, look, clutter)
