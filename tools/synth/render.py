"""Ray-cast rendering of a :class:`Scene`: exact depth, an object-id buffer and a shaded colour image.

One primary ray per pixel (pixel centres, OpenCV convention); markers are supersampled 4×4 because their
corners must be sub-pixel accurate. Shading is Lambert + Blinn-Phong from one point light with hard shadows
cast by the pens and the bin walls. Rays are only tested against an object inside that object's image box.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from tools.synth.raycast import EllipticCylinder, facing, intersect_elliptic_cylinder, intersect_polygon, intersect_tube
from tools.synth.scene import HEIGHT, WIDTH, CameraPose, Pen, Scene, Surface

TABLE, BIN = 0, 1
PEN_ID0 = 10
"""Object-id buffer: 0 table, 1 bin and clutter, PEN_ID0 + i pen i."""


@dataclass
class Render:
    """Ideal (noise-free) render of one scene."""

    color: np.ndarray
    """Linear-light BGR float32 (H, W, 3), before camera effects."""
    depth_mm: np.ndarray
    """Depth along the optical axis, float64 (H, W)."""
    ids: np.ndarray
    """Object-id buffer, int32 (H, W)."""
    albedo_luma: np.ndarray
    specular: np.ndarray
    """Strength of the specular highlight (saturates the sensor above ~0.3)."""
    silhouette_px: list[int]
    """Per pen: pixels its full (unoccluded) silhouette covers."""
    see_through: np.ndarray | None = None
    """Per pixel 1 − opacity of the surface seen (a transparent bin), float32 (H, W); None when all opaque."""


def pixel_rays(camera: CameraPose) -> np.ndarray:
    """World directions (H·W, 3) of the rays through every pixel centre, scaled so that t is the depth z."""
    kinv = np.linalg.inv(camera.K)
    v, u = np.divmod(np.arange(WIDTH * HEIGHT, dtype=np.float64), WIDTH)
    dc = [kinv[i, 0] * u + kinv[i, 1] * v + kinv[i, 2] for i in range(3)]
    # world direction = R^T · dc
    return np.stack([dc[0] * camera.R[0, j] + dc[1] * camera.R[1, j] + dc[2] * camera.R[2, j] for j in range(3)],
                    axis=1)


def _pixels_covering(camera: CameraPose, points: np.ndarray) -> np.ndarray:
    """Flat indices of the pixels within ~1.5 px of the convex hull of the points' projections.

    Rays outside cannot hit a convex object spanned by ``points``; all pixels if a point is behind the camera.
    """
    px, z = camera.project(points)
    if np.any(z <= 0):
        return np.arange(WIDTH * HEIGHT)
    x0, y0 = np.floor(px.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 3
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, WIDTH), min(y1, HEIGHT)
    if cx0 >= cx1 or cy0 >= cy1:
        return np.zeros(0, np.int64)
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    hull = cv2.convexHull(((px - [x0, y0]) * 16).round().astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
    yy, xx = np.nonzero(mask)
    return (yy + cy0) * WIDTH + (xx + cx0)


_TEXELS_PER_MM = 2.0


def _board_texture(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The board as a 2-channel uint8 texture (reflectance, coverage) and the board-mm → texel transform."""
    look, board = scene.look, scene.board
    lo = look.board_centre - np.array(look.board_half)
    s = _TEXELS_PER_MM
    w, h = np.rint(2 * np.array(look.board_half) * s).astype(int)
    # texel (i, j) covers board mm [lo + i/s, lo + (i+1)/s): its centre is at lo + (i + 0.5)/s
    to_tex = np.array([[s, 0, -lo[0] * s - 0.5], [0, s, -lo[1] * s - 0.5], [0, 0, 1.0]])
    tex = np.empty((h, w, 2), np.uint8)
    tex[:, :, 0] = round(look.board_color * 255)
    tex[:, :, 1] = 255
    d = board.aruco_dictionary()
    side = round(board.marker_size_mm * s)
    dark = 0.03 / max(look.board_color, 0.05)
    for mid in board.markers:
        bits = cv2.aruco.generateImageMarker(d, mid, (d.markerSize + 2) * 16)
        patch = cv2.resize(bits, (side, side), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        x0, y0 = np.rint((board.centre_mm(mid) - board.marker_size_mm / 2 - lo) * s).astype(int)
        region = tex[max(y0, 0):y0 + side, max(x0, 0):x0 + side, 0]
        patch = patch[: region.shape[0], : region.shape[1]]
        region[:] = np.rint((dark + (1 - dark) * patch) * look.board_color * 255).astype(np.uint8)
    return tex, to_tex


def table_image(scene: Scene, supersample: int = 3) -> np.ndarray:
    """The table plane's reflectance as the camera sees it (H, W, 3), anti-aliased by supersampling."""
    cam = scene.camera
    tex, to_tex = _board_texture(scene)
    plane_to_img = cam.K @ np.c_[cam.R[:, 0], cam.R[:, 1], cam.t]
    n = supersample
    # pixel x ↔ supersampled x' = n·x + (n − 1)/2 (pixel centres)
    up = np.array([[n, 0, (n - 1) / 2], [0, n, (n - 1) / 2], [0, 0, 1.0]])
    big = cv2.warpPerspective(tex, up @ plane_to_img @ np.linalg.inv(to_tex), (WIDTH * n, HEIGHT * n),
                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0))
    small = cv2.resize(big, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    board, coverage = small[:, :, :1], small[:, :, 1:]
    return board + (1.0 - coverage) * np.asarray(scene.look.background, np.float32)


def render(scene: Scene) -> Render:
    """Ray-cast ``scene``."""
    cam = scene.camera
    o = cam.C
    d = pixel_rays(cam)
    n_px = len(d)
    with np.errstate(divide="ignore"):
        t_table = -o[2] / d[:, 2]
    t = np.where(t_table > 0, t_table, np.inf)
    ids = np.zeros(n_px, np.int32)
    normal = np.zeros((n_px, 3), np.float32)
    normal[:, 2] = -1.0
    albedo = np.zeros((n_px, 3), np.float32)
    spec = np.zeros(n_px, np.float32)
    shin = np.full(n_px, 10.0, np.float32)

    clear = np.zeros(n_px, np.float32) if any(s.opacity < 1 for s in scene.bin.all_surfaces()) else None
    surfaces: list[Surface] = scene.bin.all_surfaces() + scene.distractors
    for s in surfaces:
        idx = _pixels_covering(cam, s.polygon.vertices)
        ts = intersect_polygon(o, d[idx], s.polygon)
        closer = ts < t[idx]
        if closer.any():
            sel = idx[closer]
            t[sel] = ts[closer]
            ids[sel] = BIN
            normal[sel] = facing(s.polygon.normal, d[sel])
            albedo[sel] = s.color
            spec[sel] = s.specular
            shin[sel] = s.shininess
            if clear is not None:
                clear[sel] = 1.0 - s.opacity
    for solid in scene.clutter:
        idx = _pixels_covering(cam, _cylinder_hull(solid.shape))
        if solid.hole_mm > 0:
            ts, ns = intersect_tube(o, d[idx], solid.shape, solid.hole_mm)
        else:
            ts, ns, _ = intersect_elliptic_cylinder(o, d[idx], solid.shape)
        closer = ts < t[idx]
        sel = idx[closer]
        t[sel], ids[sel], normal[sel] = ts[closer], BIN, ns[closer]
        albedo[sel], spec[sel], shin[sel] = solid.color, solid.specular, 20.0
        if clear is not None:
            clear[sel] = 0.0

    silhouettes = []
    pen_local = {}
    for i, pen in enumerate(scene.pens):
        idx = _pixels_covering(cam, pen.outline_points())
        tp, n_p, loc_p, part_p = intersect_pen(o, d[idx], pen)
        silhouettes.append(int(np.isfinite(tp).sum()))
        closer = tp < t[idx]
        sel = idx[closer]
        t[sel] = tp[closer]
        ids[sel] = PEN_ID0 + i
        normal[sel] = n_p[closer]
        colors = np.array([p.color for p in pen.all_parts()], np.float32)
        albedo[sel] = colors[part_p[closer]]
        spec[sel] = pen.specular
        shin[sel] = 25.0
        pen_local[i] = (sel, loc_p[closer], part_p[closer])
        if clear is not None:
            clear[sel] = 0.0

    p = o + d * t[:, None]
    table = ids == TABLE
    if clear is None:
        albedo[table] = table_image(scene).reshape(-1, 3)[table]
    else:  # a see-through bin shows the table behind it along the same ray
        behind = table_image(scene).reshape(-1, 3)
        albedo[table] = behind[table]
        albedo[:] = albedo * (1.0 - clear[:, None]) + behind * clear[:, None]
    spec[table] = 0.08
    for i, (sel, loc, part) in pen_local.items():
        _print_text(scene.pens[i], sel, loc, part, albedo)

    # soft shadow edges: an area light's penumbra, a couple of pixels wide
    lit = cv2.GaussianBlur(_shadow_mask(scene, p, ids).reshape(HEIGHT, WIDTH), (0, 0),
                           scene.light.penumbra_px).ravel()
    color, highlight = _shade(scene, p, d, normal, albedo, spec, shin, lit)
    shape = (HEIGHT, WIDTH)
    luma = albedo.mean(axis=1).reshape(shape)
    return Render(color.reshape(HEIGHT, WIDTH, 3), t.reshape(shape), ids.reshape(shape), luma,
                  highlight.reshape(shape), silhouettes, None if clear is None else clear.reshape(shape))


def _cylinder_hull(c: EllipticCylinder, n: int = 16) -> np.ndarray:
    """Points on the rims of a cylinder's end ellipses (their projected hull covers its image)."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ends = [np.stack([np.full(n, x), c.a * np.cos(ang), c.b * np.sin(ang)], axis=1) for x in (c.x0, c.x1)]
    return c.origin + np.concatenate(ends) @ c.R.T


def intersect_pen(o: np.ndarray, d: np.ndarray, pen: Pen) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First hit of rays from ``o`` along ``d`` on any section of a pen or part: (t, normal, local point, section)."""
    t = np.full(len(d), np.inf)
    n = np.zeros((len(d), 3))
    loc = np.zeros((len(d), 3))
    part = np.zeros(len(d), np.int32)
    for k, solids in enumerate(pen.solids()):
        for solid in solids:
            tk, nk, lk = solid.hit(o, d)
            better = tk < t
            t[better], n[better], loc[better], part[better] = tk[better], nk[better], lk[better], k
    return t, n, loc, part


def _print_text(pen: Pen, sel: np.ndarray, loc: np.ndarray, part: np.ndarray, albedo: np.ndarray) -> None:
    """The pen's printed text on the top of its body, on a label patch when it has one."""
    if pen.text is None:
        return
    body = 1
    x0, x1 = pen.text_span
    a = pen.parts[body].a
    u = (loc[:, 0] - x0) / (x1 - x0)
    v = loc[:, 1] / (0.55 * a) * 0.5 + 0.5
    on = (part == body) & (u >= 0) & (u < 1) & (v >= 0) & (v < 1) & (loc[:, 2] > 0)
    if not on.any():
        return
    if pen.label_color is not None:
        albedo[sel[on]] = pen.label_color
    tex = pen.text
    ink = tex[(v[on] * tex.shape[0]).astype(int), (u[on] * tex.shape[1]).astype(int)][:, None]
    idx = sel[on]
    albedo[idx] = albedo[idx] * (1 - ink) + np.asarray(pen.text_color, np.float32) * ink


def _shadow_mask(scene: Scene, p: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """1 where the light reaches the point, 0 in shadow."""
    lit = np.ones(len(p), np.float32)
    light = scene.light.position
    cam = scene.camera
    # table points: shadowed iff the ray to the light enters the bin, which is convex: a point-in-hull test
    shadow = _onto_plane_from(light, scene.bin.vertices(), np.zeros(3), np.array([0, 0, 1.0]))
    px, _ = cam.project(shadow)
    mask = np.zeros((HEIGHT, WIDTH), np.uint8)
    cv2.fillConvexPoly(mask, np.rint(cv2.convexHull(px.astype(np.float32)).reshape(-1, 2) * 16).astype(np.int32),
                       1, lineType=cv2.LINE_8, shift=4)
    lit[(mask.ravel() > 0) & (ids == TABLE)] = 0.0
    # bin, clutter and pen points: shadow rays against the walls and the pens
    rest = np.flatnonzero(ids != TABLE)
    if len(rest):
        blocked = np.zeros(len(rest), bool)
        for wall in scene.bin.walls:
            blocked |= _blocked(light, p[rest], lambda oo, dd, w=wall: intersect_polygon(oo, dd, w.polygon))
        lit[rest[blocked]] = 0.0
    # a pen's shadow falls inside the bin, between the pen and its projection onto the floor plane
    floor_n = scene.bin.frame[:, 2]
    for i, pen in enumerate(scene.pens):
        pts = pen.outline_points(8)
        on_floor = _onto_plane_from(light, pts, scene.bin.floor_origin, floor_n)
        idx = _pixels_covering(cam, np.concatenate([pts, on_floor]))
        idx = idx[(ids[idx] != PEN_ID0 + i) & (ids[idx] != TABLE) & (lit[idx] > 0)]
        if len(idx):
            hit = _blocked(light, p[idx], lambda oo, dd, pen=pen: intersect_pen(oo, dd, pen)[0])
            lit[idx[hit]] = 0.0
    return lit


def _onto_plane_from(light: np.ndarray, pts: np.ndarray, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Central projection of points (N, 3) from the light onto a plane (a point on it and its normal)."""
    s = ((point - light) @ normal) / ((pts - light) @ normal)
    return light + (pts - light) * s[:, None]


def _blocked(light: np.ndarray, points: np.ndarray, intersect: Callable[[np.ndarray, np.ndarray], np.ndarray]
             ) -> np.ndarray:
    """Whether something lies between the light and each point: rays cast from the light, hit before t = 1."""
    return intersect(light, points - light) < 1.0 - 1e-4


def _shade(scene: Scene, p: np.ndarray, d: np.ndarray, normal: np.ndarray, albedo: np.ndarray,
           spec: np.ndarray, shin: np.ndarray, lit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear colour and the specular highlight's strength per pixel."""
    light = scene.light
    to_l = (light.position - p).astype(np.float32)
    dist = np.sqrt(np.einsum("ij,ij->i", to_l, to_l))
    lv = to_l / dist[:, None]
    view = -d.astype(np.float32)
    view /= np.sqrt(np.einsum("ij,ij->i", view, view))[:, None]
    n = normal
    ndl = np.clip(np.einsum("ij,ij->i", n, lv), 0, None)
    half = lv + view
    half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
    ndh = np.clip(np.einsum("ij,ij->i", n, half), 0, None)
    direct = np.float32(light.intensity * 1600.0**2) / (dist * dist) * lit
    if light.spot_axis is not None:  # a spot light: full inside the cone, fading over its outer 20 %
        cos_in = 1.0 - 0.8 * (1.0 - light.spot_cos)
        cos_to = -(lv @ light.spot_axis.astype(np.float32))
        direct *= np.clip((cos_to - light.spot_cos) / (cos_in - light.spot_cos), 0.0, 1.0)
    highlight = spec * direct * ndh ** shin
    color = albedo * (np.float32(light.ambient) + direct * ndl)[:, None] + highlight[:, None]
    return color, highlight
