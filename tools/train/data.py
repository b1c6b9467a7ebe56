"""Training data: ROI images with rotated boxes from recordings or ``.rbox`` sets, augmentation, prior targets.

Augmentations move the boxes exactly with the pixels (ROI pixel centres sit at integer coordinates, so a flip
maps x → S − 1 − x and turns a CCW-on-screen angle a into −a; a quarter turn counter-clockwise maps (x, y) →
(y, S − 1 − x) and adds 90°), plus photometric changes that leave the boxes alone, and for models with the height
channel, colour-blind variants that leave the height map alone too.
"""

from __future__ import annotations

import functools
import json
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from daemon.detect.encoding import encode
from daemon.detect.priors import match_priors
from daemon.geometry.rbox import normalize_rbox
from daemon.height_map import roi_height_map
from daemon.markers import MarkerDetector, locate_roi, warp_roi
from daemon.recording import Recording
from tools.labels.rbox_set import read_rbox_set
from tools.synth.presets import frame_families


@dataclass
class RoiSample:
    """One ROI image (BGR uint8, S×S) with its boxes, 1-based class ids, difficult flags and visible fractions."""

    image: np.ndarray
    boxes: np.ndarray
    classes: np.ndarray
    difficult: np.ndarray
    source: str
    visible: np.ndarray
    """Share of each object's silhouette in view (1 where the labels do not say, as in ``.rbox`` sets)."""
    height: np.ndarray | None = None
    """Height above the board (S, S) float32 mm (:func:`roi_height_map`), loaded for height-channel models."""
    real: bool = False
    """A recorded frame (no ``synthetic`` block in its JSON), not a generated one: what ``--repeat-real`` repeats."""


def load_recording(path: Path, size: int, class_names: list[str], with_height: bool = False) -> list[RoiSample]:
    """ROI samples of a recording's labelled frames, warped from the markers found in each frame (and their
    height maps, if asked for)."""
    rec = Recording(path)
    detector = MarkerDetector(rec.info.board)
    scale = np.array([size / rec.info.roi_size_px] * 4 + [1.0])
    out = []
    for i in tqdm(rec.indices, desc=f"load {path.name}", unit="frame", disable=None):
        frame = rec.read(i)
        if frame.objects is None:
            continue
        view = locate_roi(detector, frame.color, frame.K, rec.info.camera.dist, size)
        if view is None or (with_height and view.pose is None):
            continue
        real = rec.read_meta(i).get("synthetic") is None
        for o in frame.objects:
            if o.class_name not in class_names:
                class_names.append(o.class_name)
        boxes = np.array([o.rbox for o in frame.objects], dtype=np.float64).reshape(-1, 5) * scale
        out.append(RoiSample(warp_roi(frame.color, view.H, size), boxes,
                             np.array([class_names.index(o.class_name) + 1 for o in frame.objects], np.int64),
                             np.array([o.difficult for o in frame.objects], bool), f"{path}#{i}",
                             np.array([o.visible_fraction for o in frame.objects], np.float64),
                             roi_height_map(frame.depth, view.H, frame.K, view.pose, size) if with_height else None,
                             real))
    return out


def repeat_real(samples: list[RoiSample], times: int) -> list[RoiSample]:
    """The samples with each recorded (real) frame ``times`` times: a handful of real frames weighs as much in
    an epoch as ``times`` as many, beside hundreds of generated ones."""
    return [s for s in samples for _ in range(times if s.real else 1)]


