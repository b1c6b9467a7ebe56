"""Training augmentation: boxes (with their angles) and the height map move exactly with the pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from daemon.geometry.rbox import rbox_to_corners
from tools.train.data import (
    RoiSample,
    augment,
    batches,
    flip_horizontal,
    height_noise,
    rotate_quarter,
    to_tensor_layout,
    unit_noise,
)

S = 300
PEN = np.array([[110.0, 140.0, 80.0, 18.0, 27.0], [200.0, 90.0, 74.0, 17.0, 118.0]])


def _mask(boxes: np.ndarray) -> np.ndarray:
    m = np.zeros((S, S), np.uint8)
    for b in boxes:
        cv2.fillConvexPoly(m, np.rint(rbox_to_corners(b) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    return m.astype(bool)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _sample() -> RoiSample:
    inside = _mask(PEN)
    image = np.full((S, S, 3), 30, np.uint8)
    image[inside] = (230, 200, 180)
    height = np.where(inside, np.float32(40.0), np.float32(3.0))
    n = len(PEN)
    return RoiSample(image, PEN.copy(), np.ones(n, np.int64), np.zeros(n, bool), "test", np.ones(n), height)


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
@pytest.mark.parametrize("flip", [False, True])
def test_flips_and_quarter_turns_move_boxes_and_angles_with_the_pixels(turns: int, flip: bool) -> None:
    s = _sample()
    img, boxes = rotate_quarter(s.image, s.boxes, turns)
    if flip:
        img, boxes = flip_horizontal(img, boxes)
    assert _iou(img[..., 0] > 128, _mask(boxes)) > 0.97
    assert np.all((boxes[:, 4] >= 0) & (boxes[:, 4] < 180))


@pytest.mark.parametrize("seed", range(6))
def test_augment_keeps_colour_height_and_boxes_aligned(seed: int) -> None:
    s = _sample()
    img, height, boxes = augment(np.random.default_rng(seed), s)
    assert img.shape == (S, S, 3) and img.dtype == np.uint8 and height is not None and height.shape == (S, S)
    pen = _mask(boxes)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    _, bright = cv2.threshold(grey, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)  # after brightness, contrast
    assert _iou(bright.astype(bool), pen) > 0.9
    assert _iou(height > 20.0, pen) > 0.9  # smoothed and offset, but where the pixels went
    x = to_tensor_layout([img], [height])
    assert x.shape == (1, 4, S, S) and x.dtype == np.float32
    np.testing.assert_array_equal(x[0, 3], height)


def test_augment_without_a_height_map_gives_none() -> None:
    s = _sample()
    s.height = None
    img, height, _ = augment(np.random.default_rng(0), s)
    assert height is None and to_tensor_layout([img]).shape == (1, 3, S, S)


def test_noise_is_standard_normal_reproducible_and_new_for_each_image() -> None:
    a = unit_noise(np.random.default_rng(3), S, S, 3)
    assert a.shape == (S, S, 3) and a.dtype == np.float32
    assert abs(float(a.mean())) < 0.02 and abs(float(a.std()) - 1.0) < 0.02
    np.testing.assert_array_equal(a, unit_noise(np.random.default_rng(3), S, S, 3))  # a run can be repeated
    rng = np.random.default_rng(4)
    b, c = unit_noise(rng, S, S, 1), unit_noise(rng, S, S, 1)
    assert b.shape == (S, S) and abs(float(np.corrcoef(b.ravel(), c.ravel())[0, 1])) < 0.05


def test_height_noise_leaves_invalid_depth_invalid() -> None:
    height = np.full((S, S), 40.0, np.float32)
    height[100:150, 80:200] = 0.0  # no depth there (the stereo camera's shadow)
    for seed in range(5):
        out = height_noise(np.random.default_rng(seed), height)
        assert np.all(out[100:150, 80:200] == 0.0)
        assert np.all(out[:90] != 0.0) and abs(float(np.median(out[:90])) - 40.0) < 8.0


def test_hidden_objects_are_ignored_or_background_as_asked() -> None:
    from daemon.detect.encoding import VARIANCES
    from daemon.detect.priors import PriorConfig, make_priors, match_priors

    s = _sample()
    s.visible = np.array([1.0, 0.2])
    priors = make_priors(PriorConfig.shipped())
    own = [match_priors(priors, PEN[k:k + 1])[0] == 0 for k in range(2)]  # each box's priors on its own
    for below, hidden_label in ((0.0, -1), (0.3, 0)):
        _, labels, _ = next(batches([s], priors, VARIANCES, 1, np.random.default_rng(0), train=False,
                                    background_below=below))
        assert np.all(labels[0, own[0]] == 1)  # the visible pen stays positive
        assert np.all(labels[0, own[1]] == hidden_label)  # the 20 % visible one: ignored, or background
