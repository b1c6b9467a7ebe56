"""Rotated-box overlap (exact polygon IoU, ArIoU180/360) and rotated NMS, checked against shapely and hand values."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

import daemon.geometry.iou as iou_module
from daemon.geometry.iou import (
    ariou180,
    ariou180_matrix,
    ariou360,
    ariou360_matrix,
    iou_exceeds,
    polygon_area,
    rbox_intersection_area,
    rbox_iou,
    rbox_iou_matrix,
)
from daemon.geometry.nms import nms_with_voting, rotated_nms
from daemon.geometry.raster import fill_quad, mask_pixels, quad_window
from daemon.geometry.rbox import rbox_to_corners

PEN = (70.0, 18.0)  # a pen in the 300 px ROI, length × width
PLUS_IOU = PEN[1] ** 2 / (2 * PEN[0] * PEN[1] - PEN[1] ** 2)  # a box and its 90° turn about the centre


def shapely_inter(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Reference intersection areas of paired boxes (N, 5) by shapely (vectorised)."""
    pa, pb = shapely.polygons(rbox_to_corners(a)), shapely.polygons(rbox_to_corners(b))
    return shapely.area(shapely.intersection(pa, pb))


def shapely_iou(a: list[float], b: list[float]) -> float:
    """Reference IoU of two boxes by ``Polygon.intersection``."""
    pa, pb = Polygon(rbox_to_corners(a)), Polygon(rbox_to_corners(b))
    inter = pa.intersection(pb).area
    return inter / (pa.area + pb.area - inter)


def exact_intersection(a: list[float], b: list[float]) -> float:
    """Exact area of the intersection of the two boxes' float corner polygons, in rational arithmetic.

    An arbiter for the rare near-degenerate pairs where GEOS (shapely) is wrong, e.g. it returns 0 for some
    rotated boxes nested inside a box that shares one of their edges.
    """
    poly = [(Fraction(x), Fraction(y)) for x, y in rbox_to_corners(a)]
    clip = [(Fraction(x), Fraction(y)) for x, y in rbox_to_corners(b)]
    for (x0, y0), (x1, y1) in zip(clip, clip[1:] + clip[:1], strict=True):
        side = [(x1 - x0) * (y - y0) - (y1 - y0) * (x - x0) for x, y in poly]  # >= 0 inside (clockwise on screen)
        out = []
        for i, (p, d) in enumerate(zip(poly, side, strict=True)):
            q, e = poly[(i + 1) % len(poly)], side[(i + 1) % len(poly)]
            if d >= 0:
                out.append(p)
            if d * e < 0:
                t = d / (d - e)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        poly = out
        if not poly:
            return 0.0
    return float(sum(p[0] * q[1] - q[0] * p[1] for p, q in zip(poly, poly[1:] + poly[:1], strict=True)) / 2)


def random_boxes(rng: np.random.Generator, n: int, span: float, size: tuple[float, float]) -> np.ndarray:
    """n boxes with centres in [0, span)², lengths in ``size``, any aspect ratio and angle."""
    length = rng.uniform(*size, n)
    return np.column_stack([rng.uniform(0, span, (n, 2)), length, length * rng.uniform(0.02, 1.0, n),
                            rng.uniform(0, 180, n)])


def shifted(box: list[float], along: float, across: float) -> list[float]:
    """The box moved by ``along`` its long axis and ``across`` it (short axis), in pixels."""
    cx, cy, length, width, angle = box
    a = math.radians(angle)
    u, v = (math.cos(a), -math.sin(a)), (math.sin(a), math.cos(a))
    return [cx + along * u[0] + across * v[0], cy + along * u[1] + across * v[1], length, width, angle]


def assert_inter_matches(ours: np.ndarray, ref: np.ndarray, a: np.ndarray, b: np.ndarray, rtol: float) -> None:
    """Areas agree within ``rtol`` of the smaller box's area (scale-free, meaningful for empty overlaps too)."""
    scale = np.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3])
    assert np.all(np.isfinite(ours))
    worst = np.max(np.abs(ours - ref) / scale)
    assert worst <= rtol, f"worst relative error {worst:.3g}"


# --- polygon area ---------------------------------------------------------------------------------------------


def test_polygon_area_sign_and_shape() -> None:
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)  # clockwise on screen (y down)
    assert polygon_area(square) == pytest.approx(1.0)
    assert polygon_area(square[::-1]) == pytest.approx(-1.0)
    assert polygon_area([[0, 0], [4, 0], [0, 3]]) == pytest.approx(6.0)
    boxes = np.array([[[10, 20, 30, 5, 10], [0, 0, 7, 3, 123]]] * 3)
    areas = polygon_area(rbox_to_corners(boxes))
    assert areas.shape == (3, 2)
    np.testing.assert_allclose(areas, [[150, 21]] * 3, rtol=1e-12)


