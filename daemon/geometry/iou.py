"""Exact overlap of rotated boxes ``[cx, cy, length, width, angle_deg]`` (FORMATS.md §1), vectorised NumPy.

The intersection of two rectangles is clipped exactly (Sutherland–Hodgman: the corners of ``a`` clipped by the
four half-planes of ``b`` in fixed-size vertex buffers of 4, 5, … 8 slots, as each clip adds at most one
vertex); not ``cv2.rotatedRectangleIntersection``, which is imprecise near identical and edge-sharing boxes.
Only threshold decisions on a handful of pairs (NMS) clip with ``cv2.intersectConvexConvex``. Each pair is
clipped in a frame centred on ``b``, so boxes far from the origin lose no precision, and pairs whose
circumscribed circles are disjoint are never clipped. Paired forms broadcast their arguments like NumPy
(``(..., 5)`` against ``(..., 5)``); ``*_matrix`` forms take ``(N, 5)`` and ``(M, 5)`` and return ``(N, M)``.

ArIoU (DRBox-v2): ``ArIoU(A, B) = IoU(Â, B) · w(θA − θB)`` where Â is A turned about its own centre to B's
angle, with ``w = |cos|`` for ``ariou180`` (a box and its 180° flip are the same object) and ``max(0, cos)``
for ``ariou360`` (directed angles in [0, 360)). Â and B share their axes, so IoU(Â, B) is an axis-aligned
overlap in B's frame: closed form, no clipping. It is asymmetric: A is the prior or the detection, B the
ground truth. The angles are taken as given, so boxes should follow the convention (``length >= width``): a box
written with its sides swapped and its angle turned by 90° is the same polygon but gets weight |cos 90°| = 0.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike

from daemon.geometry.rbox import _as_boxes, rbox_to_corners

_FEW_PAIRS = 64
"""Up to this many pairs, threshold decisions clip with OpenCV pair by pair (``_few_intersection_areas``)."""
_CHUNK_PAIRS = 8192  # pairs per vectorised batch: temporaries stay small enough for the CPU cache
# Signed distances within this fraction of the pair's size count as "on the line", so that coincident edges are
# classified consistently (no sliver vertices); the area error it allows is ~1e-12 · size².
_SNAP = 1e-12


def polygon_area(poly: ArrayLike) -> np.ndarray:
    """Signed shoelace area of polygons ``(..., K, 2)``, positive in the clockwise-on-screen corner order of rboxes."""
    p = np.asarray(poly, dtype=np.float64)
    p = p - p[..., :1, :]  # relative to the first vertex: no cancellation far from the origin
    x, y = p[..., 0], p[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)


def may_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """True where the circumscribed circles of ``a`` and ``b`` overlap (a cheap necessary test for any overlap)."""
    reach = 0.5 * (np.hypot(a[..., 2], a[..., 3]) + np.hypot(b[..., 2], b[..., 3]))
    return np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]) < reach


def _clip_half_plane(x: np.ndarray, y: np.ndarray, count: np.ndarray,
                     dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Sutherland–Hodgman step: the part of each polygon where ``dist >= 0``, in buffers one slot longer.

    ``x``, ``y`` are ``(P, K)`` vertex buffers holding ``count`` vertices, the unused slots filled with copies of
    vertex 0 so that the cyclic buffer closes every polygon; ``dist`` ``(P, K)`` is each vertex's (snapped) signed
    distance to the line. A vertex is kept when inside; a crossing point is added on every edge whose ends lie
    strictly on opposite sides, so vertices on the line are never duplicated and a convex polygon gains at most
    one vertex (K + 1 slots; should rounding ever produce more, the extra ones are dropped, never overflow).
    """
    n_pairs, n_slots = x.shape
    n_out = n_slots + 1
    nxt = np.arange(1, n_slots + 1) % n_slots  # each slot's successor (cheaper than np.roll on small arrays)
    dist_nxt = dist[:, nxt]
    per_edge = np.empty((n_pairs, n_slots, 2), dtype=bool)  # per edge: its start vertex, then its crossing point
    per_edge[..., 0] = (np.arange(n_slots) < count[:, None]) & (dist >= 0.0)
    per_edge[..., 1] = cross = dist * dist_nxt < 0.0
    t = dist / np.where(cross, dist - dist_nxt, 1.0)
    emit = per_edge.reshape(n_pairs, 2 * n_slots)
    rank = np.cumsum(emit, axis=1)
    slot = np.minimum(np.where(emit, rank - 1, n_out), n_out)  # slot n_out collects what is not emitted
    rows = np.arange(n_pairs)[:, None]
    count = np.minimum(rank[:, -1], n_out)
    unused = np.arange(n_out) >= count[:, None]
    candidates = np.empty((n_pairs, n_slots, 2))
    clipped = []
    for v in (x, y):
        candidates[..., 0] = v
        candidates[..., 1] = v + t * (v[:, nxt] - v)
        out = np.zeros((n_pairs, n_out + 1))
        out[rows, slot] = candidates.reshape(n_pairs, 2 * n_slots)
        clipped.append(np.where(unused, out[:, :1], out[:, :n_out]))
    return clipped[0], clipped[1], count


