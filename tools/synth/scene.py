"""Random scene layout: camera, board, a bin raised on a wedge, pens stacked without interpenetration.

World coordinates are the board frame made right-handed (FORMATS.md §1): x toward marker ID1, y toward ID2,
z *into* the table, so a height above the table is h = −z. A camera with R = I looks straight down with its
image x along board x. Pens are placed by dropping them one by one onto a height field of the bin floor: each
rests on the highest support under it (floor or earlier pens), tilting when it lies across another pen.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from daemon.board import Board
from tools.synth.presets import Color, Preset
from tools.synth.raycast import EllipticCylinder, Polygon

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


@dataclass(frozen=True)
class PenPart:
    """One section of a pen (body, cap, end plug) as an elliptic cylinder along the pen axis."""

    x0: float
    x1: float
    a: float
    b: float
    color: Color


@dataclass(frozen=True)
class Pen:
    """A highlighter: its local frame (x along the axis, y across, z up away from its support) and parts."""

    R: np.ndarray
    centre: np.ndarray
    parts: list[PenPart]
    text: np.ndarray
    """Greyscale label printed on the body's top (values 0..1, 1 = ink)."""
    text_span: tuple[float, float]
    text_color: Color

    def solids(self) -> list[EllipticCylinder]:
        return [EllipticCylinder(self.R, self.centre, p.x0, p.x1, p.a, p.b) for p in self.parts]

    @property
    def half_length(self) -> float:
        return max(abs(p.x0) for p in self.parts)

    def top_centre(self) -> np.ndarray:
        """The pick point: top surface at mid-length (world)."""
        b = next(p.b for p in self.parts if p.x0 <= 0.0 <= p.x1)
        return self.centre + self.R[:, 2] * b

    def outline_points(self, n: int = 24) -> np.ndarray:
        """Points on the rims of every part's end ellipses: their projected hull is the silhouette."""
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        pts = []
        for p in self.parts:
            for x in (p.x0, p.x1):
                local = np.stack([np.full(n, x), p.a * np.cos(ang), p.b * np.sin(ang)], axis=1)
                pts.append(self.centre + local @ self.R.T)
        return np.concatenate(pts)


@dataclass(frozen=True)
class Light:
    """A point light with an ambient term."""

    position: np.ndarray
    intensity: float
    ambient: float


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
              flare_deg: float, color: Color, specular: float) -> Bin:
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
    gloss = 40.0

    def band(inner: list[np.ndarray], outer: list[np.ndarray], c: Color, spec: float, shin: float) -> list[Surface]:
        return [Surface(Polygon(np.array([inner[k], inner[(k + 1) % 4], outer[(k + 1) % 4], outer[k]])), c, spec, shin)
                for k in range(4)]

    bottom = [p + frame[:, 2] * -FLOOR_THICKNESS_MM for p in floor]
    on_table = [np.array([p[0], p[1], 0.0]) for p in bottom]
    wedge_color = tuple(min(1.0, c * 0.8) for c in color)
    return Bin(frame, origin, half, Surface(Polygon(np.array(floor)), color, specular, gloss),
               band(floor, top, color, specular, gloss), band(top, lip, color, specular, gloss),
               band(bottom, on_table, wedge_color, 0.1, 10.0))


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
               floor_height_mm: float) -> Bin:
    """A bin inside the marker square whose image does not cover any marker (quiet zone included)."""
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
                      _uniform(rng, preset.bin_specular))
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


def _pen_parts(rng: np.random.Generator, preset: Preset) -> tuple[list[PenPart], Color]:
    L = _uniform(rng, preset.pen_length_mm)
    a = _uniform(rng, preset.pen_half_width_mm)
    b = _uniform(rng, preset.pen_half_height_mm)
    body = preset.pen_body_colors[rng.integers(len(preset.pen_body_colors))]
    caps = [c for c in preset.pen_cap_colors if c != body] or list(preset.pen_cap_colors)
    cap = caps[rng.integers(len(caps))]
    cap_len = rng.uniform(0.26, 0.34) * L
    plug_len = rng.uniform(0.04, 0.07) * L
    h = L / 2
    parts = [PenPart(-h, -h + cap_len, a + rng.uniform(1.0, 2.5), b + rng.uniform(0.8, 1.8), cap),
             PenPart(-h + cap_len, h - plug_len, a, b, body),
             PenPart(h - plug_len, h, a - rng.uniform(1.0, 2.5), b - rng.uniform(0.5, 1.5), cap)]
    if rng.random() < 0.5:  # cap at the other end
        parts = [PenPart(-p.x1, -p.x0, p.a, p.b, p.color) for p in reversed(parts)]
    return parts, body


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


