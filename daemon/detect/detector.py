"""The runtime detector: an ONNX model (backbone + heads only) and its card; decoding and NMS in NumPy.

Everything that can be wrong with a model is checked when it is loaded — card, checksum, input shape, prior
count — so a bad model stops the daemon at start-up, not in the middle of a shift.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import onnxruntime as ort

from daemon.detect.cpu import this_cpu
from daemon.detect.model_card import ModelCard, ModelError, card_path, load_card, verified_session
from daemon.detect.postprocess import Detections, postprocess
from daemon.detect.priors import make_priors, prior_count
from daemon.detect.rebox import Reboxer

if TYPE_CHECKING:
    from daemon.config import DetectorConfig

log = logging.getLogger("binpick.detector")


def session_options(threads: int) -> ort.SessionOptions:
    """ONNX Runtime options for a small CPU model: ``threads`` intra-op threads, sequential execution, and threads
    that sleep when idle: spinning ones take the cores from the NumPy stages and from the second stage's own
    threads (docs/performance.md)."""
    opts = ort.SessionOptions()
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    return opts


class Detector:
    """Detects rotated boxes in ROI images with a verified ONNX model."""

    def __init__(self, model_path: str | Path, *, threads: int = 2, score_threshold: float | None = None,
                 nms_iou: float | None = None, nms_iou_unsure: float | None = None, second_stage: bool = True) -> None:
        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise ModelError(f"{self.model_path}: model file missing")
        self.card: ModelCard = load_card(card_path(self.model_path))
        self.session = verified_session(self.model_path, self.card.sha256, session_options(threads), "its card")
        self._check_shapes()
        self.reboxer = (None if self.card.rebox is None or not second_stage else
                        Reboxer(self.card.rebox, self.model_path.parent, session_options(threads)))
        """The card's second stage, which re-boxes each detection from its own crop (None: the card has none, or
        ``second_stage`` is off)."""
        if self.card.precision == "int8" and (self.card.weight_bits or 8) > 7 and not this_cpu()["vnni"]:
            log.warning("%s: int8 weights at full range on a CPU without VNNI (%s) may overflow and give other "
                        "detections than where the model was checked; re-export it with binpick export (7-bit "
                        "weights) or use its fp32 model", self.model_path, this_cpu()["model"])
        self.priors = make_priors(self.card.priors)
        self.score_threshold = self.card.score_threshold if score_threshold is None else score_threshold
        self.nms_iou = self.card.nms_iou if nms_iou is None else nms_iou
        unsure = self.card.nms_iou_unsure if nms_iou_unsure is None else nms_iou_unsure
        self.nms_iou_unsure = self.nms_iou if unsure is None else max(unsure, self.nms_iou)
        """The NMS IoU for boxes scoring at most :attr:`sure_score`: the card's, never stricter than ``nms_iou``."""
        self._input = self.session.get_inputs()[0].name

    @property
    def sure_score(self) -> float:
        """The card's operating threshold: detections scoring above it vote in NMS and hide the depth of
        parts under them, and the looser NMS (:attr:`nms_iou_unsure`) applies below it, so the boxes and poses
        ``binpick eval`` measures at a low threshold are the daemon's."""
        return self.card.score_threshold

    @property
    def size(self) -> int:
        return self.card.input_size_px

    @property
    def takes_height(self) -> bool:
        """Whether the network's input includes the ROI height map (:func:`daemon.height_map.roi_height_map`)."""
        return self.card.input_channels == 4

    @property
    def needs_height(self) -> bool:
        """Whether the network or its second stage takes the ROI height map."""
        return self.takes_height or self.reboxer is not None

    def _check_shapes(self) -> None:
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        s, c = self.card.input_size_px, self.card.input_channels
        if len(inputs) != 1 or list(inputs[0].shape)[1:] != [c, s, s]:
            raise ModelError(f"{self.model_path}: input shape {inputs[0].shape} is not [1, {c}, {s}, {s}] of its card")
        names = {o.name: list(o.shape) for o in outputs}
        p, c = prior_count(self.card.priors), len(self.card.classes) + 1
        if names.get("loc", [None])[1:] != [p, 5] or names.get("conf", [None])[1:] != [p, c]:
            raise ModelError(f"{self.model_path}: outputs {names} do not match the card's {p} priors × "
                             f"(5 offsets, {c} class scores)")

    def infer(self, roi: np.ndarray, height: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Raw network outputs for one BGR ROI image (and its height map, mm, for a model that takes one):
        offsets (P, 5) and class logits (P, C + 1)."""
        if roi.shape != (self.size, self.size, 3):
            raise ValueError(f"ROI must be {self.size}x{self.size}x3, got {roi.shape}")
        if self.takes_height != (height is not None):
            raise ValueError(f"{self.model_path.name} " + ("needs the ROI height map (from depth): images without "
                             "depth cannot be used with it" if self.takes_height else "takes no height map"))
        x = np.empty((1, self.card.input_channels, self.size, self.size), np.float32)
        x[0, :3] = roi.transpose(2, 0, 1)
        if height is not None:
            if height.shape != (self.size, self.size):
                raise ValueError(f"height map must be {self.size}x{self.size}, got {height.shape}")
            x[0, 3] = height
        loc, conf = self.session.run(["loc", "conf"], {self._input: x})
        return loc[0], conf[0]

    def decode(self, loc: np.ndarray, conf: np.ndarray) -> Detections:
        """Detections from raw outputs (thresholds from the card unless overridden)."""
        return postprocess(loc, conf, self.priors, self.card.variances, score_threshold=self.score_threshold,
                           nms_iou=self.nms_iou, sure_score=self.sure_score, nms_iou_unsure=self.nms_iou_unsure)

    def rebox(self, roi: np.ndarray, height: np.ndarray | None, det: Detections) -> Detections:
        """The detections re-boxed by the card's second stage (unchanged without one)."""
        if self.reboxer is None or not len(det):
            return det
        if height is None:
            raise ValueError(f"{self.model_path.name}: its second stage needs the ROI height map (from depth); "
                             "leave it out with --no-second-stage or detector.second_stage = false")
        return Detections(self.reboxer(roi, height, det.boxes), det.scores, det.class_ids)

    def detect(self, roi: np.ndarray, height: np.ndarray | None = None) -> Detections:
        """Rotated boxes, scores and class ids in one ROI image (with its height map if the network or its second
        stage takes one), re-boxed by the second stage if the card has one."""
        first = self.decode(*self.infer(roi, height if self.takes_height else None))
        return self.rebox(roi, height, first)


def detector_for(d: DetectorConfig) -> Detector:
    """The detector a configuration's ``[detector]`` section asks for (0 thresholds: the card's)."""
    return Detector(d.model, threads=d.threads, score_threshold=d.score_threshold or None, nms_iou=d.nms_iou or None,
                    nms_iou_unsure=d.nms_iou_unsure or None, second_stage=d.second_stage)
