"""The training loop: Adam with cosine decay, per-epoch validation (loss, AP11, all-point AP), checkpoints, curves.

Checkpoints (``last.pt`` every epoch, ``best.pt`` at the best validation all-point AP at ArIoU 0.5 plus 0.7, which
unlike AP11 does not stop at 10/11 while a part is never found) are written atomically and hold
everything needed to resume or export: weights, optimiser, history, classes, priors, and the command line.
A fine-tune starts from another checkpoint's weights and model (priors, backbone, channels, classes) with a
schedule of its own.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from daemon.atomic import write_json_atomic
from daemon.detect.encoding import VARIANCES
from daemon.detect.postprocess import postprocess
from daemon.detect.priors import PriorConfig, make_priors
from tools.evaluation.ap import EvalFrame, all_point_ap, average_precision
from tools.plots import line_plot
from tools.train.data import MIN_VISIBLE, RoiSample, batches, load_datasets, repeat_real, to_tensor_layout
from tools.train.loss import box_quality, multibox_loss
from tools.train.network import DRBoxNet, count_macs


@dataclass
class TrainConfig:
    """What to train on and how."""

    data: list[str]
    out: str
    val: list[str] = field(default_factory=list)
    """Validation sets; empty: hold out ``val_fraction`` of the training images."""
    val_fraction: float = 0.05
    backbone: str = "compact"
    width: int = 32
    priors: PriorConfig = field(default_factory=PriorConfig.shipped)
    epochs: int = 12
    batch_size: int = 16
    lr: float = 1e-3
    seed: int = 0
    threads: int = 2
    max_minutes: float | None = None
    """Stop after the epoch during which this much time has passed (the schedule still decays to the end)."""
    min_visible: float = MIN_VISIBLE
    """Objects less visible than this are ignored in training (neither positive nor background)."""
    background_below: float = 0.0
    """Objects less visible than this are trained as background: a part almost wholly under others is no pick."""
    height_channel: bool = False
    """Give the network the ROI's height above the board (from depth) as a fourth input channel."""
    quality_focal: bool = False
    """Train each positive's score towards its predicted box's ArIoU with the truth, not 1 (quality focal loss)."""
    colour_dropout: float = 0.0
    """Share of training images whose colour goes colour-blind (:func:`tools.train.data.colour_blind`) while the
    height channel stays: a model that must find parts from height alone (needs ``height_channel``)."""
    bf16: bool = False
    """Run the network's forward pass in bfloat16 (CPU autocast): faster steps on CPUs with AVX-512 BF16 or AMX;
    the weights, the losses and the exported model stay float32."""
    finetune: str = ""
    """A checkpoint to fine-tune: its weights and model (priors, backbone, width, channels, classes) replace
    this configuration's, the optimiser and the schedule start afresh."""
    repeat_real: int = 1
    """Each recorded (not generated) training frame this many times per epoch."""
    command: str = ""


FINETUNE_LR = 3e-4
"""The default peak learning rate of a fine-tune: a third of a training's, so that a few real frames adjust the
weights rather than overwrite what the generated data taught."""


class CheckpointMismatch(ValueError):
    """The checkpoint to fine-tune cannot take the data: a class it does not detect, or no depth for its height
    channel."""


@dataclass
class EpochStats:
    epoch: int
    seconds: float
    train_conf: float
    train_loc: float
    val_conf: float
    val_loc: float
    val_ap50: float
    val_ap70: float
    val_ap50_all_point: float | None = None
    """All-point AP at ArIoU 0.5 (None in the history of a checkpoint written before it was recorded)."""
    val_ap70_all_point: float | None = None


def _seed_all(seed: int) -> np.random.Generator:
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def split(samples: list[RoiSample], fraction: float, rng: np.random.Generator) -> tuple[list, list]:
    """Random train / validation split with at least one validation image."""
    order = rng.permutation(len(samples))
    n_val = max(1, round(fraction * len(samples)))
    return [samples[i] for i in order[n_val:]], [samples[i] for i in order[:n_val]]


