"""DRBox-v2 priors (rotatable anchors): configuration, generation in network output order, ArIoU180 matching.

**Layout** (it must match the network's head outputs). Each stride level, in :attr:`PriorConfig.strides`
order, has an ``F × F`` feature map with ``F = ceil(image_size / stride)`` (300 px: 75 at stride 4, 38 at
stride 8); cell ``(y, x)`` is centred on ROI pixel ``((x + 0.5)·stride, (y + 0.5)·stride)``. Priors run level
by level, row-major over ``(y, x)``, then over the level's sizes, then over the angles ``0, step, …, 180 − step``::

    index = level_offset + ((y·F + x)·S + s)·A + k

so a head emitting ``S·A·C`` channels per cell in the order (size, angle, value), read as NHWC, reshapes to
``(F·F·S·A, C)`` and the levels concatenate. (The reference DrBox-v2 code loops angle before size; the
network is ours, and size before angle keeps all angles of one location adjacent, which matching exploits.)

**ArIoU180** (DRBox-v2, :func:`daemon.geometry.iou.ariou180_matrix`): ``IoU(prior turned to the GT's angle,
gt) · |cos(θ_prior − θ_gt)|``, in closed form. That IoU does not depend on the prior's own angle, so matching
computes it once per *location* (level, y, x, size) and multiplies by the per-angle cosine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from daemon.geometry.iou import ariou180_matrix, turned_iou
from daemon.geometry.rbox import normalize_rbox

NEGATIVE = -1
"""``matched_gt_index`` of a background prior."""
IGNORED = -2
"""``matched_gt_index`` of a prior that would be positive for an ignored (difficult) GT: neither class."""

Size = tuple[float, float]
"""A prior's ``(length, width)`` in ROI pixels, ``length >= width``."""

SHIPPED_SIZES: tuple[tuple[Size, ...], ...] = (((76.0, 18.0),), ((106.0, 25.0),))
"""The shipped model's priors: a pen-sized 76 × 18 px prior on stride 4 and a 1.4× larger 106 × 25 px one on
stride 8, for parts seen larger (board markers closer together than the paper's, a bigger part). Pens in the
300 px ROI are ~69–74 × 16–20 px on the real frame and 71–91 × 15–22 px (median 78 × 18) in the ``paper``
synthetic preset; centred, 76 × 18 reaches IoU >= 0.7 with the smallest and the largest of them. Each size
sits on the coarsest stride at which a label of its size still reaches ArIoU180 >= 0.6 in the worst grid
position at a 20° step (:func:`derive_sizes_from_labels`'s rule): stride 8 is too coarse for an 18 px wide
box (worst case 0.51)."""