def load_rbox_images(path: Path, size: int, class_names: list[str]) -> list[RoiSample]:
    """ROI samples of a ``.rbox`` image set (resized to ``size`` if needed); its class ids are mapped by name."""
    rs = read_rbox_set(path)
    names = rs.classes or ["pen"]
    out = []
    for item in tqdm(rs.images, desc=f"load {path.name}", unit="image", disable=None):
        img = cv2.imread(str(item.image), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{item.image}: not a readable image")
        boxes = item.boxes.astype(np.float64).copy()
        if img.shape[:2] != (size, size):
            sx, sy = size / img.shape[1], size / img.shape[0]
            img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
            boxes = _scale_boxes(boxes, sx, sy)
        ids = []
        for c in item.class_ids:
            name = names[int(c) - 1] if 1 <= int(c) <= len(names) else str(int(c))
            if name not in class_names:
                class_names.append(name)
            ids.append(class_names.index(name) + 1)
        out.append(RoiSample(img, boxes, np.array(ids, np.int64), np.zeros(len(boxes), bool), str(item.image),
                             np.ones(len(boxes))))
    return out


def training_families(paths: Sequence[Path | str]) -> dict[str, list[str]] | None:
    """Per axis, every generator family the frames of these recordings show (:func:`frame_families`), sorted;
    real recordings and ``.rbox`` sets add none. What a model never saw here is held out for it.

    ``None`` when a path is not here (a model exported away from its data): unknown, not "no family"."""
    if not all(Path(p).exists() for p in paths):
        return None
    seen: dict[str, set[str]] = {}
    for p in paths:
        for meta in sorted(Path(p).glob("frames/*.json")):
            synthetic = json.loads(meta.read_text()).get("synthetic")
            for axis, names in frame_families(synthetic or {}).items():
                seen.setdefault(axis, set()).update(names)
    return {axis: sorted(names) for axis, names in seen.items()}


def _scale_boxes(boxes: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Boxes under an anisotropic image scaling (exact for sx == sy; corner-fit otherwise)."""
    if np.isclose(sx, sy):
        out = boxes.copy()
        out[:, :4] *= sx
        return out
    a = np.deg2rad(boxes[:, 4])
    u = np.stack([np.cos(a) * sx, -np.sin(a) * sy], axis=1) * boxes[:, 2:3]
    v = np.stack([np.sin(a) * sx, np.cos(a) * sy], axis=1) * boxes[:, 3:4]
    out = np.c_[boxes[:, 0] * sx, boxes[:, 1] * sy, np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1),
                np.degrees(np.arctan2(-u[:, 1], u[:, 0]))]
    return normalize_rbox(out)


def load_datasets(paths: Sequence[Path], size: int, class_names: list[str] | None = None, *,
                  with_height: bool = False) -> tuple[list[RoiSample], list[str]]:
    """All samples of recordings and ``.rbox`` sets; class names in order of first appearance (or given).

    ``with_height`` loads each ROI's height map too; only recordings have depth.
    """
    names = list(class_names or [])
    samples: list[RoiSample] = []
    for p in paths:
        p = Path(p)
        if (p / "recording.json").is_file():
            samples += load_recording(p, size, names, with_height)
        elif with_height:
            raise ValueError(f"{p}: a .rbox image set has no depth; a model with the height channel trains on "
                             "recordings")
        else:
            samples += load_rbox_images(p, size, names)
    if not samples:
        raise ValueError(f"no labelled images in {', '.join(map(str, paths))}")
    return samples, names or ["pen"]


def flip_horizontal(image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror left-right: x → S − 1 − x, angle → −angle."""
    out = boxes.copy()
    out[:, 0] = image.shape[1] - 1 - boxes[:, 0]
    out[:, 4] = np.mod(-boxes[:, 4], 180.0)
    return image[:, ::-1], normalize_rbox(out)


def rotate_quarter(image: np.ndarray, boxes: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Turn ``k`` quarter turns counter-clockwise on screen: (x, y) → (y, S − 1 − x), angle + 90° each."""
    out = boxes.copy()
    for _ in range(k % 4):
        x, y = out[:, 0].copy(), out[:, 1].copy()
        out[:, 0], out[:, 1] = y, image.shape[1] - 1 - x
        out[:, 4] += 90.0
        image = np.rot90(image)
    return image, normalize_rbox(out)


def scale_shift(image: np.ndarray, boxes: np.ndarray, scale: float, shift: tuple[float, float]
                ) -> tuple[np.ndarray, np.ndarray]:
    """Zoom about the image centre and translate (edges replicated), boxes moved alike."""
    s = image.shape[0]
    c = (s - 1) / 2
    M = np.array([[scale, 0, (1 - scale) * c + shift[0]], [0, scale, (1 - scale) * c + shift[1]]])
    img = cv2.warpAffine(image, M, (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = boxes.copy()
    out[:, :2] = boxes[:, :2] * scale + M[:, 2]
    out[:, 2:4] *= scale
    return img, out


NOISE_BANK_PX = 640
"""Side of the fixed bank of Gaussian noise that each image's noise is cut from at a random place: drawing
fresh noise for every pixel took more time than the rest of the augmentation put together."""


@functools.cache
def _noise_bank() -> np.ndarray:
    """Standard-normal noise (NOISE_BANK_PX, 3·NOISE_BANK_PX) float32, the same in every run."""
    return np.random.default_rng(0).standard_normal((NOISE_BANK_PX, 3 * NOISE_BANK_PX), dtype=np.float32)


def unit_noise(rng: np.random.Generator, height: int, width: int, channels: int) -> np.ndarray:
    """Standard-normal noise (height, width[, channels]) cut from the bank at a random place (a view)."""
    bank = _noise_bank()
    y = int(rng.integers(bank.shape[0] - height + 1))
    x = int(rng.integers(bank.shape[1] // channels - width + 1))
    cut = bank[y:y + height, channels * x:channels * (x + width)]
    return cut if channels == 1 else cut.reshape(height, width, channels)


def photometric(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """Colour, brightness, contrast, hue, blur and noise changes, as between cameras, lights and cells."""
    white_balance = rng.uniform(0.85, 1.15, 3)
    contrast, brightness = rng.uniform(0.7, 1.3), rng.uniform(0.7, 1.3)
    mean = float(np.dot(white_balance, cv2.mean(image)[:3])) / 3.0
    # (v·wb − mean)·contrast + mean·brightness per channel, as one lookup table
    lut = np.arange(256.0)[:, None] * (white_balance * contrast) + mean * (brightness - contrast)
    img = cv2.LUT(np.ascontiguousarray(image), np.clip(np.rint(lut), 0, 255).astype(np.uint8).reshape(256, 1, 3))
    if rng.random() < 0.3:
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + rng.integers(-12, 13)) % 180).astype(np.uint8)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    if rng.random() < 0.3:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.2))
    sigma = rng.uniform(0, 6)
    return cv2.addWeighted(img, 1.0, unit_noise(rng, *img.shape), sigma, 0.0, dtype=cv2.CV_8U)


def height_noise(rng: np.random.Generator, height: np.ndarray) -> np.ndarray:
    """Depth changes between cameras and cells: spatial smoothing (a real D455 shows a pen as a 10–14 mm bump,
    sharper in generated depth), an offset of the board plane and noise; invalid pixels (0) stay invalid."""
    valid = height != 0
    h = np.ascontiguousarray(height, dtype=np.float32)
    if rng.random() < 0.7:
        h = cv2.GaussianBlur(h, (0, 0), rng.uniform(0.5, 2.5))
    offset, sigma = rng.normal(0.0, 2.0), rng.uniform(0.0, 1.5)
    h = cv2.addWeighted(h, 1.0, unit_noise(rng, *h.shape, 1), sigma, offset)
    h[~valid] = 0.0
    return h


def flat_grey(image: np.ndarray, level: int) -> np.ndarray:
    """Every pixel of every colour channel at ``level``: no colour and no contrast left at all."""
    return np.full_like(image, level)


def greyscale(image: np.ndarray) -> np.ndarray:
    """Each colour channel replaced by the image's own luminance: no hue left, brightness contrast kept."""
    return cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)


def invert(image: np.ndarray) -> np.ndarray:
    """The colour negative (v → 255 − v): bright parts on a dark bin become dark parts on a bright one."""
    return cv2.bitwise_not(image)


def crush_contrast(image: np.ndarray, factor: float) -> np.ndarray:
    """Each channel pulled toward its own mean, v → mean + (v − mean)·factor: a factor near 0 leaves the
    tint of the scene and nearly nil contrast, as a black pen in a black bin under dim light."""
    mean = np.array(cv2.mean(image)[:3])
    lut = mean + (np.arange(256.0)[:, None] - mean) * factor
    return cv2.LUT(np.ascontiguousarray(image), np.clip(np.rint(lut), 0, 255).astype(np.uint8).reshape(256, 1, 3))


def shuffle_channels(image: np.ndarray, order: Sequence[int]) -> np.ndarray:
    """The colour channels in another ``order`` (a permutation of 0, 1, 2): every part and bin changes colour."""
    return np.ascontiguousarray(image[..., list(order)])


CHANNEL_ORDERS = ((0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))
"""The channel permutations other than the identity."""

COLOUR_BLIND: dict[str, Callable[[np.random.Generator, np.ndarray], np.ndarray]] = {
    "flat_grey": lambda rng, img: flat_grey(img, int(rng.integers(16, 241))),
    "greyscale": lambda rng, img: greyscale(img),
    "invert": lambda rng, img: invert(img),
    "crush_contrast": lambda rng, img: crush_contrast(img, rng.uniform(0.0, 0.1)),
    "shuffle_channels": lambda rng, img: shuffle_channels(img, CHANNEL_ORDERS[int(rng.integers(5))]),
}
"""The colour-blind variants, each drawn with the same probability: with the colour cue gone (flat grey,
crushed contrast), its hue gone (greyscale) or its meaning changed (inverted, shuffled), a pen is found by
its shape and by the height map."""


def colour_blind(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """The image through one of the :data:`COLOUR_BLIND` variants, chosen at random."""
    variants = list(COLOUR_BLIND.values())
    return variants[int(rng.integers(len(variants)))](rng, image)


def augment(rng: np.random.Generator, sample: RoiSample, colour_dropout: float = 0.0
            ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """A randomly transformed copy of the sample's image, height map (None without) and boxes.

    With probability ``colour_dropout`` the colour image then goes :func:`colour_blind` (the height map and
    the boxes stay as they are), so that a height-channel model learns to find parts from height alone.
    """
    img, height, boxes = sample.image, sample.height, sample.boxes

    def both(transform: Callable[..., tuple[np.ndarray, np.ndarray]], *args: Any) -> None:
        nonlocal img, height, boxes
        if height is not None:
            height = transform(height, boxes, *args)[0]
        img, boxes = transform(img, boxes, *args)

    both(rotate_quarter, int(rng.integers(4)))
    if rng.random() < 0.5:
        both(flip_horizontal)
    if rng.random() < 0.5:
        both(scale_shift, rng.uniform(0.9, 1.12), tuple(rng.uniform(-8, 8, 2)))
    height = None if height is None else height_noise(rng, height)
    img = photometric(rng, img)
    if colour_dropout > 0 and rng.random() < colour_dropout:  # no draw at 0: the recipe without it is unchanged
        img = colour_blind(rng, img)
    return img, height, boxes


MIN_VISIBLE = 0.5
"""Objects at least this visible are trained as positives, the rest ignored: the evaluation's difficult
threshold. Training less visible pens as positives too (``--min-visible 0.3``) does not find more of them and
makes the pose worse."""


def targets(priors: np.ndarray, boxes: np.ndarray, classes: np.ndarray, ignore: np.ndarray,
            variances: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Per-prior labels (class id, 0 background, −1 ignore) and encoded box offsets for one image."""
    labels = np.zeros(len(priors), np.int64)
    loc = np.zeros((len(priors), 5), np.float32)
    if len(boxes) == 0:
        return labels, loc
    matched, _ = match_priors(priors, boxes, ignore=ignore)
    pos = matched >= 0
    labels[pos] = classes[matched[pos]]
    labels[matched == -2] = -1
    loc[pos] = encode(boxes[matched[pos]], priors[pos], variances)
    return labels, loc


def to_tensor_layout(images: Sequence[np.ndarray], heights: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Stack BGR images into the network's NCHW float32 input (0..255; normalised inside the model), with the
    height maps (mm) as a fourth channel if given."""
    x = np.stack(images).transpose(0, 3, 1, 2).astype(np.float32)
    if heights is not None:
        x = np.concatenate([x, np.stack(heights)[:, None].astype(np.float32)], axis=1)
    return np.ascontiguousarray(x)


def batches(samples: list[RoiSample], priors: np.ndarray, variances: Sequence[float], batch_size: int,
            rng: np.random.Generator, *, train: bool = True, prefetch: int = 3, min_visible: float = MIN_VISIBLE,
            background_below: float = 0.0, colour_dropout: float = 0.0
            ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(images, labels, loc targets) batches, prepared in a background thread while the network trains.

    Objects less visible than ``min_visible`` are ignored (neither positive nor background), those less visible
    than ``background_below`` (< ``min_visible``) are left out of the labels, so their priors learn background.
    ``colour_dropout`` is :func:`augment`'s, for training batches.
    """
    order = rng.permutation(len(samples)) if train else np.arange(len(samples))
    chunks = [order[i:i + batch_size] for i in range(0, len(order), batch_size)]
    seeds = rng.integers(2**31, size=len(chunks))
    q: queue.Queue = queue.Queue(maxsize=prefetch)

    def work() -> None:
        for chunk, seed in zip(chunks, seeds, strict=True):
            r = np.random.default_rng(int(seed))
            imgs, heights, labs, locs = [], [], [], []
            for i in chunk:
                s = samples[i]
                img, height, boxes = augment(r, s, colour_dropout) if train else (s.image, s.height, s.boxes)
                labelled = s.visible >= background_below
                lab, loc = targets(priors, boxes[labelled], s.classes[labelled], s.visible[labelled] < min_visible,
                                   variances)
                imgs.append(img)
                heights.append(height)
                labs.append(lab)
                locs.append(loc)
            x = to_tensor_layout(imgs, None if heights[0] is None else heights)
            q.put((x, np.stack(labs), np.stack(locs)))
        q.put(None)

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    while (item := q.get()) is not None:
        yield item
    thread.join()