def forward(model: DRBoxNet, imgs: np.ndarray, bf16: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The network's float32 outputs for a batch, fed channels-last (the layout oneDNN's CPU convolutions run
    fastest on), in bfloat16 if asked."""
    x = torch.from_numpy(imgs).contiguous(memory_format=torch.channels_last)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        loc, conf = model(x)
    return loc.float(), conf.float()


def losses(loc_p: torch.Tensor, conf_p: torch.Tensor, locs: np.ndarray, labels: np.ndarray, priors: np.ndarray,
           quality_focal: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(confidence, location) loss of one batch, with each positive's box quality as its target if asked."""
    loc_t, lab = torch.from_numpy(locs), torch.from_numpy(labels)
    quality = box_quality(loc_p, loc_t, lab, priors, VARIANCES) if quality_focal else None
    return multibox_loss(loc_p, conf_p, loc_t, lab, quality=quality)


def evaluate_rois(model: DRBoxNet, samples: list[RoiSample], priors: np.ndarray, batch_size: int = 16,
                  score_threshold: float = 0.05, min_visible: float = MIN_VISIBLE, background_below: float = 0.0,
                  quality_focal: bool = False, bf16: bool = False
                  ) -> tuple[float, float, float, float, float, float]:
    """(conf loss, loc loss, AP11 at ArIoU 0.5, at 0.7, all-point AP at 0.5, at 0.7) on ROI images, detection
    only."""
    model.eval()
    frames: list[EvalFrame] = []
    conf_sum = loc_sum = 0.0
    n = 0
    with torch.no_grad():
        for imgs, labels, locs in batches(samples, priors, VARIANCES, batch_size, np.random.default_rng(0),
                                          train=False, min_visible=min_visible, background_below=background_below):
            loc_p, conf_p = forward(model, imgs, bf16)
            c, loc_l = losses(loc_p, conf_p, locs, labels, priors, quality_focal)
            conf_sum += float(c) * len(imgs)
            loc_sum += float(loc_l) * len(imgs)
            for k in range(len(imgs)):
                s = samples[n + k]
                det = postprocess(loc_p[k].numpy(), conf_p[k].numpy(), priors, VARIANCES,
                                  score_threshold=score_threshold, nms_iou=0.3)
                frames.append(EvalFrame(det.boxes, det.scores, s.boxes, s.difficult, det_classes=det.class_ids,
                                        gt_classes=s.classes))
            n += len(imgs)
    model.train()
    at50, at70 = average_precision(frames, 0.5), average_precision(frames, 0.7)
    return (conf_sum / max(n, 1), loc_sum / max(n, 1), at50.ap, at70.ap, all_point_ap(at50), all_point_ap(at70))


