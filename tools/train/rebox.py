"""Training of the second stage (:mod:`daemon.detect.rebox`): boxes drawn around the labelled parts the way the
one-stage network misplaces them, their crops, and a small CNN that learns to put each back on its part.

The drawn boxes are mostly close (a few percent of a length off along, 2° turned) and half of them far off
along the part (up to a quarter of its length) or turned up to 15°: the second kind is the detector's tail
on parts partly under others (docs/design.md). A box drawn on a part mostly hidden in a stack under a
visible one (ArIoU180 ≥ 0.5) learns to go to the visible one: that is the part to pick, and the one the
evaluation counts.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from daemon.atomic import write_json_atomic
from daemon.detect.model_card import ReboxCard
from daemon.detect.rebox import MOVES, box_axes, box_crops, encode
from daemon.geometry.iou import ariou180_matrix
from tools.plots import line_plot
from tools.train.data import RoiSample, colour_blind, height_noise, load_datasets, photometric
from tools.train.network import HEIGHT_MEAN_MM, HEIGHT_STD_MM, INPUT_MEAN, INPUT_STD, conv_bn
from tools.train.trainer import save_checkpoint

MIN_VISIBLE = 0.2
"""Parts less visible than this get no boxes drawn around them."""
BOXES_PER_IMAGE = 4
"""Boxes drawn per image in a batch (its parts at random)."""
VAL_BOXES = 2000
WIDTH_SHARE = 0.22
"""A pen's width over its length: the width target's reference."""


@dataclass
class ReboxConfig:
    """What the second stage trains on and how."""

    data: list[str]
    out: str
    val: list[str] = field(default_factory=list)
    size: int = 300
    steps: int = 3000
    batch_size: int = 128
    lr: float = 2e-3
    seed: int = 0
    threads: int = 2
    width: int = 32
    colour_dropout: float = 0.0
    """Share of training crops made colour-blind (:func:`tools.train.data.colour_blind`), as the detector's."""
    command: str = ""