def test_polygon_area_far_from_origin_keeps_precision() -> None:
    corners = rbox_to_corners([1e7, -1e7, 0.1, 0.05, 33.0])
    assert polygon_area(corners) == pytest.approx(0.005, rel=1e-6)


# --- against shapely --------------------------------------------------------------------------------------------


def test_random_pairs_match_shapely() -> None:
    rng = np.random.default_rng(20240601)
    a = random_boxes(rng, 4000, 100.0, (1.0, 80.0))
    b = random_boxes(rng, 4000, 100.0, (1.0, 80.0))
    inter = rbox_intersection_area(a, b)
    ref = shapely_inter(a, b)
    assert (ref > 0).sum() > 1000  # the test really exercises overlaps
    assert_inter_matches(inter, ref, a, b, 1e-6)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - ref
    np.testing.assert_allclose(rbox_iou(a, b), ref / union, atol=1e-6)


def test_grid_aligned_pairs_match_shapely() -> None:
    """Integer centres and sizes, angles in steps of 15°: many collinear edges, shared edges and corners."""
    rng = np.random.default_rng(7)
    n = 3000
    a = np.column_stack([rng.integers(0, 30, (n, 2)), rng.integers(10, 30, n), rng.integers(1, 11, n),
                         15 * rng.integers(0, 12, n)]).astype(float)
    b = np.column_stack([rng.integers(0, 30, (n, 2)), rng.integers(10, 30, n), rng.integers(1, 11, n),
                         15 * rng.integers(0, 12, n)]).astype(float)
    assert_inter_matches(rbox_intersection_area(a, b), shapely_inter(a, b), a, b, 1e-6)


@st.composite
def box_pairs(draw: st.DrawFn) -> tuple[list[float], list[float]]:
    """A random box and either an independent one or a near-degenerate relative (shifted by side multiples, turned)."""
    length = draw(st.floats(0.05, 100.0))
    width = length * draw(st.floats(0.01, 1.0))
    angle = draw(st.one_of(st.floats(0.0, 180.0, exclude_max=True), st.sampled_from([0.0, 30.0, 45.0, 90.0])))
    a = [draw(st.floats(-50.0, 50.0)), draw(st.floats(-50.0, 50.0)), length, width, angle]
    if draw(st.booleans()):
        b_len = draw(st.floats(0.05, 100.0))
        b = [draw(st.floats(-50.0, 50.0)), draw(st.floats(-50.0, 50.0)), b_len, b_len * draw(st.floats(0.01, 1.0)),
             draw(st.floats(0.0, 180.0, exclude_max=True))]
        return a, b
    steps = st.sampled_from([-1.0, -0.5, 0.0, 0.5, 1.0])
    b = shifted(a, draw(steps) * length, draw(steps) * width)
    b[2] *= draw(st.sampled_from([1.0, 0.5, 2.0]))
    b[3] *= draw(st.sampled_from([1.0, 0.5, 2.0]))
    b[4] += draw(st.sampled_from([0.0, 90.0, 45.0, 1e-9]))
    return a, b


@settings(max_examples=300, deadline=None)
@given(box_pairs())
def test_hypothesis_pairs_match_shapely(pair: tuple[list[float], list[float]]) -> None:
    a, b = pair
    pa, pb = Polygon(rbox_to_corners(a)), Polygon(rbox_to_corners(b))
    tol = 1e-6 * min(pa.area, pb.area)
    ours, ref, exact = float(rbox_intersection_area(a, b)), pa.intersection(pb).area, exact_intersection(a, b)
    assert abs(ours - exact) <= tol
    assert abs(ours - ref) <= tol or abs(ref - exact) > tol  # agree with shapely, unless GEOS itself is wrong
    assert abs(ours - float(rbox_intersection_area(b, a))) <= tol


# --- hard cases -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("box", [
    [50, 40, 70, 18, 0], [50, 40, 70, 18, 37.3], [50, 40, 70, 18, 90], [50, 40, 70, 18, 179.999],
    [50, 40, 20, 20, 45], [1e4, 1e4, 70, 18, 33], [-1e4, 1e4, 0.1, 0.05, 12.5], [3.3, -7, 0.1, 0.1, 60],
])
def test_identical_boxes_iou_is_one(box: list[float]) -> None:
    assert abs(float(rbox_iou(box, box)) - 1.0) <= 1e-9
    assert float(rbox_intersection_area(box, box)) == pytest.approx(box[2] * box[3], rel=1e-9)
    assert abs(rbox_iou_matrix([box], [box])[0, 0] - 1.0) <= 1e-9