def plot_learning_curves(history: list[EpochStats], out_png: Path) -> None:
    """The paper's Figure 4: total, confidence and location loss per epoch (training and validation)."""
    e = np.array([h.epoch for h in history], float)
    tc, tl = np.array([h.train_conf for h in history]), np.array([h.train_loc for h in history])
    vc, vl = np.array([h.val_conf for h in history]), np.array([h.val_loc for h in history])
    line_plot({"train total": (e, tc + tl), "train confidence": (e, tc), "train location": (e, tl),
               "val total": (e, vc + vl), "val confidence": (e, vc), "val location": (e, vl)}, out_png,
              title="Learning curves (focal confidence + smooth-L1 location loss)", xlabel="epoch",
              ylabel="loss per positive", legend="upper right")


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """``torch.save`` to a temporary file, then renamed over ``path``: readers see the old or the whole new one."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def train(cfg: TrainConfig, resume: str | None = None) -> Path:
    """Train; returns the path of the best checkpoint."""
    base = fine_tune_base(cfg) if cfg.finetune else None
    if base is not None:
        cfg = base_model_config(cfg, base)
    if not 0.0 <= cfg.colour_dropout <= 1.0:
        raise ValueError(f"--colour-dropout must lie in 0 .. 1, got {cfg.colour_dropout}")
    if cfg.colour_dropout > 0 and not cfg.height_channel:
        raise ValueError("--colour-dropout needs --height-channel: a colour-blind image without height shows "
                         "nothing to find")
    if cfg.repeat_real < 1:
        raise ValueError(f"--repeat-real must be at least 1, got {cfg.repeat_real}")
    torch.set_num_threads(cfg.threads)
    rng = _seed_all(cfg.seed)
    size = cfg.priors.image_size
    known = list(base["classes"]) if base is not None else None
    samples, classes = load_datasets([Path(p) for p in cfg.data], size, known, with_height=cfg.height_channel)
    if cfg.val:
        train_set = samples
        val_set, classes = load_datasets([Path(p) for p in cfg.val], size, classes, with_height=cfg.height_channel)
    else:
        train_set, val_set = split(samples, cfg.val_fraction, rng)
    if known is not None and classes != known:
        raise CheckpointMismatch(f"--finetune {cfg.finetune}: its model detects {', '.join(known)}; the data also "
                                 f"labels {', '.join(classes[len(known):])}: fine-tune a model that detects every "
                                 "class of the data, or train one afresh")
    train_set = repeat_real(train_set, cfg.repeat_real)
    out = Path(cfg.out)  # made once the data is known to fit: a refused run leaves nothing behind
    out.mkdir(parents=True, exist_ok=True)
    priors = make_priors(cfg.priors)
    per_level = [len(level) * len(cfg.priors.angles()) for level in cfg.priors.sizes]
    model = DRBoxNet(per_level, len(classes), cfg.backbone, cfg.width, 4 if cfg.height_channel else 3)
    if base is not None:
        model.load_state_dict(base["model"])
    model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    steps_per_epoch = (len(train_set) + cfg.batch_size - 1) // cfg.batch_size
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.epochs * steps_per_epoch,
                                                pct_start=0.08, anneal_strategy="cos")
    history: list[EpochStats] = []
    start_epoch, best_ap = 1, -1.0
    if resume:
        ck = torch.load(resume, weights_only=False, map_location="cpu")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        history = [EpochStats(**h) for h in ck["history"]]
        start_epoch, best_ap = ck["epoch"] + 1, ck["best_ap"]
        rng = np.random.default_rng([cfg.seed, start_epoch])
    gflops = 2 * count_macs(model, size) / 1e9
    what = f"fine-tuning {cfg.finetune}:" if base is not None else "training"
    print(f"{what} {cfg.backbone} ({gflops:.2f} GFLOP, {sum(p.numel() for p in model.parameters()):,} weights) "
          f"on {len(train_set)} ROI images, validating on {len(val_set)}; {len(priors):,} priors; "
          f"classes {classes}")
    began = time.monotonic()
    model.train()
    for epoch in range(start_epoch, cfg.epochs + 1):
        t0 = time.monotonic()
        sums = np.zeros(2)
        seen = 0
        bar = tqdm(batches(train_set, priors, VARIANCES, cfg.batch_size, rng, min_visible=cfg.min_visible,
                           background_below=cfg.background_below, colour_dropout=cfg.colour_dropout),
                   total=steps_per_epoch,
                   desc=f"epoch {epoch}/{cfg.epochs}", unit="batch", disable=None)
        for imgs, labels, locs in bar:
            loc_p, conf_p = forward(model, imgs, cfg.bf16)
            conf_l, loc_l = losses(loc_p, conf_p, locs, labels, priors, cfg.quality_focal)
            loss = conf_l + loc_l
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            sums += (conf_l.item() * len(imgs), loc_l.item() * len(imgs))
            seen += len(imgs)
            bar.set_postfix(conf=f"{sums[0] / seen:.3f}", loc=f"{sums[1] / seen:.3f}")
        vc, vl, ap50, ap70, all50, all70 = evaluate_rois(
            model, val_set, priors, min_visible=cfg.min_visible, background_below=cfg.background_below,
            quality_focal=cfg.quality_focal, bf16=cfg.bf16)
        stats = EpochStats(epoch, time.monotonic() - t0, sums[0] / seen, sums[1] / seen, vc, vl, ap50, ap70,
                           all50, all70)
        history.append(stats)
        print(f"epoch {epoch}: train conf {stats.train_conf:.3f} loc {stats.train_loc:.3f} | val conf {vc:.3f} "
              f"loc {vl:.3f} AP50 {ap50:.3f} AP70 {ap70:.3f} (all-point {all50:.3f} {all70:.3f}) | "
              f"{stats.seconds:.0f} s", flush=True)
        improved = all50 + all70 > best_ap
        best_ap = max(best_ap, all50 + all70)
        payload = {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                   "epoch": epoch, "best_ap": best_ap, "history": [asdict(h) for h in history],
                   "classes": classes, "priors": asdict(cfg.priors), "backbone": cfg.backbone, "width": cfg.width,
                   "in_channels": model.in_channels,
                   "config": asdict(cfg), "gflops": gflops, "train_seconds": time.monotonic() - began}
        save_checkpoint(out / "last.pt", payload)
        if improved:
            save_checkpoint(out / "best.pt", payload)
        plot_learning_curves(history, out / "learning_curves.png")
        write_json_atomic(out / "history.json", [asdict(h) for h in history])
        if cfg.max_minutes is not None and (time.monotonic() - began) / 60 > cfg.max_minutes:
            print(f"stopping after epoch {epoch}: the {cfg.max_minutes:g}-minute budget is spent")
            break
    print(f"trained in {(time.monotonic() - began) / 60:.1f} min; best checkpoint {out / 'best.pt'}")
    return out / "best.pt"


def fine_tune_base(cfg: TrainConfig) -> dict[str, Any]:
    """The checkpoint ``cfg.finetune``, refused (:class:`CheckpointMismatch`) if its channels do not fit the
    configuration's data: a height-channel model needs recordings' depth, a colour-only one was not asked."""
    if not Path(cfg.finetune).is_file():
        raise CheckpointMismatch(f"--finetune {cfg.finetune}: checkpoint not found")
    try:
        base = torch.load(cfg.finetune, weights_only=False, map_location="cpu")
        channels = int(base.get("in_channels", 3))
    except Exception as e:  # torch.load fails in many ways on a file that is not a checkpoint
        raise CheckpointMismatch(f"--finetune {cfg.finetune}: not a readable training checkpoint "
                                 f"({type(e).__name__}: {e})") from e
    if missing := [k for k in ("model", "classes", "priors", "backbone", "width") if k not in base]:
        raise CheckpointMismatch(f"--finetune {cfg.finetune}: not a training checkpoint (no {', '.join(missing)})")
    if cfg.height_channel and channels == 3:
        raise CheckpointMismatch(f"--finetune {cfg.finetune}: its model takes colour only (3 channels); "
                                 "--height-channel asks for 4")
    if channels == 4:
        for p in [*cfg.data, *cfg.val]:
            if not (Path(p) / "recording.json").is_file():
                raise CheckpointMismatch(f"--finetune {cfg.finetune}: its model takes the height channel, and {p} "
                                         "is no recording: it has no depth")
    return base


def base_model_config(cfg: TrainConfig, base: dict[str, Any]) -> TrainConfig:
    """The configuration with the fine-tuned checkpoint's model: priors, backbone, width and channels."""
    return replace(cfg, priors=PriorConfig(**base["priors"]), backbone=base["backbone"], width=int(base["width"]),
                   height_channel=int(base.get("in_channels", 3)) == 4)


def load_checkpoint(path: str | Path) -> tuple[DRBoxNet, dict[str, Any]]:
    """The model of a checkpoint (eval mode) and the checkpoint's metadata."""
    ck = torch.load(path, weights_only=False, map_location="cpu")
    priors = PriorConfig(**ck["priors"])
    per_level = [len(level) * len(priors.angles()) for level in priors.sizes]
    model = DRBoxNet(per_level, len(ck["classes"]), ck["backbone"], ck["width"],
                     ck.get("in_channels", 3))  # checkpoints from before the height channel have 3
    model.load_state_dict(ck["model"])
    model.eval()
    meta = {k: v for k, v in ck.items() if k not in ("model", "optimizer", "scheduler")}
    return model, {**meta, "in_channels": model.in_channels}


def predict(model: DRBoxNet, roi: np.ndarray, height: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Raw outputs of the PyTorch model for one ROI and its height map if the model takes one (as the ONNX
    model would give them)."""
    with torch.no_grad():
        loc, conf = model(torch.from_numpy(to_tensor_layout([roi], None if height is None else [height])))
    return loc[0].numpy(), conf[0].numpy()