def _clip_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact area of ``a ∩ b`` for paired boxes ``(P, 5)``: the shared clipping kernel of every public form."""
    rel = a.copy()
    rel[:, :2] -= b[:, :2]  # b's centre is the origin of the clipping frame
    corners = rbox_to_corners(rel)
    x, y = corners[..., 0], corners[..., 1]
    count = np.full(len(a), 4)
    theta = np.deg2rad(b[:, 4])
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
    half_l, half_w = 0.5 * b[:, 2:3], 0.5 * b[:, 3:4]
    snap = _SNAP * (np.hypot(a[:, 2], a[:, 3]) + np.hypot(b[:, 2], b[:, 3]))[:, None]
    # b's long axis is (cos, -sin) on screen, its short axis (sin, cos): |u·p| <= l/2 and |v·p| <= w/2 inside b
    for sign, half, ux, uy in ((1.0, half_l, cos, -sin), (-1.0, half_l, cos, -sin),
                               (1.0, half_w, sin, cos), (-1.0, half_w, sin, cos)):
        dist = half - sign * (x * ux + y * uy)
        x, y, count = _clip_half_plane(x, y, count, np.where(np.abs(dist) <= snap, 0.0, dist))
    return polygon_area(np.stack([x, y], axis=-1))


def _few_intersection_areas(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection areas of a few paired boxes by OpenCV's convex clipper, one pair at a time.

    Vectorised clipping costs ~0.4 ms per call however few pairs it gets; ``cv2.intersectConvexConvex`` costs
    ~2 µs per pair. It works in float32, so each pair is clipped relative to b's centre (~1e-3 px² of rounding
    for 100 px boxes, an IoU error ~1e-6): only for decisions against a threshold, never for reported IoUs.
    """
    both = np.concatenate([a, b])  # one corner computation for both: a relative to b's centre, b at the origin
    both[:len(a), :2] -= b[:, :2]
    both[len(a):, :2] = 0.0
    corners = rbox_to_corners(both).astype(np.float32)
    return np.array([cv2.intersectConvexConvex(p, q)[0] for p, q in zip(corners[:len(a)], corners[len(a):],
                                                                        strict=True)], dtype=np.float64)