def test_nested_boxes() -> None:
    big = [100, 100, 80, 60, 0]
    inside = [[105, 98, 20, 10, 30], [100, 100, 20, 10, 0], [130, 100, 20, 10, 0]]  # the last touches big's edge
    for small in inside:
        assert float(rbox_intersection_area(big, small)) == pytest.approx(200.0, rel=1e-12)
        assert float(rbox_iou(small, big)) == pytest.approx(200.0 / 4800.0, rel=1e-12)
    turned = [100, 100, 40, 30, 117]  # big rotated box with a smaller one inside, same centre
    assert float(rbox_iou(turned, [101, 99, 10, 4, 200])) == pytest.approx(40.0 / 1200.0, rel=1e-12)


def test_nested_box_sharing_an_edge_where_geos_fails() -> None:
    """Found by a stress run: ``inner ∩ outer`` is 0 in GEOS (shapely 2.2; ``outer ∩ inner`` is right), 7.5 exactly."""
    outer = [0.6813729732226957, -0.3134180456860508, 10.0, 3.0, 114.7014917149104]
    inner = [0.0, 0.0, 5.0, 1.5, 114.7014917149104]  # half size, one long edge on one of the outer box's
    assert exact_intersection(inner, outer) == pytest.approx(7.5, rel=1e-12)
    assert float(rbox_intersection_area(inner, outer)) == pytest.approx(7.5, rel=1e-12)
    assert float(rbox_intersection_area(outer, inner)) == pytest.approx(7.5, rel=1e-12)


@pytest.mark.parametrize("angle", [0.0, 23.0, 90.0, 135.0])
def test_parallel_offset_boxes(angle: float) -> None:
    a = [150, 150, *PEN, angle]
    along = shifted(a, 20.0, 0.0)  # overlap 50 × 18
    assert float(rbox_iou(a, along)) == pytest.approx(900.0 / (2 * 1260.0 - 900.0), rel=1e-12)
    across = shifted(a, 0.0, 5.0)  # overlap 70 × 13
    assert float(rbox_iou(a, across)) == pytest.approx(910.0 / (2 * 1260.0 - 910.0), rel=1e-12)


@pytest.mark.parametrize("angle", [0.0, 10.0, 45.0, 90.0, 170.0])
def test_perpendicular_crossing_plus(angle: float) -> None:
    a = [150, 150, *PEN, angle]
    b = [150, 150, *PEN, angle + 90.0]
    assert float(rbox_intersection_area(a, b)) == pytest.approx(PEN[1] ** 2, rel=1e-12)
    assert float(rbox_iou(a, b)) == pytest.approx(PLUS_IOU, rel=1e-12)
    off = shifted(b, 20.0, -7.0)  # an off-centre crossing
    assert float(rbox_iou(a, off)) == pytest.approx(shapely_iou(a, off), abs=1e-9)


@pytest.mark.parametrize("origin", [(0.0, 0.0), (1e4, -1e4)])
@pytest.mark.parametrize("angle", [0.0, 30.0, 45.0, 90.0, 161.7])
def test_shared_edges_and_touching_corners_iou_zero(angle: float, origin: tuple[float, float]) -> None:
    a = [origin[0], origin[1], 20.0, 10.0, angle]
    neighbours = [shifted(a, 0.0, 10.0), shifted(a, 20.0, 0.0), shifted(a, -20.0, 10.0), shifted(a, 20.0, -10.0)]
    iou = rbox_iou(a, neighbours)
    assert np.all(np.isfinite(iou))
    assert np.all(np.abs(iou) <= 1e-12)


@pytest.mark.parametrize("angle", [0.0, 30.0, 90.0])
def test_tiny_overlap_across_an_edge_has_the_right_tiny_area(angle: float) -> None:
    a = [50.0, 60.0, 20.0, 10.0, angle]
    assert float(rbox_intersection_area(a, shifted(a, 0.0, 10.0 - 1e-6))) == pytest.approx(20e-6, rel=1e-6)
    assert float(rbox_intersection_area(a, shifted(a, 20.0 - 1e-6, 10.0 - 1e-6))) == pytest.approx(1e-12, rel=1e-6)
    assert float(rbox_intersection_area(a, shifted(a, 0.0, 10.0 + 1e-6))) == 0.0


