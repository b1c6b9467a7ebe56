"""Training augmentation: boxes (with their angles) and the height map move exactly with the pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from daemon.geometry.rbox import rbox_to_corners
from tools.train.data import RoiSample, augment, batches, flip_horizontal, rotate_quarter, to_tensor_layout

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