class ReboxNet(nn.Module):
    """Crop (B, 4, W, L) → offsets (B, 5): 3×3 stages to stride 8, averaged across the axis but not along it
    (where along the crop an end lies is the answer), then two dense layers. ~14 M multiply-adds per box."""

    def __init__(self, card: ReboxCard, width: int = 32) -> None:
        super().__init__()
        w = width
        self.register_buffer("mean", torch.tensor([INPUT_MEAN] * 3 + [HEIGHT_MEAN_MM]).view(1, 4, 1, 1))
        self.register_buffer("std", torch.tensor([INPUT_STD] * 3 + [HEIGHT_STD_MM]).view(1, 4, 1, 1))
        self.features = nn.Sequential(conv_bn(4, w // 2 + 8, stride=2), conv_bn(w // 2 + 8, w, stride=2),
                                      conv_bn(w, w), conv_bn(w, 2 * w, stride=2), conv_bn(2 * w, 2 * w),
                                      conv_bn(2 * w, 2 * w))
        self.head = nn.Sequential(nn.Linear(2 * w * (card.crop_length_px // 8), 128), nn.ReLU(inplace=True),
                                  nn.Linear(128, len(card.scales)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: BGR 0..255 and height mm, normalised here so the ONNX graph takes the raw crops."""
        f = self.features((x - self.mean) / self.std)
        return self.head(f.mean(dim=2).flatten(1))


def stack_targets(boxes: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Each part's training target: itself, or for a part less than half visible lying in a stack under a part
    at least half visible (ArIoU180 ≥ 0.5), that part."""
    target = np.arange(len(boxes))
    if len(boxes) < 2:
        return target
    overlap = ariou180_matrix(boxes, boxes)
    np.fill_diagonal(overlap, 0.0)
    overlap[:, visible < 0.5] = 0.0
    for i in np.flatnonzero(visible < 0.5):
        j = int(overlap[i].argmax())
        if overlap[i, j] >= 0.5:
            target[i] = j
    return target


def training_targets(boxes: np.ndarray, truth: np.ndarray, card: ReboxCard) -> np.ndarray:
    """The network's targets (N, 5): :func:`encode`'s moves, then the part's log length over the box's and its
    log width over ``WIDTH_SHARE`` of the box's length (the crop's scale is the box's length, not its width)."""
    sizes = np.c_[np.log(truth[:, 2] / boxes[:, 2]), np.log(truth[:, 3] / (WIDTH_SHARE * boxes[:, 2]))]
    return np.c_[encode(boxes, truth, card), sizes / np.asarray(card.scales[MOVES:])]


def draw_boxes(rng: np.random.Generator, truth: np.ndarray) -> np.ndarray:
    """Boxes around the true ones (N, 5), misplaced as the one-stage network misplaces them (module doc)."""
    n = len(truth)
    length = truth[:, 2]
    along = np.where(rng.random(n) < 0.5, rng.uniform(-0.25, 0.25, n), rng.normal(0.0, 0.03, n)) * length
    across = np.where(rng.random(n) < 0.8, rng.normal(0.0, 0.015, n), rng.normal(0.0, 0.06, n)) * length
    turn = np.where(rng.random(n) < 0.6, rng.normal(0.0, 2.0, n), rng.uniform(-15.0, 15.0, n))
    u, v = box_axes(truth)
    out = truth.copy()
    out[:, :2] += u * along[:, None] + v * across[:, None]
    out[:, 2] *= np.exp(rng.normal(0.0, 0.08, n))
    out[:, 3] *= np.exp(rng.normal(0.0, 0.1, n))
    out[:, 4] = np.mod(truth[:, 4] + turn, 180.0)
    return out


def _flip(x: np.ndarray, t: np.ndarray, half_turn: bool, mirror: bool) -> tuple[np.ndarray, np.ndarray]:
    """A crop turned half a turn (along and across offsets change sign) and/or mirrored across its axis
    (across and angle change sign)."""
    if half_turn:
        x, t = x[:, ::-1, ::-1], t * np.array([-1.0, -1.0, 1.0, 1.0, 1.0])
    if mirror:
        x, t = x[:, ::-1, :], t * np.array([1.0, -1.0, -1.0, 1.0, 1.0])
    return x, t


def crop_batch(rng: np.random.Generator, samples: list[RoiSample], targets: list[np.ndarray], n: int,
               card: ReboxCard, augment: bool = True, colour_dropout: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` crops (n, 4, W, L) of boxes drawn around the parts of random images, and their targets (n, 5);
    with ``augment``, a ``colour_dropout`` share of them colour-blind."""
    xs, ts = [], []
    count = 0
    while count < n:
        i = int(rng.integers(len(samples)))
        s = samples[i]
        ok = np.flatnonzero(s.visible > MIN_VISIBLE)
        if not len(ok):
            continue
        k = ok[rng.integers(len(ok), size=min(BOXES_PER_IMAGE, len(ok)))]
        drawn = draw_boxes(rng, s.boxes[k])
        assert s.height is not None
        x, t = box_crops(s.image, s.height, drawn, card), training_targets(drawn, s.boxes[targets[i][k]], card)
        if augment:
            for j in range(len(x)):
                colour = np.ascontiguousarray(x[j, :3].transpose(1, 2, 0)).astype(np.uint8)
                colour = photometric(rng, colour)
                if colour_dropout > 0 and rng.random() < colour_dropout:  # no draw at 0: as without it
                    colour = colour_blind(rng, colour)
                x[j, :3] = colour.transpose(2, 0, 1)
                x[j, 3] = height_noise(rng, x[j, 3])
                x[j], t[j] = _flip(x[j], t[j], rng.random() < 0.5, rng.random() < 0.5)
        xs.append(x)
        ts.append(t)
        count += len(x)
    return np.concatenate(xs)[:n], np.concatenate(ts)[:n].astype(np.float32)


class _Batches(torch.utils.data.IterableDataset):
    """``steps`` training batches, drawn in a worker process so that drawing overlaps the network's step."""

    def __init__(self, samples: list[RoiSample], targets: list[np.ndarray], cfg: ReboxConfig, card: ReboxCard
                 ) -> None:
        self.samples, self.targets, self.cfg, self.card = samples, targets, cfg, card

    def __iter__(self) -> Any:
        rng = np.random.default_rng(self.cfg.seed)
        for _ in range(self.cfg.steps):
            yield crop_batch(rng, self.samples, self.targets, self.cfg.batch_size, self.card,
                             colour_dropout=self.cfg.colour_dropout)


def _errors(pred: torch.Tensor, truth: torch.Tensor, card: ReboxCard) -> np.ndarray:
    """Mean absolute error per offset in natural units (box lengths, box lengths, degrees, log, log)."""
    return (pred - truth).abs().mean(0).numpy() * np.asarray(card.scales)


def train_rebox(cfg: ReboxConfig, card: ReboxCard | None = None) -> Path:
    """Train; writes ``rebox.pt`` (weights, crop card, history, config), ``history.json`` and the learning
    curve into ``cfg.out``; returns the checkpoint's path."""
    card = card or ReboxCard(file="", sha256="")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    samples, _ = load_datasets([Path(p) for p in cfg.data], cfg.size, with_height=True)
    val = load_datasets([Path(p) for p in cfg.val], cfg.size, with_height=True)[0] if cfg.val else samples[-50:]
    targets = [stack_targets(s.boxes, s.visible) for s in samples]
    vx, vt = (torch.from_numpy(a) for a in crop_batch(np.random.default_rng(cfg.seed + 99), val,
                                                      [stack_targets(s.boxes, s.visible) for s in val],
                                                      VAL_BOXES, card, augment=False))
    model = ReboxNet(card, cfg.width).to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), cfg.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps, pct_start=0.1)
    history: list[dict[str, Any]] = []
    began, summed, every = time.monotonic(), 0.0, max(1, cfg.steps // 12)
    unrefined = _errors(0 * vt, vt, card).tolist()  # the drawn boxes' own errors, the baseline of every check
    print(f"training the second stage on {len(samples)} ROI images ({cfg.steps} steps of {cfg.batch_size} "
          f"boxes), validating on {len(vx)} boxes of {len(val)} images")
    loader = torch.utils.data.DataLoader(_Batches(samples, targets, cfg, card), batch_size=None, num_workers=1,
                                         prefetch_factor=4)
    bar = tqdm(loader, total=cfg.steps, desc="rebox", unit="batch", disable=None)
    for step, (x, t) in enumerate(bar, 1):
        model.train()
        loss = F.smooth_l1_loss(model(x.contiguous(memory_format=torch.channels_last)), t)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        summed += loss.item()
        if step % every == 0 or step == cfg.steps:
            model.eval()
            with torch.no_grad():
                pred = model(vx)
            done = step % every or every
            err = _errors(pred, vt, card)
            history.append({"step": step, "train_loss": summed / done, "val_loss": F.smooth_l1_loss(pred, vt).item(),
                            "val_error": err.tolist(), "val_error_unrefined": unrefined})
            summed = 0.0
            bar.set_postfix(loss=f"{history[-1]['train_loss']:.3f}", val=f"{history[-1]['val_loss']:.3f}",
                            along=f"{err[0]:.4f}")
    payload = {"model": model.state_dict(), "card": asdict(card), "config": asdict(cfg), "history": history,
               "train_seconds": time.monotonic() - began}
    save_checkpoint(out / "rebox.pt", payload)
    write_json_atomic(out / "history.json", history)
    steps = [h["step"] for h in history]
    line_plot({"train": (steps, [h["train_loss"] for h in history]),
               "validation": (steps, [h["val_loss"] for h in history])}, out / "learning_curves.png",
              title="second stage (rebox): smooth-L1 loss", xlabel="step", ylabel="loss", legend="upper right")
    last = history[-1]["val_error"]
    print(f"trained in {(time.monotonic() - began) / 60:.1f} min; validation error along {last[0]:.4f} / across "
          f"{last[1]:.4f} box lengths, angle {last[2]:.2f}°; checkpoint {out / 'rebox.pt'}")
    return out / "rebox.pt"


def checkpoint_card(ck: dict[str, Any]) -> ReboxCard:
    """The crop card a ``rebox.pt`` checkpoint was trained with (no file or sha256 yet)."""
    return ReboxCard(**{**ck["card"], "scales": tuple(ck["card"]["scales"])})


def load_rebox(path: str | Path) -> tuple[ReboxNet, dict[str, Any]]:
    """A trained second stage and its checkpoint's metadata."""
    ck = torch.load(path, weights_only=False, map_location="cpu")
    model = ReboxNet(checkpoint_card(ck), int(ck["config"]["width"]))
    model.load_state_dict(ck["model"])
    model.eval()
    return model, ck

