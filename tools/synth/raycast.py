"""Exact ray–surface intersections, vectorised over rays: convex planar polygons, capped elliptic cylinders, convex
prisms and balls.

Every function takes one ray origin ``o`` (3,) and directions ``d`` (N, 3) and returns the ray parameter ``t``
(N,) of the first hit, ``inf`` where the ray misses, with the surface normal (N, 3) facing the ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_EPS = 1e-9


class Polygon:
    """A planar convex polygon with vertices (M, 3) in order; seen from both sides."""

    def __init__(self, vertices: np.ndarray) -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64)
        v = self.vertices
        n = np.cross(v[1] - v[0], v[2] - v[0])
        self.normal = n / np.linalg.norm(n)
        # in-plane basis and inward edge normals for a 2D point-in-polygon test
        self._e1 = (v[1] - v[0]) / np.linalg.norm(v[1] - v[0])
        self._e2 = np.cross(self.normal, self._e1)
        q = (v - v[0]) @ np.stack([self._e1, self._e2], axis=1)
        edges = np.roll(q, -1, axis=0) - q
        inward = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        if np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1]) < 0:
            inward = -inward
        # edge tests straight from 3D points: (p − v0)·(basis · inward) ≥ offset
        self._edge_tests = np.stack([self._e1, self._e2], axis=1) @ inward.T
        self._offset = np.einsum("ij,ij->i", inward, q) - 1e-9

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether points (N, 3) lying in the polygon's plane are inside it."""
        return np.all((points - self.vertices[0]) @ self._edge_tests >= self._offset, axis=1)


def intersect_polygon(o: np.ndarray, d: np.ndarray, poly: Polygon) -> np.ndarray:
    """Ray parameter of the hit with ``poly`` (inf where missed)."""
    denom = d @ poly.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((poly.vertices[0] - o) @ poly.normal) / denom
    t = np.where((np.abs(denom) > _EPS) & (t > _EPS), t, np.inf)
    idx = np.flatnonzero(np.isfinite(t))
    if len(idx):
        inside = poly.contains(o + d[idx] * t[idx, None])
        t[idx[~inside]] = np.inf
    return t


