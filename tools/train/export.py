"""Export a trained checkpoint: ONNX with backbone + heads only, optional int8 (QDQ, U8S8), and its model card.

int8 follows DESIGN.md: ``quant_pre_process`` then ``quantize_static`` with per-channel int8 weights and
**uint8 activations** (U8S8: every convolution fuses into QLinearConv; the S8S8 default runs slower than
fp32), calibrated on real ROI crops. The weights use 7 of their 8 bits (``reduce_range``): a CPU without VNNI
(AVX2, many industrial PCs) adds pairs of uint8 × int8 products in 16 bits, which full-range weights overflow, so
the same model would give other detections on another CPU (ONNX Runtime's quantization guide; docs/design.md).
Prior decoding and NMS stay out of the graph (NumPy at run time).
"""

from __future__ import annotations

import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from daemon.detect.model_card import INPUT_LAYOUTS, ModelCard, ReboxCard, card_path, sha256_file, write_card
from daemon.detect.priors import PriorConfig
from daemon.pose.sizes import PartSizes
from tools.train.data import RoiSample, to_tensor_layout, training_families
from tools.train.network import DRBoxNet
from tools.train.rebox import ReboxNet, checkpoint_card

OPSET = 17
INT8_WEIGHT_BITS = 7
"""The int8 weights' range (``reduce_range``): no overflow on CPUs without VNNI (module docstring)."""


def _write_onnx(model: torch.nn.Module, dummy: torch.Tensor, path: Path, inputs: list[str], outputs: list[str],
                dynamic_axes: dict[str, dict[int, str]] | None = None) -> None:
    """Export ``model`` in eval mode to ``path`` (written whole or not at all)."""
    model.eval()
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        # the TorchScript exporter is deprecated but needs no onnxscript, and exports these plain CNNs exactly
        warnings.simplefilter("ignore", DeprecationWarning)
        tmp_path = Path(tmp) / path.name
        torch.onnx.export(model, (dummy,), str(tmp_path), input_names=inputs, output_names=outputs,
                          dynamic_axes=dynamic_axes, opset_version=OPSET, dynamo=False)
        path.write_bytes(tmp_path.read_bytes())


def export_onnx(model: DRBoxNet, path: Path, size: int) -> None:
    """Write the fp32 graph: input ``image`` (1, C, S, S) BGR 0..255 (and height in mm if C = 4), outputs
    ``loc`` and ``conf``."""
    _write_onnx(model, torch.zeros(1, model.in_channels, size, size), path, ["image"], ["loc", "conf"])


def export_rebox_onnx(model: ReboxNet, path: Path, card: ReboxCard) -> None:
    """Write the second stage's fp32 graph: input ``crops`` (N, 4, W, L), output ``offsets`` (N, len(scales)): the
    moves, then the learnt log sizes."""
    _write_onnx(model, torch.zeros(1, 4, card.crop_width_px, card.crop_length_px), path, ["crops"], ["offsets"],
                {"crops": {0: "n"}, "offsets": {0: "n"}})


class _RoiReader(CalibrationDataReader):
    """Feeds calibration network inputs (1, C, S, S) to the quantiser one at a time."""

    def __init__(self, inputs: list[np.ndarray]) -> None:
        self._it: Iterator[np.ndarray] = iter(inputs)

    def get_next(self) -> dict[str, np.ndarray] | None:
        x = next(self._it, None)
        return None if x is None else {"image": x}


def quantize_int8(fp32_path: Path, int8_path: Path, calibration: list[np.ndarray]) -> None:
    """Static int8 quantisation (QDQ, per-channel 7-bit weights, uint8 activations) calibrated on ROI images."""
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
        out = Path(tmp) / "int8.onnx"
        quantize_static(str(pre), str(out), _RoiReader(calibration), quant_format=QuantFormat.QDQ,
                        per_channel=True, reduce_range=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.Percentile,
                        extra_options={"CalibPercentile": 99.999})
        int8_path.write_bytes(out.read_bytes())


def calibration_inputs(samples: list[RoiSample], count: int, seed: int = 0) -> list[np.ndarray]:
    """Network inputs (1, C, S, S) of a reproducible random subset of ROI samples, for calibration."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(samples), size=min(count, len(samples)), replace=False)
    return [to_tensor_layout([samples[i].image], None if samples[i].height is None else [samples[i].height])
            for i in idx]


def write_rebox(model: ReboxNet, meta: dict[str, Any], path: Path) -> ReboxCard:
    """Export a trained second stage to ``path`` and return the card section that names it."""
    crop = checkpoint_card(meta)
    export_rebox_onnx(model, path, crop)
    cfg = meta["config"]
    return replace(crop, file=path.name, sha256=sha256_file(path), training={
        "command": cfg.get("command", ""), "data": cfg["data"], "val": cfg.get("val", []), "steps": cfg["steps"],
        "seed": cfg["seed"], "batch_size": cfg["batch_size"], "lr": cfg["lr"],
        "train_minutes": round(float(meta.get("train_seconds", 0.0)) / 60, 1),
        "history_last": meta["history"][-1] if meta["history"] else {}})


def write_model(path: Path, *, name: str, precision: str, meta: dict[str, Any], score_threshold: float,
                nms_iou: float, nms_iou_unsure: float | None = None, rebox: ReboxCard | None = None,
                parts: dict[str, PartSizes] | None = None) -> ModelCard:
    """Write the card of an exported ONNX file (sha256 of the file as written), with each class's part sizes
    (``parts``: class name → sizes, optional)."""
    cfg = meta["config"]
    channels = int(meta["in_channels"])
    families = training_families(cfg["data"])
    card = ModelCard(
        name=name, file=path.name, sha256=sha256_file(path), precision=precision,  # type: ignore[arg-type]
        backbone=meta["backbone"], priors=PriorConfig(**meta["priors"]), classes=list(meta["classes"]),
        input_size_px=int(meta["priors"]["image_size"]), input_channels=channels,
        input_layout=INPUT_LAYOUTS[channels], score_threshold=score_threshold, nms_iou=nms_iou,
        nms_iou_unsure=nms_iou_unsure,
        gflops=round(float(meta["gflops"]), 3), weight_bits=INT8_WEIGHT_BITS if precision == "int8" else None,
        training={"command": cfg.get("command", ""), "data": cfg["data"], "val": cfg.get("val", []),
                  "epochs": int(meta["epoch"]), "seed": cfg["seed"], "batch_size": cfg["batch_size"],
                  "lr": cfg["lr"], "colour_dropout": cfg.get("colour_dropout", 0.0),
                  **({"finetune": cfg["finetune"], "repeat_real": cfg["repeat_real"]} if cfg.get("finetune") else {}),
                  **({"families": families} if families is not None else {}),
                  "train_minutes": round(float(meta.get("train_seconds", 0.0)) / 60, 1),
                  "history_last": meta["history"][-1] if meta["history"] else {}},
        rebox=rebox, parts=dict(parts or {}),
    )
    write_card(card, card_path(path))
    return card