def _drop_pen(hf: _HeightField, parts: list[PenPart], centre_uv: np.ndarray, yaw: float
              ) -> tuple[float, float] | None:
    """Rest a pen on the height field: (axis height at the centre, slope) or None if it would stand too steep."""
    t = np.arange(parts[0].x0, parts[-1].x1 + 0.5, 1.0)
    part_of = np.searchsorted([p.x1 for p in parts], t, side="left").clip(0, len(parts) - 1)
    a = np.array([p.a for p in parts])[part_of]
    b = np.array([p.b for p in parts])[part_of]
    s = np.linspace(-1, 1, 15)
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
    top = (centre_h + slope * t)[:, None] + b[:, None] * np.sqrt(np.clip(1 - s[None, :] ** 2, 0, 1))
    iv, iu = hf.cells(uv)
    np.maximum.at(hf.h, (iv, iu), top.astype(np.float32))
    return float(centre_h), float(slope)


def sample_pens(rng: np.random.Generator, preset: Preset, b: Bin) -> list[Pen]:
    """Drop pens into the bin: random, or next to / across an earlier one; never through one another."""
    count = int(rng.integers(preset.pen_count[0], preset.pen_count[1] + 1))
    hf = _HeightField(b.floor_half)
    pens: list[Pen] = []
    placed: list[tuple[np.ndarray, float, float]] = []  # centre uv, yaw, half width
    for _ in range(count):
        parts, body = _pen_parts(rng, preset)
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
            rest = _drop_pen(hf, parts, centre, yaw)
            if rest is None:
                continue
            h, slope = rest
            axis_local = np.array([np.cos(yaw), np.sin(yaw), slope]) / np.hypot(1.0, slope)
            across_local = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
            up_local = np.cross(axis_local, across_local)
            R = b.frame @ np.stack([axis_local, across_local, up_local], axis=1)
            centre_w = b.floor_origin + b.frame @ np.array([centre[0], centre[1], h])
            text = _text_texture(rng)
            body_part = next(p for p in parts if p.color == body and p.x0 <= 0.0 <= p.x1)
            span_len = body_part.x1 - body_part.x0
            span = (body_part.x0 + 0.1 * span_len, body_part.x1 - 0.15 * span_len)
            ink: Color = (0.85, 0.85, 0.85) if np.mean(body) < 0.3 else (0.03, 0.03, 0.03)
            pens.append(Pen(R, centre_w, parts, text, span, ink))
            placed.append((centre, yaw, a_max))
            break
    return pens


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


def sample_scene(rng: np.random.Generator, preset: Preset, board: Board) -> Scene:
    """Draw a whole scene from ``preset``."""
    camera = sample_camera(rng, preset, board)
    if rng.random() < preset.discrete_height_share:
        object_h = float(rng.choice(preset.object_heights_mm))
    else:
        object_h = _uniform(rng, (min(preset.object_heights_mm), max(preset.object_heights_mm)))
    pen_thickness = 2 * np.mean(preset.pen_half_height_mm) + 1.5
    floor_h = max(FLOOR_THICKNESS_MM, object_h - pen_thickness)
    b = sample_bin(rng, preset, board, camera, floor_h)
    pens = sample_pens(rng, preset, b)
    distractors = sample_distractors(rng, preset, b)
    centre = board.roi_centres_mm().mean(axis=0)
    phi = rng.uniform(0, 2 * np.pi)
    light_pos = np.array([centre[0] + np.cos(phi) * rng.uniform(0.3, 1.0) * preset.light_offset_mm,
                          centre[1] + np.sin(phi) * rng.uniform(0.3, 1.0) * preset.light_offset_mm,
                          -_uniform(rng, preset.light_height_mm)])
    light = Light(light_pos, _uniform(rng, preset.light_intensity), _uniform(rng, preset.ambient))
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
    )
    return Scene(camera, board, b, pens, distractors, light, look)