def _intersection_areas(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection areas of paired ``(P, 5)`` boxes, clipping only pairs whose circumscribed circles overlap."""
    out = np.zeros(len(a))
    near = np.flatnonzero(may_overlap(a, b))
    for start in range(0, len(near), _CHUNK_PAIRS):
        idx = near[start:start + _CHUNK_PAIRS]
        out[idx] = _clip_area(a[idx], b[idx])
    return np.clip(out, 0.0, np.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3]))


def _iou(inter: np.ndarray, area_a: np.ndarray, area_b: np.ndarray) -> np.ndarray:
    """IoU from the intersection and the two areas; 0 where the union is empty (zero-size boxes), never NaN."""
    union = area_a + area_b - inter
    return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def _paired_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of paired, flattened ``(P, 5)`` boxes."""
    return _iou(_intersection_areas(a, b), a[:, 2] * a[:, 3], b[:, 2] * b[:, 3])


def _matrix_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of all pairs of validated ``(N, 5)`` and ``(M, 5)`` boxes, in row blocks of about ``_CHUNK_PAIRS`` pairs."""
    n, m = len(a), len(b)
    inter = np.zeros((n, m))
    rows = max(1, _CHUNK_PAIRS // max(m, 1))
    for r0 in range(0, n, rows):
        block = a[r0:r0 + rows]
        pairs_a = np.repeat(block, m, axis=0)
        pairs_b = np.tile(b, (len(block), 1))
        inter[r0:r0 + rows] = _intersection_areas(pairs_a, pairs_b).reshape(len(block), m)
    return _iou(inter, (a[:, 2] * a[:, 3])[:, None], (b[:, 2] * b[:, 3])[None, :])


def _paired(a: ArrayLike, b: ArrayLike) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Both box stacks broadcast together and flattened to ``(P, 5)``, plus the leading shape to restore."""
    fa, fb = np.broadcast_arrays(_as_boxes(a), _as_boxes(b))
    return fa.reshape(-1, 5), fb.reshape(-1, 5), fa.shape[:-1]


def _matrix_boxes(boxes: ArrayLike) -> np.ndarray:
    """A ``(N, 5)`` box array for the all-pairs forms, rejecting other shapes."""
    b = _as_boxes(boxes)
    if b.ndim != 2:
        raise ValueError(f"box matrix forms take (N, 5) arrays, got {b.shape}")
    return b


def _cos_delta(angle_a: np.ndarray, angle_b: np.ndarray) -> np.ndarray:
    """Cosine of the angle difference in degrees, the ArIoU weight before folding."""
    return np.cos(np.deg2rad(angle_a - angle_b))


def _interval_overlap(distance: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Overlap length of two intervals of lengths ``a`` and ``b`` whose centres are ``distance`` apart."""
    return np.maximum(np.minimum((a + b) / 2.0 - distance, np.minimum(a, b)), 0.0)  # np.clip costs 3× more


def _turned_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection area of boxes ``a`` (``cx, cy, length, width``, any angle) laid along ``b``'s axis with ``b``.

    In b's frame (long axis ``u = (cos θ, −sin θ)``, short axis ``v = (sin θ, cos θ)`` in pixels) both
    rectangles are axis-aligned, so the intersection is the product of the interval overlaps along u and v.
    """
    t = np.deg2rad(b[..., 4])
    cos, sin = np.cos(t), np.sin(t)
    dx, dy = a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]
    return (_interval_overlap(np.abs(dx * cos - dy * sin), a[..., 2], b[..., 2])
            * _interval_overlap(np.abs(dx * sin + dy * cos), a[..., 3], b[..., 3]))


def turned_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes ``a`` laid along ``b``'s axis with ``b`` (closed form, see ``_turned_intersection``); broadcasts."""
    return _iou(_turned_intersection(a, b), a[..., 2] * a[..., 3], b[..., 2] * b[..., 3])


def _turn_loss_bound(length: np.ndarray, width: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Upper bound on area(A − Â) for a rectangle A turned about its centre by ``delta`` rad (0 ≤ δ ≤ π/2).

    A point of A lies outside Â iff it breaks one of Â's four half-planes; in A's frame the part of A beyond
    one long edge of Â has, at abscissa x, a height of at most max(0, w/2·(1 − 1/cos δ) − x·tan δ), and the
    opposite edge is its mirror image; likewise for the short edges with l and w swapped. Integrating those
    heights (closed form) and adding the four parts (a union bound) gives ≈ (l² + w²)·δ/4 for small δ — the true
    loss to first order — capped by the box's own area.
    """
    c = np.maximum(np.cos(delta), 1e-12)
    t = np.sin(delta) / c

    def beyond_edge(half_height: np.ndarray, half_span: np.ndarray) -> np.ndarray:
        # ∫ over x in [−half_span, half_span] of max(0, α − t·x), α = half_height·(1 − 1/cos δ) ≤ 0
        alpha = half_height * (1.0 - 1.0 / c)
        x_end = np.minimum(np.maximum(np.divide(alpha, t, out=np.full_like(alpha, -np.inf), where=t > 0), -half_span),
                           half_span)
        return alpha * (x_end + half_span) - 0.5 * t * (x_end ** 2 - half_span ** 2)

    bound = 2.0 * beyond_edge(0.5 * width, 0.5 * length) + 2.0 * beyond_edge(0.5 * length, 0.5 * width)
    return np.minimum(bound, length * width)


def iou_exceeds(a: ArrayLike, b: ArrayLike, threshold: float) -> np.ndarray:
    """``rbox_iou(a, b) > threshold`` for paired boxes (broadcast like NumPy), clipping only the undecided pairs."""
    fa, fb, shape = _paired(a, b)
    return iou_exceeds_each(fa, fb, (threshold,))[0].reshape(shape)


def iou_exceeds_each(a: np.ndarray, b: np.ndarray, thresholds: Sequence[float],
                     wanted: Sequence[np.ndarray | None] | None = None) -> list[np.ndarray]:
    """``rbox_iou(a, b) > t`` for each threshold, for paired ``(P, 5)`` boxes, with one clipping call at most.

    ``wanted[k]`` (bool per pair, None = all) restricts where threshold k's answer is needed; elsewhere it may
    be left undecided (False).

    A box A and its copy Â turned about its centre by δ (the angle difference to the other box, mod 180°) onto
    the other's axis have equal areas, so |∩(A, B) − ∩(Â, B)| ≤ area(A − Â) (``_turn_loss_bound``). The
    closed-form ∩(Â, B) ± that bound decides most pairs of near-duplicates (NMS, box voting) without clipping;
    crossing pairs are decided by the area of the parallelogram where their long strips cross. The pairs left
    undecided at any of the thresholds are clipped exactly, together.
    """
    area_a, area_b = a[:, 2] * a[:, 3], b[:, 2] * b[:, 3]
    delta = np.deg2rad(np.abs((a[:, 4] - b[:, 4] + 90.0) % 180.0 - 90.0))
    slack = _turn_loss_bound(a[:, 2], a[:, 3], delta) + 1e-9 * (area_a + area_b)
    turned, cap = _turned_intersection(a, b), np.minimum(area_a, area_b)
    # crossing boxes meet inside the parallelogram where their long strips cross: w_a·w_b / sin δ
    crossing = np.divide(a[:, 3] * b[:, 3], np.sin(delta), out=np.full_like(delta, np.inf), where=delta > 1e-6)
    low = _iou(np.minimum(np.maximum(turned - slack, 0.0), cap), area_a, area_b)
    high = _iou(np.minimum(np.maximum(np.minimum(turned + slack, crossing * (1 + 1e-9)), 0.0), cap), area_a, area_b)
    out = [low > t for t in thresholds]
    wanted = wanted or [None] * len(thresholds)
    open_ = [(high > t) & ~sure & (True if w is None else w) for t, sure, w in zip(thresholds, out, wanted,
                                                                                   strict=True)]
    undecided = np.flatnonzero(functools.reduce(np.logical_or, open_))
    if len(undecided):
        ua, ub = a[undecided], b[undecided]
        inter = _few_intersection_areas(ua, ub) if len(undecided) <= _FEW_PAIRS else _intersection_areas(ua, ub)
        exact = _iou(inter, area_a[undecided], area_b[undecided])
        for t, decided in zip(thresholds, out, strict=True):
            decided[undecided] = exact > t
    return out


def rbox_intersection_area(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Exact intersection area (px²) of paired rotated boxes, broadcast like NumPy: ``(N, 5), (N, 5) -> (N,)``."""
    fa, fb, shape = _paired(a, b)
    return _intersection_areas(fa, fb).reshape(shape)


def rbox_iou(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Polygon IoU of paired rotated boxes, broadcast like NumPy: ``(N, 5), (N, 5) -> (N,)``."""
    fa, fb, shape = _paired(a, b)
    return _paired_iou(fa, fb).reshape(shape)


def rbox_iou_matrix(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Polygon IoU of every pair, ``(N, 5), (M, 5) -> (N, M)``, in row blocks so thousands × thousands fit in memory."""
    return _matrix_iou(_matrix_boxes(a), _matrix_boxes(b))


def ariou180(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """DRBox-v2 ArIoU180 of paired boxes (a turned to b's angle, weighted by |cos Δθ|), broadcast like NumPy."""
    fa, fb, shape = _paired(a, b)
    return (turned_iou(fa, fb) * np.abs(_cos_delta(fa[:, 4], fb[:, 4]))).reshape(shape)


def ariou180_matrix(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """ArIoU180 of every pair, a (priors, detections) against b (ground truth): ``(N, 5), (M, 5) -> (N, M)``."""
    ma, mb = _matrix_boxes(a), _matrix_boxes(b)
    return turned_iou(ma[:, None], mb[None]) * np.abs(_cos_delta(ma[:, None, 4], mb[None, :, 4]))


def ariou360(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Head/tail ArIoU of paired boxes with directed angles in [0, 360): a turned to b, · max(0, cos Δθ)."""
    fa, fb, shape = _paired(a, b)
    return (turned_iou(fa, fb) * np.maximum(_cos_delta(fa[:, 4], fb[:, 4]), 0.0)).reshape(shape)


def ariou360_matrix(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Head/tail ArIoU of every pair with directed angles: ``(N, 5), (M, 5) -> (N, M)``."""
    ma, mb = _matrix_boxes(a), _matrix_boxes(b)
    return turned_iou(ma[:, None], mb[None]) * np.maximum(_cos_delta(ma[:, None, 4], mb[None, :, 4]), 0.0)