@dataclass(frozen=True)
class PriorConfig:
    """Prior geometry of one detector: ROI side, stride levels, ``(length, width)`` sizes per level, angle step.

    ``sizes[i]`` lists the priors of ``strides[i]``, each ``(length, width)`` in ROI px: the paper's described
    90 × 15 box is ``((90, 15),)``, the authors' fork's two square priors are ``((15, 15), (90, 90))``. The
    defaults are the shipped model's (:data:`SHIPPED_SIZES`). Lists are accepted and stored as tuples.
    """

    image_size: int = 300
    strides: tuple[int, ...] = (4, 8)
    sizes: tuple[tuple[Size, ...], ...] = SHIPPED_SIZES
    angle_step_deg: float = 20.0

    def __post_init__(self) -> None:
        """Coerce to tuples of numbers and reject geometry that cannot make a prior grid."""
        object.__setattr__(self, "image_size", int(self.image_size))
        strides = tuple(int(s) for s in self.strides)
        sizes = tuple(tuple((float(length), float(width)) for length, width in level) for level in self.sizes)
        object.__setattr__(self, "strides", strides)
        object.__setattr__(self, "sizes", sizes)
        if self.image_size < 1:
            raise ValueError(f"image_size must be positive, got {self.image_size}")
        if not strides or len(set(strides)) != len(strides) or min(strides) < 1:
            raise ValueError(f"strides must be distinct positive integers, got {strides}")
        if len(sizes) != len(strides) or not all(sizes):
            raise ValueError(f"need a non-empty list of sizes for each of the {len(strides)} strides, got {sizes}")
        for length, width in (size for level in sizes for size in level):
            if not length >= width > 0:
                raise ValueError(f"prior size {length:g}x{width:g}: need length >= width > 0")
        turns = 180.0 / self.angle_step_deg if self.angle_step_deg > 0 else 0.0
        if turns < 1 or abs(turns - round(turns)) > 1e-9:
            raise ValueError(f"angle_step_deg must divide 180, got {self.angle_step_deg:g}")

    @classmethod
    def fork(cls, angle_step_deg: float = 20.0) -> PriorConfig:
        """The paper authors' fork (ekorudiawan/DRBox-V2): square 15 × 15 and 90 × 90 priors on strides 4 and 8."""
        squares = ((15.0, 15.0), (90.0, 90.0))
        return cls(image_size=300, strides=(4, 8), sizes=(squares, squares), angle_step_deg=angle_step_deg)

    @classmethod
    def shipped(cls, angle_step_deg: float = 20.0) -> PriorConfig:
        """The shipped model's priors (:data:`SHIPPED_SIZES`) at ``angle_step_deg``."""
        return cls(angle_step_deg=angle_step_deg)

    def feature_size(self, stride: int) -> int:
        """Side of the square feature map at ``stride``: ``ceil(image_size / stride)`` cells."""
        return math.ceil(self.image_size / stride)

    def angles(self) -> np.ndarray:
        """The prior angles in degrees, ``0, step, …, 180 − step``."""
        return np.arange(round(180.0 / self.angle_step_deg)) * self.angle_step_deg


def prior_count(cfg: PriorConfig) -> int:
    """Number of priors of ``cfg`` (the length of :func:`make_priors`), without building them."""
    n_angles = len(cfg.angles())
    return sum(cfg.feature_size(s) ** 2 * len(level) * n_angles for s, level in zip(cfg.strides, cfg.sizes,
                                                                                     strict=True))


def make_priors(cfg: PriorConfig) -> np.ndarray:
    """All priors ``(P, 5)`` as rboxes in ROI pixels, in the network's output order (module docstring); read-only."""
    angles = cfg.angles()
    levels = []
    for stride, level in zip(cfg.strides, cfg.sizes, strict=True):
        centres = (np.arange(cfg.feature_size(stride)) + 0.5) * stride
        f = len(centres)
        grid = np.empty((f, f, len(level), len(angles), 5))
        grid[..., 0] = centres[None, :, None, None]
        grid[..., 1] = centres[:, None, None, None]
        grid[..., 2:4] = np.asarray(level)[:, None, :]
        grid[..., 4] = angles
        levels.append(grid.reshape(-1, 5))
    priors = np.concatenate(levels)
    priors.flags.writeable = False  # shared by every match; read-only also lets matching check its layout once
    return priors