def facing(normal: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Normals (N, 3) or one normal (3,) flipped where needed so that they face against the rays ``d``."""
    normal = np.broadcast_to(normal, d.shape)
    sign = np.where(np.einsum("ij,ij->i", normal, d) > 0, -1.0, 1.0)
    return normal * sign[:, None]


@dataclass(frozen=True)
class EllipticCylinder:
    """A solid elliptic cylinder in a local frame: x in [x0, x1], (y/a)² + (z/b)² ≤ 1.

    ``R`` (3, 3) has the local axes as columns in world coordinates and ``origin`` is the local origin.
    """

    R: np.ndarray
    origin: np.ndarray
    x0: float
    x1: float
    a: float
    b: float

    def hit(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First entry into the solid: (t, world normal, local hit point)."""
        return intersect_elliptic_cylinder(o, d, self)


def intersect_elliptic_cylinder(o: np.ndarray, d: np.ndarray, c: EllipticCylinder
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First entry into the solid: (t, world normal, local hit point (N, 3))."""
    ol = (o - c.origin) @ c.R
    dl = d @ c.R
    oy, oz = ol[1] / c.a, ol[2] / c.b
    dy, dz = dl[:, 1] / c.a, dl[:, 2] / c.b
    A = dy * dy + dz * dz
    B = 2.0 * (oy * dy + oz * dz)
    C = oy * oy + oz * oz - 1.0
    disc = B * B - 4.0 * A * C
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-B - np.sqrt(disc)) / (2.0 * A)
        x_side = ol[0] + t_side * dl[:, 0]
    t_side = np.where((disc >= 0) & (A > _EPS) & (t_side > _EPS) & (x_side >= c.x0) & (x_side <= c.x1),
                      t_side, np.inf)
    t = t_side
    cap_normal = np.zeros(len(d))
    for x_end, sign in ((c.x0, -1.0), (c.x1, 1.0)):
        with np.errstate(invalid="ignore", divide="ignore"):
            te = (x_end - ol[0]) / dl[:, 0]
            ye = (ol[1] + te * dl[:, 1]) / c.a
            ze = (ol[2] + te * dl[:, 2]) / c.b
        # only the end disc the ray enters through: moving inward along x
        ok = (te > _EPS) & (ye * ye + ze * ze <= 1.0) & (sign * dl[:, 0] < 0)
        better = ok & (te < t)
        t = np.where(better, te, t)
        cap_normal = np.where(better, sign, cap_normal)
    local = ol + dl * np.where(np.isfinite(t), t, 0.0)[:, None]
    n_local = np.stack([cap_normal, np.where(cap_normal == 0, local[:, 1] / c.a**2, 0.0),
                        np.where(cap_normal == 0, local[:, 2] / c.b**2, 0.0)], axis=1)
    n_local /= np.maximum(np.linalg.norm(n_local, axis=1, keepdims=True), _EPS)
    return t, n_local @ c.R.T, local


def intersect_tube(o: np.ndarray, d: np.ndarray, c: EllipticCylinder, inner: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """First hit on a round tube (``c`` with a coaxial hole of radius ``inner``, e.g. a tape roll): (t, normal).

    A ray entering an end through the hole goes on to the hole's wall, seen from inside, or misses the tube.
    """
    t, n, local = intersect_elliptic_cylinder(o, d, c)
    in_hole = np.isfinite(t) & (local[:, 1] ** 2 + local[:, 2] ** 2 < inner * inner)
    if not in_hole.any():
        return t, n
    ol = (o - c.origin) @ c.R
    dl = d[in_hole] @ c.R
    A = dl[:, 1] ** 2 + dl[:, 2] ** 2
    B = 2.0 * (ol[1] * dl[:, 1] + ol[2] * dl[:, 2])
    C = ol[1] ** 2 + ol[2] ** 2 - inner * inner
    with np.errstate(invalid="ignore", divide="ignore"):
        far = (-B + np.sqrt(np.maximum(B * B - 4.0 * A * C, 0.0))) / (2.0 * A)
    x = ol[0] + far * dl[:, 0]
    wall = (A > _EPS) & (x >= c.x0) & (x <= c.x1) & (far > _EPS)
    hit = ol + dl * np.where(wall, far, 0.0)[:, None]
    inward = np.stack([np.zeros(len(hit)), -hit[:, 1], -hit[:, 2]], axis=1) / inner
    t[in_hole] = np.where(wall, far, np.inf)
    n[in_hole] = inward @ c.R.T
    return t, n



@dataclass(frozen=True)
class Prism:
    """A solid right prism in a local frame: x in [x0, x1], its section a convex polygon ``section`` (K, 2) in
    local (y, z), counter-clockwise. A box, a hexagonal bar, one leg of an L-profile."""

    R: np.ndarray
    origin: np.ndarray
    x0: float
    x1: float
    section: np.ndarray

    def hit(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First entry into the solid (t, world normal, local hit point): the slab method over its faces."""
        ol = (o - self.origin) @ self.R
        dl = d @ self.R
        q = np.asarray(self.section, float)
        edges = np.roll(q, -1, axis=0) - q
        out = np.stack([edges[:, 1], -edges[:, 0]], axis=1)  # outward edge normals of a CCW polygon
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        normals = np.vstack([[[-1.0, 0, 0], [1.0, 0, 0]], np.c_[np.zeros(len(q)), out]])
        offsets = np.r_[-self.x0, self.x1, np.einsum("ij,ij->i", out, q)]
        denom = dl @ normals.T  # (N, F)
        num = offsets - ol @ normals.T
        with np.errstate(divide="ignore", invalid="ignore"):
            tf = num / denom
        entering, exiting = denom < -_EPS, denom > _EPS
        parallel_out = (~entering & ~exiting & (num < 0)).any(axis=1)
        t_in = np.where(entering, tf, -np.inf)
        face = np.argmax(t_in, axis=1)
        t_enter = t_in[np.arange(len(d)), face]
        t_exit = np.where(exiting, tf, np.inf).min(axis=1)
        ok = ~parallel_out & (t_enter <= t_exit) & (t_enter > _EPS)
        t = np.where(ok, t_enter, np.inf)
        local = ol + dl * np.where(ok, t, 0.0)[:, None]
        return t, normals[face] @ self.R.T, local


@dataclass(frozen=True)
class Sphere:
    """A solid ball of radius ``r`` at local (x, 0, 0) of a frame (a capsule's rounded end)."""

    R: np.ndarray
    origin: np.ndarray
    x: float
    r: float

    def hit(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First entry into the ball: (t, world normal, local hit point)."""
        ol = (o - self.origin) @ self.R - np.array([self.x, 0.0, 0.0])
        dl = d @ self.R
        A = np.einsum("ij,ij->i", dl, dl)
        B = 2.0 * dl @ ol
        C = ol @ ol - self.r * self.r
        disc = B * B - 4.0 * A * C
        with np.errstate(invalid="ignore"):
            t = (-B - np.sqrt(disc)) / (2.0 * A)
        t = np.where((disc >= 0) & (t > _EPS), t, np.inf)
        rel = ol + dl * np.where(np.isfinite(t), t, 0.0)[:, None]
        return t, (rel / self.r) @ self.R.T, rel + np.array([self.x, 0.0, 0.0])
