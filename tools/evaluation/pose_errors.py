"""Pose errors of matched detections: the ``pose`` block of the `binpick eval` JSON (FORMATS.md §3).

Position error is the Euclidean distance between predicted and true ``position_mm`` (the paper's Eq. 13);
orientation error is ``min(|a−b| mod 180, 180 − |a−b| mod 180)`` (a 180° flip is no error, a 90°
length/width swap is 90°); ``swapped_90`` counts orientation errors above 45°. Tilt error is |predicted − true
tilt| over the pairs whose truth has a tilt, the predicted tilt's sign flipped where its yaw points opposite the
truth's (a yaw is an axis: the same part's tilt reads the other way round from its other end), in total and over
the leaning parts alone (|true tilt| ≥ ``LEANING_DEG``, an optional field). Percentiles use NumPy's
default linear interpolation. With no matched pair every statistic is ``null`` (None) and ``matched`` 0: the JSON
keeps its shape, and a statistic over nothing never reads as a perfect 0 (FORMATS.md §3).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from daemon.geometry.rbox import axis_angle_deg

SWAP_DEG = 45.0
"""Orientation errors above this count as a length/width swap (``swapped_90``)."""
LEANING_DEG = 5.0
"""Parts whose true tilt is at least this (either way) are leaning: ``tilt_error_deg_leaning`` is over them."""


def orientation_error_deg(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Angle between two head/tail-free axes in degrees, in [0, 90] (FORMATS.md §1)."""
    return axis_angle_deg(a, b)


def tilt_error_deg(pred_tilt_deg: ArrayLike, pred_yaw_deg: ArrayLike, true_tilt_deg: ArrayLike,
                   true_yaw_deg: ArrayLike) -> np.ndarray:
    """|predicted − true tilt| in degrees, both along the truth's yaw direction: a prediction whose yaw points
    more than 90° away from the truth's rises the other way along it (FORMATS.md §3)."""
    pred_tilt, true_tilt = (np.asarray(v, dtype=np.float64) for v in (pred_tilt_deg, true_tilt_deg))
    turn = np.deg2rad(np.asarray(pred_yaw_deg, dtype=np.float64) - np.asarray(true_yaw_deg, dtype=np.float64))
    return np.abs(np.where(np.cos(turn) < 0, -pred_tilt, pred_tilt) - true_tilt)


def summary_stats(values: np.ndarray, names: tuple[str, ...]) -> dict[str, float | None]:
    """Named summary statistics of ``values`` as plain floats, all None (JSON ``null``) when there are none."""
    if values.size == 0:
        return dict.fromkeys(names)
    compute = {"mean": np.mean, "median": np.median, "p95": lambda v: np.percentile(v, 95), "max": np.max}
    return {name: float(compute[name](values)) for name in names}


def _tilt_stats(errors: np.ndarray) -> dict[str, Any]:
    return {**summary_stats(errors, ("mean", "p95", "max")), "matched": len(errors)}


def pose_block(pred_position_mm: ArrayLike, pred_yaw_deg: ArrayLike, true_position_mm: ArrayLike,
               true_yaw_deg: ArrayLike, pred_tilt_deg: ArrayLike | None = None,
               true_tilt_deg: ArrayLike | None = None) -> dict[str, Any]:
    """The FORMATS.md §3 ``pose`` dict for K matched pairs (positions (K, 3) [x, y, h] mm, yaws (K,) degrees).

    With tilts (K,) (the truth's NaN where it has none) it carries ``tilt_error_deg`` and the optional
    ``tilt_error_deg_leaning``; without them neither, as for ground truth that carries no tilt."""
    pred = np.asarray(pred_position_mm, dtype=np.float64).reshape(-1, 3)
    true = np.asarray(true_position_mm, dtype=np.float64).reshape(-1, 3)
    pred_yaw = np.asarray(pred_yaw_deg, dtype=np.float64).reshape(-1)
    true_yaw = np.asarray(true_yaw_deg, dtype=np.float64).reshape(-1)
    if not len(pred) == len(true) == len(pred_yaw) == len(true_yaw):
        raise ValueError(f"pose pairs differ in length: {len(pred)}, {len(true)}, {len(pred_yaw)}, {len(true_yaw)}")
    diff = pred - true
    axis = (dict(zip("xyh", (float(v) for v in np.abs(diff).mean(axis=0)), strict=True)) if len(diff)
            else dict.fromkeys("xyh"))
    orientation = orientation_error_deg(pred_yaw, true_yaw)
    block: dict[str, Any] = {
        "matched": len(pred),
        "position_error_mm": summary_stats(np.linalg.norm(diff, axis=1), ("mean", "median", "p95", "max")),
        "axis_abs_error_mm": axis,
        "orientation_error_deg": summary_stats(orientation, ("mean", "p95", "max")),
        "swapped_90": int(np.count_nonzero(orientation > SWAP_DEG)),
    }
    if pred_tilt_deg is None or true_tilt_deg is None:
        return block
    pred_tilt = np.asarray(pred_tilt_deg, dtype=np.float64).reshape(-1)
    true_tilt = np.asarray(true_tilt_deg, dtype=np.float64).reshape(-1)
    if not len(pred_tilt) == len(true_tilt) == len(pred):
        raise ValueError(f"tilt pairs differ in length: {len(pred_tilt)}, {len(true_tilt)}, expected {len(pred)}")
    has = np.isfinite(true_tilt)
    errors = tilt_error_deg(pred_tilt[has], pred_yaw[has], true_tilt[has], true_yaw[has])
    block["tilt_error_deg"] = _tilt_stats(errors)
    block["tilt_error_deg_leaning"] = _tilt_stats(errors[np.abs(true_tilt[has]) >= LEANING_DEG])
    return block