def test_tiny_boxes_match_shapely() -> None:
    rng = np.random.default_rng(3)
    a = random_boxes(rng, 2000, 0.1, (0.02, 0.1))
    b = random_boxes(rng, 2000, 0.1, (0.02, 0.1))
    inter = rbox_intersection_area(a, b)
    assert (inter > 0).sum() > 500
    assert_inter_matches(inter, shapely_inter(a, b), a, b, 1e-6)
    tiny = [40.0, 40.0, 0.1, 0.1, 30.0]
    assert float(rbox_iou(tiny, [40.0, 40.0, 70.0, 18.0, 30.0])) == pytest.approx(0.01 / 1260.0, rel=1e-9)


@pytest.mark.parametrize("offset", [(1e4, 1e4), (-1e4, 1e4)])
def test_far_from_origin_is_translation_invariant(offset: tuple[float, float]) -> None:
    rng = np.random.default_rng(11)
    a = random_boxes(rng, 1000, 20.0, (0.1, 40.0))
    b = random_boxes(rng, 1000, 20.0, (0.1, 40.0))
    near = rbox_intersection_area(a, b)
    fa, fb = a.copy(), b.copy()
    fa[:, :2] += offset
    fb[:, :2] += offset
    assert_inter_matches(rbox_intersection_area(fa, fb), near, a, b, 1e-9)


def test_zero_width_boxes_give_zero_not_nan() -> None:
    line = [0.0, 0.0, 10.0, 0.0, 30.0]
    point = [0.0, 0.0, 0.0, 0.0, 0.0]
    others = [line, point, [0.0, 0.0, 10.0, 5.0, 30.0], [0.0, 0.0, 10.0, 5.0, 120.0], [2.0, 1.0, 10.0, 0.0, 100.0]]
    for box in (line, point):
        iou = rbox_iou(box, others)
        assert np.all(iou == 0.0)
        assert np.all(ariou180(box, others) == 0.0)
    matrix = rbox_iou_matrix(others, others)
    assert np.all(np.isfinite(matrix))
    np.testing.assert_allclose(np.diag(matrix), [0, 0, 1, 1, 0], atol=1e-12)


# --- forms, shapes, symmetry ------------------------------------------------------------------------------------


def test_matrix_matches_paired_and_is_symmetric() -> None:
    rng = np.random.default_rng(5)
    a = random_boxes(rng, 60, 60.0, (5.0, 40.0))
    b = random_boxes(rng, 45, 60.0, (5.0, 40.0))
    m = rbox_iou_matrix(a, b)
    assert m.shape == (60, 45)
    ii, jj = np.meshgrid(np.arange(60), np.arange(45), indexing="ij")
    np.testing.assert_array_equal(m, rbox_iou(a[ii], b[jj]))
    np.testing.assert_allclose(rbox_iou_matrix(b, a), m.T, atol=1e-12)
    assert np.all((m >= 0) & (m <= 1))


def test_shapes_broadcasting_and_empty_inputs() -> None:
    box = [10, 10, 20, 5, 0]
    assert rbox_iou(box, box).shape == ()
    assert rbox_iou(box, [box] * 3).shape == (3,)
    assert rbox_intersection_area(np.zeros((2, 3, 5)), np.zeros((3, 5))).shape == (2, 3)
    assert rbox_iou(np.zeros((0, 5)), np.zeros((0, 5))).shape == (0,)
    assert rbox_iou_matrix(np.zeros((0, 5)), [box]).shape == (0, 1)
    assert rbox_iou_matrix([box], np.zeros((0, 5))).shape == (1, 0)
    assert ariou180_matrix(np.zeros((0, 5)), np.zeros((0, 5))).shape == (0, 0)
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        rbox_iou_matrix(box, [box])
    with pytest.raises(ValueError, match="shape"):
        rbox_iou([1, 2, 3, 4], box)


