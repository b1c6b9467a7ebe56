"""The second stage: each detection re-boxed from a crop of the ROI aligned with it (colour and height).

The one-stage network places a box from a prior 4 or 8 px away; on a part partly under others it is often
10–20 px off along the part, whose visible end it did not weigh (docs/design.md). A small network sees
each box's own crop — two box lengths along its axis, resampled so the box's axis is the crop's x axis —
and regresses where the part in it lies relative to the box: along and across the axis (in box lengths) and
its angle (degrees). It also learns the part's length and width (finding both ends of a part is what places
it), but the box keeps its own size: learnt on generated depth, those came out 10–25 % short on the real
frame's D455 depth. Offsets are in crop terms, so the crop of a box turned
by half a turn or mirrored across its axis flips their signs (:func:`encode` / :func:`decode`).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from daemon.detect.model_card import ModelError, ReboxCard, verified_session
from daemon.geometry.rbox import normalize_rbox

MOVES = 3
"""The network's first outputs, the ones applied: along, across, angle (then log length, log width)."""


def box_axes(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each box's long-axis and short-axis unit vectors in pixels (N, 2), as in :func:`rbox_to_corners`."""
    a = np.deg2rad(boxes[:, 4])
    return np.stack([np.cos(a), -np.sin(a)], 1), np.stack([np.sin(a), np.cos(a)], 1)


def crop_transforms(boxes: np.ndarray, card: ReboxCard) -> np.ndarray:
    """Affine maps (N, 2, 3) from crop pixels to ROI pixels: crop x along each box's axis, centred on it."""
    b = np.asarray(boxes, np.float64).reshape(-1, 5)
    u, v = box_axes(b)
    s = (card.span * b[:, 2] / card.crop_length_px)[:, None]
    u, v = u * s, v * s
    t = b[:, :2] - u * (card.crop_length_px - 1) / 2 - v * (card.crop_width_px - 1) / 2
    return np.stack([np.stack([u[:, 0], v[:, 0], t[:, 0]], 1), np.stack([u[:, 1], v[:, 1], t[:, 1]], 1)], 1)


def box_crops(roi: np.ndarray, height: np.ndarray, boxes: np.ndarray, card: ReboxCard) -> np.ndarray:
    """The network input (N, 4, W, L) float32: BGR 0..255 (bilinear) and height mm (nearest, 0 outside)."""
    size = (card.crop_length_px, card.crop_width_px)
    colour = np.empty((len(boxes), card.crop_width_px, card.crop_length_px, 3), np.uint8)
    out = np.empty((len(boxes), 4, card.crop_width_px, card.crop_length_px), np.float32)
    h = np.ascontiguousarray(height, np.float32)
    for k, m in enumerate(crop_transforms(boxes, card)):
        cv2.warpAffine(roi, m, size, dst=colour[k], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                       borderMode=cv2.BORDER_REPLICATE)
        cv2.warpAffine(h, m, size, dst=out[k, 3], flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    out[:, :3] = colour.transpose(0, 3, 1, 2)  # one conversion for all boxes
    return out


def _wrap90(deg: np.ndarray) -> np.ndarray:
    return (deg + 90.0) % 180.0 - 90.0


def encode(boxes: np.ndarray, truth: np.ndarray, card: ReboxCard) -> np.ndarray:
    """The offsets (N, 3) that move and turn each box onto its truth, in the network's units (the first
    :data:`MOVES` of its outputs)."""
    u, v = box_axes(boxes)
    d = truth[:, :2] - boxes[:, :2]
    length = boxes[:, 2]
    t = np.c_[(d * u).sum(1) / length, (d * v).sum(1) / length, _wrap90(truth[:, 4] - boxes[:, 4])]
    return t / np.asarray(card.scales[:MOVES])


def decode(boxes: np.ndarray, offsets: np.ndarray, card: ReboxCard) -> np.ndarray:
    """The boxes (N, 5) moved and turned by the offsets (N, ≥ 3; the first 3 count): the inverse of
    :func:`encode`."""
    t = np.asarray(offsets, np.float64)[:, :MOVES] * np.asarray(card.scales[:MOVES])
    u, v = box_axes(boxes)
    out = np.array(boxes, np.float64)
    out[:, :2] += u * (t[:, 0] * out[:, 2])[:, None] + v * (t[:, 1] * out[:, 2])[:, None]
    out[:, 4] += t[:, 2]
    return normalize_rbox(out)


class Reboxer:
    """Runs a verified second-stage ONNX model on the crops of a frame's detections."""

    def __init__(self, card: ReboxCard, folder: Path, session_options: ort.SessionOptions) -> None:
        self.card = card
        self.path = folder / card.file
        if not self.path.is_file():
            raise ModelError(f"{self.path}: second-stage (rebox) model file missing")
        self.session = verified_session(self.path, card.sha256, session_options, "the card's rebox.sha256")
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        want = [4, card.crop_width_px, card.crop_length_px]
        if len(inputs) != 1 or list(inputs[0].shape)[1:] != want or list(outputs[0].shape)[1:] != [len(card.scales)]:
            raise ModelError(f"{self.path}: input {inputs[0].shape} / output {outputs[0].shape} are not "
                             f"[N, {', '.join(map(str, want))}] / [N, {len(card.scales)}] of its card")
        self._input = inputs[0].name

    def __call__(self, roi: np.ndarray, height: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Each box (N, 5, ROI px) where the network puts its part."""
        b = np.asarray(boxes, np.float64).reshape(-1, 5)
        if not len(b):
            return b.copy()
        offsets = self.session.run(None, {self._input: box_crops(roi, height, b, self.card)})[0]
        return decode(b, offsets, self.card)

