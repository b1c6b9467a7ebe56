"""The second stage's geometry: crops aligned with their boxes, offsets that take a box to its part and back,
and the flips its training uses, which must move the offsets exactly with the pixels."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.detect.model_card import ReboxCard
from daemon.detect.rebox import box_crops, crop_transforms, decode, encode
from daemon.geometry.rbox import rbox_to_corners

CARD = ReboxCard(file="", sha256="")


def _random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.c_[rng.uniform(60, 240, (n, 2)), rng.uniform(60, 100, n), rng.uniform(14, 24, n),
                 rng.uniform(0, 180, n)]


def test_a_crop_is_centred_on_its_box_with_the_box_axis_along_x() -> None:
    box = np.array([[150.0, 120.0, 80.0, 18.0, 30.0]])
    m = crop_transforms(box, CARD)[0]
    centre = np.array([(CARD.crop_length_px - 1) / 2, (CARD.crop_width_px - 1) / 2, 1.0])
    np.testing.assert_allclose(m @ centre, box[0, :2])
    # half a box length further along the crop's x lies the middle of the box's far end
    ends = rbox_to_corners(box)[0]
    far_end = (ends[1] + ends[2]) / 2
    step = CARD.crop_length_px / CARD.span / 2  # crop px per half box length
    np.testing.assert_allclose(m @ (centre + np.array([step, 0.0, 0.0])), far_end, atol=1e-9)


def test_the_crop_shows_the_box_contents() -> None:
    roi = np.zeros((300, 300, 3), np.uint8)
    height = np.zeros((300, 300), np.float32)
    box = np.array([[150.0, 140.0, 80.0, 16.0, 120.0]])
    corners = np.round(rbox_to_corners(box)[0]).astype(np.int32)
    import cv2

    cv2.fillPoly(roi, [corners], (255, 255, 255))
    cv2.fillPoly(height, [corners], 20.0)
    x = box_crops(roi, height, box, CARD)[0]
    w, length = CARD.crop_width_px, CARD.crop_length_px
    inside = (slice(w // 2 - 2, w // 2 + 3), slice(length // 4 + 4, 3 * length // 4 - 4))
    assert x[:3][(slice(None), *inside)].min() > 200 and x[3][inside].min() == 20.0
    assert x[:3, :, :length // 4 - 4].max() < 50 and x[3, : w // 2 - 8].max() == 0.0  # past its ends, beside it


def test_encode_and_decode_are_inverse_and_keep_the_size() -> None:
    rng = np.random.default_rng(0)
    boxes, truth = _random_boxes(rng, 200), _random_boxes(rng, 200)
    truth[:, :2] = boxes[:, :2] + rng.normal(0, 10, (200, 2))
    truth[:, 4] = np.mod(boxes[:, 4] + rng.uniform(-60, 60, 200), 180.0)
    back = decode(boxes, encode(boxes, truth, CARD), CARD)
    np.testing.assert_allclose(back[:, :2], truth[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.mod(back[:, 4] - truth[:, 4] + 90, 180) - 90, 0.0, atol=1e-9)
    np.testing.assert_array_equal(back[:, 2:4], boxes[:, 2:4])  # the box keeps its size
    np.testing.assert_allclose(decode(boxes, np.zeros((200, 3)), CARD), boxes, atol=1e-9)


def _scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A random ROI with its height map, five boxes and a truth near each."""
    roi = rng.integers(0, 255, (300, 300, 3), dtype=np.uint8)
    height = rng.uniform(0, 60, (300, 300)).astype(np.float32)
    boxes, truth = _random_boxes(rng, 5), _random_boxes(rng, 5)
    truth[:, :2] = boxes[:, :2] + rng.normal(0, 8, (5, 2))
    return roi, height, boxes, truth


def test_a_box_turned_half_a_turn_gives_the_half_turned_crop_and_offsets() -> None:
    pytest.importorskip("torch", reason="the train extra (PyTorch) is not installed")
    from tools.train.rebox import _flip, training_targets

    roi, height, boxes, truth = _scene(np.random.default_rng(1))
    turned = boxes.copy()
    turned[:, 4] += 180.0  # the same box, its axis the other way round
    x, t = box_crops(roi, height, boxes, CARD), training_targets(boxes, truth, CARD)
    x2, t2 = box_crops(roi, height, turned, CARD), training_targets(turned, truth, CARD)
    for k in range(5):
        fx, ft = _flip(x[k], t[k], half_turn=True, mirror=False)
        np.testing.assert_allclose(ft, t2[k], atol=1e-9)
        assert np.abs(fx[:3] - x2[k, :3]).mean() < 3.0  # bilinear sampling at mirrored positions


def test_a_mirrored_image_gives_the_flipped_crop_and_offsets() -> None:
    pytest.importorskip("torch", reason="the train extra (PyTorch) is not installed")
    from tools.train.data import flip_horizontal
    from tools.train.rebox import _flip, training_targets

    roi, height, boxes, truth = _scene(np.random.default_rng(2))
    roi_m, boxes_m = flip_horizontal(roi, boxes)
    truth_m = flip_horizontal(roi, truth)[1]
    height_m = np.ascontiguousarray(height[:, ::-1])
    x, t = box_crops(roi, height, boxes, CARD), training_targets(boxes, truth, CARD)
    xm, tm = (box_crops(np.ascontiguousarray(roi_m), height_m, boxes_m, CARD),
              training_targets(boxes_m, truth_m, CARD))
    for k in range(5):
        # the mirrored box's angle, 180° − a, points its axis the mirrored way: the crop mirrors across it
        fx, ft = _flip(x[k], t[k], half_turn=False, mirror=True)
        np.testing.assert_allclose(ft, tm[k], atol=1e-9)
        assert np.abs(fx[:3] - xm[k, :3]).mean() < 3.0