def test_far_apart_pairs_are_never_clipped(monkeypatch: pytest.MonkeyPatch) -> None:
    clipped: list[int] = []
    kernel = iou_module._clip_area

    def counting(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        clipped.append(len(a))
        return kernel(a, b)

    monkeypatch.setattr(iou_module, "_clip_area", counting)
    grid = np.array([[100.0 * i, 100.0 * j, *PEN, 10.0 * i] for i in range(10) for j in range(10)])
    m = rbox_iou_matrix(grid, grid)
    np.testing.assert_allclose(m, np.eye(100), atol=1e-9)
    assert sum(clipped) == 100  # only each box against itself


# --- ArIoU ------------------------------------------------------------------------------------------------------


def test_ariou_of_a_square_turned_90_is_zero_though_its_iou_is_one() -> None:
    square = [100.0, 100.0, 40.0, 40.0, 10.0]
    turned = [100.0, 100.0, 40.0, 40.0, 100.0]  # the same polygon
    assert float(rbox_iou(square, turned)) == pytest.approx(1.0, abs=1e-9)
    assert abs(float(ariou180(square, turned))) <= 1e-12
    assert abs(float(ariou360(square, turned))) <= 1e-12


def test_ariou_of_a_pen_turned_90_is_zero() -> None:
    pen, turned = [150.0, 150.0, *PEN, 20.0], [150.0, 150.0, *PEN, 110.0]
    assert float(rbox_iou(pen, turned)) == pytest.approx(PLUS_IOU, rel=1e-12)
    assert abs(float(ariou180(pen, turned))) <= 1e-12


def test_ariou_turns_the_first_box_to_the_second_ones_angle() -> None:
    """DRBox-v2: ArIoU(A, B) = IoU(A turned to θB, B) · w(Δθ); a square turned by 60° is then the same square."""
    square = [100.0, 100.0, 40.0, 40.0, 0.0]
    for turn, cos in ((60.0, 0.5), (120.0, -0.5)):
        other = [100.0, 100.0, 40.0, 40.0, turn]
        assert float(rbox_iou(square, other)) == pytest.approx(math.sqrt(3.0) - 1.0, rel=1e-12)
        assert float(ariou180(square, other)) == pytest.approx(abs(cos), rel=1e-12)
        assert float(ariou360(square, other)) == pytest.approx(max(cos, 0.0), abs=1e-12)


def test_ariou_matches_a_shapely_reference_and_is_asymmetric() -> None:
    rng = np.random.default_rng(11)
    a = random_boxes(rng, 300, 40.0, (5.0, 60.0))
    b = random_boxes(rng, 300, 40.0, (5.0, 60.0))
    turned = a.copy()
    turned[:, 4] = b[:, 4]
    expected = np.array([shapely_iou(t, g) for t, g in zip(turned, b, strict=True)])
    expected *= np.abs(np.cos(np.deg2rad(a[:, 4] - b[:, 4])))
    np.testing.assert_allclose(ariou180(a, b), expected, atol=1e-9)
    offset = [[0.0, 0.0, 80.0, 20.0, 0.0]], [[10.0, 10.0, 80.0, 20.0, 45.0]]
    assert float(ariou180_matrix(*offset)[0, 0]) != pytest.approx(float(ariou180_matrix(offset[1], offset[0])[0, 0]))


def test_ariou180_ignores_a_flip_ariou360_does_not() -> None:
    a, flipped = [80.0, 90.0, *PEN, 30.0], [80.0, 90.0, *PEN, 210.0]
    assert float(ariou180(a, flipped)) == pytest.approx(1.0, abs=1e-9)
    assert float(ariou360(a, flipped)) == 0.0
    near_flip = [80.0, 90.0, *PEN, 30.0 + 160.0]  # 160° apart: 20° apart as undirected boxes
    assert float(ariou180(a, near_flip)) == pytest.approx(math.cos(math.radians(20.0)), rel=1e-9)
    assert float(ariou360(a, near_flip)) == 0.0


def test_ariou_matrix_forms_match_paired() -> None:
    rng = np.random.default_rng(9)
    a = random_boxes(rng, 30, 40.0, (5.0, 40.0))
    b = random_boxes(rng, 20, 40.0, (5.0, 40.0))
    b[:, 4] *= 2.0  # directed angles in [0, 360)
    ii, jj = np.meshgrid(np.arange(30), np.arange(20), indexing="ij")
    np.testing.assert_allclose(ariou180_matrix(a, b), ariou180(a[ii], b[jj]), atol=1e-12)
    np.testing.assert_allclose(ariou360_matrix(a, b), ariou360(a[ii], b[jj]), atol=1e-12)


# --- decisions without clipping: iou_exceeds ---------------------------------------------------------------------


def test_turn_loss_bound_covers_the_true_loss_and_is_tight_for_small_turns() -> None:
    rng = np.random.default_rng(5)
    sides = np.sort(rng.uniform(1, 100, (2000, 2)), axis=1)[:, ::-1]
    delta = np.where(rng.random(2000) < 0.3, rng.uniform(0, 90, 2000), rng.uniform(0, 8, 2000))
    a = np.column_stack([np.zeros((2000, 2)), sides, np.zeros(2000)])
    turned = a.copy()
    turned[:, 4] = delta
    true_loss = a[:, 2] * a[:, 3] - shapely_inter(a, turned)
    bound = iou_module._turn_loss_bound(a[:, 2], a[:, 3], np.deg2rad(delta))
    assert np.all(bound >= true_loss - 1e-9)
    small = (delta < 8) & (true_loss > 1e-6)
    assert np.median(bound[small] / true_loss[small]) < 1.05


@pytest.mark.parametrize("threshold", [0.1, 0.3, 0.5, 0.6, 0.9])
def test_iou_exceeds_decides_exactly_like_the_polygon_iou(threshold: float) -> None:
    rng = np.random.default_rng(int(threshold * 10))
    n = 4000  # detector-like clusters: jittered duplicates, crossing pens, far pairs, degenerate sizes
    a = np.column_stack([rng.uniform(0, 300, (n, 2)), rng.uniform(40, 100, n), rng.uniform(8, 25, n),
                         rng.uniform(0, 180, n)])
    b = a + np.column_stack([rng.normal(0, 6, (n, 2)), rng.normal(0, 8, n), rng.normal(0, 3, n),
                             np.where(rng.random(n) < 0.7, rng.normal(0, 6, n), rng.uniform(0, 180, n))])
    b[:, 2:4] = np.abs(b[:, 2:4])
    b[::97, 2:4] = 0.0
    got = iou_exceeds(a, b, threshold)
    assert got.dtype == bool and got.shape == (n,)
    assert np.array_equal(got, rbox_iou(a, b) > threshold)
    assert np.array_equal(iou_exceeds(a[0], b, threshold), rbox_iou(a[0], b) > threshold)  # broadcasting


def test_iou_exceeds_in_small_batches_agrees_with_the_polygon_iou() -> None:
    """Few undecided pairs go to OpenCV's float32 clipper: the same decisions except within 1e-5 of the threshold."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(1, 40))
        a = np.column_stack([rng.uniform(0, 3000, (n, 2)), rng.uniform(40, 100, n), rng.uniform(8, 25, n),
                             rng.uniform(0, 180, n)])
        b = a + np.column_stack([rng.normal(0, 8, (n, 2)), np.zeros((n, 2)), rng.normal(0, 20, n)])
        iou = rbox_iou(a, b)
        got = iou_exceeds(a, b, 0.3)
        assert np.all((got == (iou > 0.3)) | (np.abs(iou - 0.3) < 1e-5))


def test_iou_exceeds_on_boxes_equal_up_to_a_half_turn() -> None:
    box = np.array([150.0, 150.0, *PEN, 10.0])
    turns = box + np.array([[0, 0, 0, 0, 0], [0, 0, 0, 0, 180], [0, 0, 0, 0, 90]])
    assert iou_exceeds(box, turns, 0.5).tolist() == [True, True, False]


# --- rotated NMS ------------------------------------------------------------------------------------------------


def reference_nms(boxes: np.ndarray, scores: np.ndarray, threshold: float, classes: np.ndarray,
                  sure_score: float = 0.0, unsure_iou: float | None = None) -> list[int]:
    """Greedy NMS by definition: a box is kept iff no kept box of its class with a higher rank overlaps it too much
    (more than ``unsure_iou`` for a box scoring at most ``sure_score``)."""
    iou = np.array([[shapely_iou(a, b) for b in boxes] for a in boxes])
    kept: list[int] = []
    for i in sorted(range(len(boxes)), key=lambda k: (-scores[k], k)):
        limit = unsure_iou if unsure_iou is not None and scores[i] <= sure_score else threshold
        if not any(classes[k] == classes[i] and iou[i, k] > limit for k in kept):
            kept.append(i)
    return kept


def test_nms_suppresses_overlapping_duplicates() -> None:
    boxes = np.array([[100, 100, *PEN, 30], [101, 100, *PEN, 31], [100, 99, *PEN, 29], [200, 200, *PEN, 30]])
    scores = np.array([0.7, 0.9, 0.8, 0.5])
    kept = rotated_nms(boxes, scores, 0.3)
    assert kept.dtype == np.int64
    assert kept.tolist() == [1, 3]


def test_nms_keeps_a_perpendicular_crossing_pair_of_pens() -> None:
    boxes = np.array([[150, 150, *PEN, 0], [150, 150, *PEN, 90]])
    scores = np.array([0.9, 0.8])
    assert PLUS_IOU < 0.3
    assert rotated_nms(boxes, scores, 0.3).tolist() == [0, 1]
    assert rotated_nms(boxes, scores, 0.1).tolist() == [0]


def test_nms_per_class() -> None:
    boxes = np.array([[100, 100, *PEN, 30]] * 3 + [[102, 100, *PEN, 30]])
    scores = np.array([0.5, 0.9, 0.7, 0.8])
    assert rotated_nms(boxes, scores, 0.5).tolist() == [1]
    assert rotated_nms(boxes, scores, 0.5, class_ids=[0, 1, 0, 1]).tolist() == [1, 2]
    assert rotated_nms(boxes, scores, 0.5, class_ids=np.array([3, 2, 1, 0])).tolist() == [1, 3, 2, 0]


def test_nms_max_output_and_ties() -> None:
    boxes = np.array([[50.0 * i, 50, 20, 10, 0] for i in range(5)] + [[0, 50, 20, 10, 0]])
    scores = np.array([0.5, 0.5, 0.9, 0.1, 0.5, 0.5])
    assert rotated_nms(boxes, scores, 0.5).tolist() == [2, 0, 1, 4, 3]  # equal scores: lower index first
    assert rotated_nms(boxes, scores, 0.5, max_output=2).tolist() == [2, 0]
    assert rotated_nms(boxes, scores, 0.5, max_output=0).tolist() == []


def test_nms_empty_input_and_bad_arguments() -> None:
    kept = rotated_nms(np.zeros((0, 5)), np.zeros(0), 0.5)
    assert kept.shape == (0,)
    assert kept.dtype == np.int64
    box = [[10, 10, 20, 5, 0]]
    with pytest.raises(ValueError, match="shape"):
        rotated_nms(box, [1.0, 2.0], 0.5)
    with pytest.raises(ValueError, match="shape"):
        rotated_nms(box, [1.0], 0.5, class_ids=[0, 1])
    with pytest.raises(ValueError, match="max_output"):
        rotated_nms(box, [1.0], 0.5, max_output=-1)


def test_nms_matches_the_greedy_definition_on_random_scenes() -> None:
    rng = np.random.default_rng(13)
    centres = rng.uniform(0, 300, (25, 2))
    n = 150  # clusters of jittered duplicates, as a detector head produces them
    pick = rng.integers(0, 25, n)
    boxes = np.column_stack([centres[pick] + rng.normal(0, 4, (n, 2)), rng.normal(70, 4, n), rng.normal(18, 2, n),
                             rng.normal(0, 15, n) + 7.0 * pick])
    scores = np.round(rng.uniform(0, 1, n), 2)  # with ties
    classes = rng.integers(0, 2, n)
    for threshold in (0.1, 0.3, 0.5):
        kept = rotated_nms(boxes, scores, threshold, class_ids=classes)
        assert kept.tolist() == reference_nms(boxes, scores, threshold, classes)
        assert np.all(np.diff(scores[kept]) <= 0)
        assert len(set(kept.tolist())) == len(kept)


def test_looser_nms_below_the_sure_score_keeps_a_weak_neighbour_and_leaves_the_sure_boxes() -> None:
    """A weak box beside a sure one (IoU 0.35) survives a 0.4 rule below 0.5, a sure one at the same overlap
    does not, and above 0.5 the result is plain NMS."""
    boxes = np.array([[100, 100, 70, 18, 0], [100, 108, 70, 18, 0], [100, 92, 70, 18, 0]], float)
    assert 0.3 < shapely_iou(boxes[0], boxes[1]) < 0.4
    scores = np.array([0.9, 0.3, 0.7])
    assert rotated_nms(boxes, scores, 0.3).tolist() == [0]
    assert rotated_nms(boxes, scores, 0.3, sure_score=0.5, unsure_iou=0.4).tolist() == [0, 1]
    keep, voted = nms_with_voting(boxes, scores, 0.3, 0.6, sure_score=0.5, unsure_iou=0.4)
    assert keep.tolist() == [0, 1]
    np.testing.assert_allclose(voted, boxes[[0, 1]])


def test_looser_nms_matches_the_definition_and_any_cut_above_the_sure_score_is_plain_nms() -> None:
    """On random clusters: the two-rule greedy NMS by definition (shapely IoU); the boxes it keeps above any score
    are what the same NMS keeps of the candidates above that score (a detector cut at a threshold gives the
    PR curve's point), and above the sure score exactly plain NMS's."""
    rng = np.random.default_rng(29)
    centres = rng.uniform(0, 300, (20, 2))
    n = 120
    pick = rng.integers(0, 20, n)
    boxes = np.column_stack([centres[pick] + rng.normal(0, 5, (n, 2)), rng.normal(70, 4, n), rng.normal(18, 2, n),
                             rng.normal(0, 15, n) + 9.0 * pick])
    scores = np.round(rng.uniform(0, 1, n), 2)
    classes = np.zeros(n, np.int64)
    kept = rotated_nms(boxes, scores, 0.3, sure_score=0.5, unsure_iou=0.45)
    assert kept.tolist() == reference_nms(boxes, scores, 0.3, classes, 0.5, 0.45)
    plain = rotated_nms(boxes, scores, 0.3)
    assert len(kept) > len(plain)
    assert kept[scores[kept] > 0.5].tolist() == plain[scores[plain] > 0.5].tolist()
    for cut in (0.2, 0.4, 0.6):
        above = np.flatnonzero(scores > cut)
        sub = above[rotated_nms(boxes[above], scores[above], 0.3, sure_score=0.5, unsure_iou=0.45)]
        assert sub.tolist() == kept[scores[kept] > cut].tolist()


# --- box voting -------------------------------------------------------------------------------------------------


def test_voting_averages_the_duplicates_by_score_and_leaves_neighbours_alone() -> None:
    boxes = np.array([[100, 100, 70, 18, 30], [102, 100, 74, 18, 32], [200, 200, 70, 18, 90],
                      [100, 118, 70, 18, 30]], float)  # the last one: a parallel neighbour, IoU 0 with the first
    scores = np.array([0.9, 0.3, 0.8, 0.7])
    keep, voted = nms_with_voting(boxes, scores, 0.3, 0.6)
    assert keep.tolist() == rotated_nms(boxes, scores, 0.3).tolist() == [0, 2, 3]
    np.testing.assert_allclose(voted[0], [100.5, 100, 71, 18, 30.5], atol=1e-3)  # circular mean of 30°, 32°
    np.testing.assert_allclose(voted[1:], boxes[2:])


def test_voting_averages_angles_across_the_wrap_and_respects_classes() -> None:
    boxes = np.array([[100, 100, 70, 18, 179], [100, 100, 70, 18, 1], [100, 100, 70, 18, 3]], float)
    keep, voted = nms_with_voting(boxes, [0.5, 0.5, 0.9], 0.3, 0.6, class_ids=[1, 1, 2])
    assert keep.tolist() == [2, 0]
    np.testing.assert_allclose(voted[0], boxes[2])
    assert voted[1, 4] == pytest.approx(0.0, abs=1e-9) or voted[1, 4] == pytest.approx(180.0, abs=1e-9)
    keep, voted = nms_with_voting(boxes, [0.5, 0.5, 0.9], 0.3, 0.6, max_output=0)
    assert keep.shape == (0,) and voted.shape == (0, 5)


def test_voting_includes_duplicates_an_earlier_box_suppressed() -> None:
    """A box voted on by every overlapping candidate, also those a higher box already suppressed."""
    boxes = np.array([[100, 100, 70, 18, 0], [100, 106, 70, 18, 0], [100, 112, 70, 18, 0]], float)
    scores = np.array([0.9, 0.5, 0.8])  # IoU(0, 2) = 0.2: both kept; 1 overlaps both by 0.5
    keep, voted = nms_with_voting(boxes, scores, 0.3, 0.45)
    assert keep.tolist() == [0, 2]
    np.testing.assert_allclose(voted[:, 1], [(0.9 * 100 + 0.5 * 106) / 1.4, (0.8 * 112 + 0.5 * 106) / 1.3])


def test_candidates_at_or_below_the_vote_floor_do_not_vote() -> None:
    """With ``sure_score`` at the operating threshold, a sure box is what a detector cut at that threshold
    would give: the 0.3 and 0.5 candidates stay out of the 0.9 box's mean. A box below the floor is voted on by
    all its duplicates."""
    boxes = np.array([[100, 100, 70, 18, 0], [102, 100, 70, 18, 0], [104, 100, 70, 18, 0], [106, 100, 70, 18, 0],
                      [200, 200, 70, 18, 0], [202, 200, 70, 18, 0]], float)
    scores = np.array([0.9, 0.3, 0.5, 0.7, 0.2, 0.1])
    keep, voted = nms_with_voting(boxes, scores, 0.3, 0.6, sure_score=0.5)
    _, above = nms_with_voting(boxes[[0, 3]], scores[[0, 3]], 0.3, 0.6)
    assert keep.tolist() == [0, 4]
    np.testing.assert_allclose(voted[0], above[0])
    np.testing.assert_allclose(voted[0, 0], (0.9 * 100 + 0.7 * 106) / 1.6)
    np.testing.assert_allclose(voted[1, 0], (0.2 * 200 + 0.1 * 202) / 0.3)


def test_quad_pixels_are_the_rasterised_quad_inside_the_image() -> None:
    """A 10 × 4 px quad at sub-pixel corners: its window, its 40 pixels in row order; off the image: nothing."""
    quad = np.array([[10.0, 20.0], [19.0, 20.0], [19.0, 23.0], [10.0, 23.0]])
    window = quad_window(quad, (480, 640))
    assert window == (10, 20, 20, 24)
    mask = np.zeros((window[3] - window[1], window[2] - window[0]), np.uint8)
    fill_quad(mask, quad, window[:2])
    xs, ys = mask_pixels(mask)
    assert len(xs) == 40 and list(ys) == sorted(ys)
    assert quad_window(quad + 1000.0, (480, 640)) is None
    assert len(mask_pixels(np.zeros((3, 3), np.uint8))[0]) == 0