def match_priors(priors: np.ndarray, gt: ArrayLike, *, threshold: float = 0.5,
                 ignore: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """DRBox-v2 matching of priors to ground truth: ``(matched_gt_index (P,) int64, match_quality (P,))``.

    Rule (ArIoU180 throughout): first every GT takes its best prior, even below ``threshold`` — greedily by
    quality over all (prior, GT) pairs, each prior to one GT, as the reference ``MatchRBox`` does, so two GTs
    sharing a best prior leave the weaker one its best free prior; then every other prior whose best GT
    reaches ArIoU180 >= ``threshold`` is positive for that GT (ties to the lower GT index). A GT that
    overlaps no prior at all (outside the ROI) takes none.

    ``ignore`` (G,) bool marks difficult GTs: the priors that would be positive for them (including their own
    best prior, which never displaces a normal GT's) get :data:`IGNORED`, the rest :data:`NEGATIVE` (-1).
    ``match_quality`` is the ArIoU180 with the assigned GT for positive and ignored priors and the best
    ArIoU180 with any GT for negatives (0 without GTs).

    ``priors`` must be in :func:`make_priors` layout — groups of A consecutive priors sharing centre and size
    (length >= width), the same A angles in every group — which is checked (once for a read-only array such
    as make_priors returns, on every call otherwise); the priors need not lie on a grid.
    """
    locations, angles = _layout(priors)
    g = normalize_rbox(np.asarray(gt, dtype=np.float64).reshape(-1, 5))
    ignored = np.zeros(len(g), bool) if ignore is None else np.asarray(ignore, dtype=bool).reshape(-1)
    if ignored.shape != (len(g),):
        raise ValueError(f"ignore must have one flag per ground-truth box ({len(g)}), got {ignored.shape}")
    matched = np.full(len(priors), NEGATIVE, dtype=np.int64)
    quality = np.zeros(len(priors))
    if not len(g):
        return matched, quality
    iou = turned_iou(locations[None, :, :4], g[:, None])  # (G, L): independent of the prior's angle
    cos = np.abs(np.cos(np.deg2rad(angles[None, :] - g[:, 4:5])))  # (G, A)
    angle_index = np.arange(len(angles))
    for k in range(len(g)):  # each GT touches only the locations it overlaps
        rows = np.flatnonzero(iou[k])
        idx = (rows[:, None] * len(angles) + angle_index).ravel()
        q = (iou[k, rows, None] * cos[k]).ravel()
        better = q > quality[idx]
        quality[idx[better]] = q[better]
        matched[idx[better]] = k
    matched[quality < threshold] = NEGATIVE
    forced, forced_quality = _forced_priors(iou, cos, ignored)
    has = forced >= 0
    matched[forced[has]] = np.flatnonzero(has)
    quality[forced[has]] = forced_quality[has]
    if ignored.any():
        matched[np.isin(matched, np.flatnonzero(ignored))] = IGNORED
    return matched, quality


def derive_sizes_from_labels(boxes: ArrayLike, *, num_sizes: int = 2, strides: tuple[int, ...] = (4, 8),
                             angle_step_deg: float = 20.0, image_size: int = 300,
                             min_worst_ariou: float = 0.6) -> PriorConfig:
    """A :class:`PriorConfig` whose sizes are picked from training labels ``(N, 5)`` (ROI px).

    Sizes: k-means with ``num_sizes`` clusters on ``(log length, log width)`` — log space because matching
    is scale-relative (a 4 px error matters on an 18 px width, not on a 90 px length) — started from the
    log-area quantiles ``(j + 0.5) / k`` so it is deterministic; each size is its cluster's geometric mean,
    rounded to 0.1 px (duplicates merged). Strides: each size goes to the coarsest stride at which a label of
    exactly that size still reaches ArIoU180 >= ``min_worst_ariou`` with the nearest prior in the worst case
    (centre half a stride off in x and y, in any direction relative to the box; angle half a step off), else
    to the finest; the margin over the 0.5 matching threshold absorbs the size spread within a cluster.
    Strides that receive no size are left out.
    """
    b = normalize_rbox(np.asarray(boxes, dtype=np.float64).reshape(-1, 5))
    if num_sizes < 1 or len(b) < num_sizes:
        raise ValueError(f"need at least num_sizes = {num_sizes} >= 1 boxes, got {len(b)}")
    x = np.log(b[:, 2:4])
    by_area = np.argsort(x.sum(axis=1), kind="stable")
    centres = x[by_area[((np.arange(num_sizes) + 0.5) * len(x) / num_sizes).astype(int)]]
    for _ in range(100):
        assign = np.argmin(((x[:, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
        new = np.array([x[assign == j].mean(axis=0) if np.any(assign == j) else centres[j]
                        for j in range(num_sizes)])
        if np.allclose(new, centres, rtol=0.0, atol=1e-12):
            break
        centres = new
    sizes = sorted({(float(length), float(width)) for length, width in np.round(np.exp(centres), 1)},
                   key=lambda s: s[0] * s[1])
    per_stride: dict[int, list[Size]] = {}
    for size in sizes:
        fits = [s for s in strides if _worst_case_ariou(size, s, angle_step_deg) >= min_worst_ariou]
        per_stride.setdefault(max(fits) if fits else min(strides), []).append(size)
    used = sorted(per_stride)
    return PriorConfig(image_size=image_size, strides=tuple(used), sizes=tuple(tuple(per_stride[s]) for s in used),
                       angle_step_deg=angle_step_deg)


def _worst_case_ariou(size: Size, stride: int, angle_step_deg: float) -> float:
    """Worst ArIoU180 of a label of ``size`` with a prior of that size ``stride/√2`` off and half an angle step off."""
    length, width = size
    phi = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)  # direction of the centre offset in the label's frame
    r = stride / math.sqrt(2.0)
    priors = np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full_like(phi, length),
                              np.full_like(phi, width), np.full_like(phi, angle_step_deg / 2.0)])
    return float(ariou180_matrix(priors, [[0.0, 0.0, length, width, 0.0]]).min())


_checked_layout: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
"""The last read-only prior array :func:`_layout` accepted, with its locations and angles."""


def _layout(priors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(locations (L, 4), angles (A,))`` of priors in :func:`make_priors` layout; ValueError for any other.

    The check reads every prior (~1.5 ms for 127k, half the matching time), so the last read-only array that
    passed is remembered: it cannot have changed since.
    """
    global _checked_layout
    if _checked_layout is not None and _checked_layout[0] is priors:
        return _checked_layout[1], _checked_layout[2]
    p = np.asarray(priors, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 5 or not len(p):
        raise ValueError(f"priors must have shape (P, 5) with P > 0, got {p.shape}")
    repeats = np.flatnonzero(p[:, 4] == p[0, 4])
    n_angles = int(repeats[1]) if len(repeats) > 1 else len(p)
    grid = p.reshape(-1, n_angles, 5) if len(p) % n_angles == 0 else None
    if grid is None or not (np.array_equal(grid[:, 1:, :4], grid[:, :-1, :4])
                            and np.array_equal(grid[1:, :, 4], grid[:-1, :, 4])
                            and np.all(grid[:, 0, 2] >= grid[:, 0, 3])):
        raise ValueError("priors are not in make_priors layout (groups of consecutive priors sharing centre "
                         "and size, length >= width, the same angles in every group)")
    if p is priors and not p.flags.writeable:
        _checked_layout = (p, grid[:, 0, :4], grid[0, :, 4])
    return grid[:, 0, :4], grid[0, :, 4]


def _forced_priors(iou: np.ndarray, cos: np.ndarray, ignored: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each GT's own prior and its ArIoU180 ``((G,), (G,))``, -1 / 0 for a GT overlapping no prior.

    Greedy bipartite assignment by quality (normal GTs before ignored ones): the best (prior, GT) pair is
    fixed, its prior and GT leave, repeat. The best prior of GT ``k`` is its best location (``iou[k]``)
    at its best angle (``cos[k]``): the quality is their product. Only a GT whose best prior was just taken
    needs its full ``(L·A)`` quality row, to find its best free prior.
    """
    n_gt, n_angles = cos.shape
    loc, ang = iou.argmax(axis=1), cos.argmax(axis=1)
    best = loc * n_angles + ang
    best_quality = iou[np.arange(n_gt), loc] * cos[np.arange(n_gt), ang]
    forced = np.full(n_gt, -1, dtype=np.int64)
    forced_quality = np.zeros(n_gt)
    taken: list[int] = []
    remaining = [k for k in range(n_gt) if best_quality[k] > 0]
    while remaining:
        k = max(remaining, key=lambda j: (not ignored[j], best_quality[j]))
        remaining.remove(k)
        forced[k], forced_quality[k] = best[k], best_quality[k]
        taken.append(int(best[k]))
        for j in remaining:
            if best[j] == best[k]:
                q = np.outer(iou[j], cos[j]).ravel()
                q[taken] = -1.0
                best[j] = q.argmax()
                best_quality[j] = q[best[j]]
        remaining = [j for j in remaining if best_quality[j] > 0]
    return forced, forced_quality
