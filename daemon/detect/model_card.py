"""The model card: a JSON file beside each ONNX model saying what it expects, how it was made and how it scored.

The runtime refuses a model whose card is missing or malformed, whose sha256 differs from the file, or whose
input shape or prior count does not match the card, so a wrong or corrupt model fails at start-up.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import onnxruntime as ort

from daemon.atomic import write_json_atomic
from daemon.config import load_tagged_json
from daemon.detect.encoding import VARIANCES
from daemon.detect.priors import PriorConfig
from daemon.pose.sizes import PartSizes
from daemon.pose.tuning import PoseTuning, unknown_classes

CARD_FORMAT = "binpick-model/1"
INPUT_LAYOUTS = {3: "NCHW float32 BGR 0..255 (normalised inside the graph)",
                 4: "NCHW float32 BGR 0..255 + height above the board in mm, 0 where depth is invalid "
                    "(normalised inside the graph)"}
"""The network input for each channel count: colour only, or colour and the ROI height map."""


@dataclass(frozen=True)
class ReboxCard:
    """The second-stage network of a model card: its file and the crop it takes."""

    file: str
    """ONNX file name, in the card's folder."""
    sha256: str
    crop_length_px: int = 128
    crop_width_px: int = 40
    span: float = 2.0
    """The crop covers this many box lengths along the box (and the same scale across it)."""
    scales: tuple[float, ...] = (0.1, 0.05, 5.0, 0.1, 0.1)
    """Network output units: along and across the box (box lengths), angle (degrees), then the part's log
    length and log width (learnt, not applied: :mod:`daemon.detect.rebox`)."""
    training: dict[str, Any] = field(default_factory=dict)


class ModelError(RuntimeError):
    """The model or its card cannot be used; the message names the file."""


@dataclass(frozen=True)
class ModelCard:
    """Everything the runtime needs to use a model, and its provenance."""

    name: str
    file: str
    """ONNX file name, in the card's folder."""
    sha256: str
    precision: Literal["fp32", "int8"]
    backbone: str
    priors: PriorConfig
    classes: list[str]
    variances: tuple[float, float, float, float, float] = VARIANCES
    input_size_px: int = 300
    input_channels: int = 3
    """3: the BGR ROI; 4: BGR and the ROI's height above the board (:mod:`daemon.height_map`)."""
    input_layout: str = INPUT_LAYOUTS[3]
    score_threshold: float = 0.5
    nms_iou: float = 0.3
    nms_iou_unsure: float | None = None
    """Rotated-NMS IoU for the boxes scoring at most ``score_threshold`` (None: ``nms_iou``): a looser one there
    keeps a second part's weak boxes beside a sure one, for a lower threshold and for ``binpick eval``'s PR
    curve, while the boxes above the threshold stay exactly as they are."""
    gflops: float = 0.0
    weight_bits: int | None = None
    """int8 models: the bits of its weights' range: 7 cannot overflow on any x86 CPU; 8 (cards without
    the key) may overflow on a CPU without VNNI (:mod:`daemon.detect.cpu`)."""
    training: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    rebox: ReboxCard | None = None
    """The second stage that re-boxes each detection from its own crop (:mod:`daemon.detect.rebox`), if any."""
    pose_tuning: dict[str, PoseTuning] = field(default_factory=dict)
    """Class name → the metric pose's tuning for that class's parts (:class:`~daemon.pose.tuning.PoseTuning`; keys
    left out take the defaults); the configuration's ``[pose.tuning.<class>]`` replaces it. Optional: written only
    when there is one."""
    parts: dict[str, PartSizes] = field(default_factory=dict)
    """Class name → its part's sizes and grasp (:class:`~daemon.pose.sizes.PartSizes`, each key optional), over
    the configuration's ``[pose]`` numbers and under its ``[pose.classes.<class>]``; ``binpick export --part``
    writes them from the part specs. Optional: written only when there are some."""
    format: str = CARD_FORMAT

    def to_json(self) -> dict[str, Any]:
        """The card as JSON data; without ``pose_tuning`` or ``parts`` when empty, so cards without them stay as
        they are."""
        data = asdict(self)
        for key in ("pose_tuning", "parts"):
            if not data[key]:
                del data[key]
        return data


def card_path(model_path: str | Path) -> Path:
    """``models/x.onnx`` → ``models/x.json``."""
    return Path(model_path).with_suffix(".json")


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def verified_session(path: Path, sha256: str, options: ort.SessionOptions, against: str) -> ort.InferenceSession:
    """An ONNX Runtime session of ``path`` once its bytes match ``sha256`` (named ``against`` in the error)."""
    digest = sha256_file(path)
    if digest != sha256:
        raise ModelError(f"{path}: sha256 {digest[:12]}… does not match {against} ({sha256[:12]}…): corrupt or "
                         "replaced model")
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as e:  # ORT raises its own exception types for unreadable graphs
        raise ModelError(f"{path}: ONNX Runtime cannot load it ({e})") from None


def load_card(path: str | Path) -> ModelCard:
    """Read and validate a model card."""
    path = Path(path)
    try:
        card = load_tagged_json(path, ModelCard, CARD_FORMAT, ModelError, "model card",
                                " (every model needs its card beside it)")
    except ValueError as e:  # PriorConfig's own geometry checks
        raise ModelError(f"{path}: priors: {e}") from None
    if not card.classes:
        raise ModelError(f"{path}: classes: expected at least one class name")
    if problem := threshold_problem(card.score_threshold, card.nms_iou, card.nms_iou_unsure):
        raise ModelError(f"{path}: {problem[0]}: {problem[1]}")
    for key, tables in (("pose_tuning", card.pose_tuning), ("parts", card.parts)):
        if unknown := unknown_classes(tables, card.classes):
            raise ModelError(f"{path}: {key}.{unknown[0]}: expected one of the card's classes "
                             f"({', '.join(card.classes)})")
    if card.input_channels not in INPUT_LAYOUTS:
        raise ModelError(f"{path}: input_channels: expected 3 (BGR) or 4 (BGR + height), got {card.input_channels}")
    return card


def threshold_problem(score_threshold: float, nms_iou: float, nms_iou_unsure: float | None
                      ) -> tuple[str, str] | None:
    """The card key whose threshold is wrong and what is expected of it, or None: checked where a card is read
    and before ``binpick export`` writes one."""
    if not 0.0 < score_threshold < 1.0:
        return "score_threshold", f"expected a score between 0 and 1, got {score_threshold}"
    if not 0.0 < nms_iou <= 1.0:
        return "nms_iou", f"expected an IoU in (0, 1], got {nms_iou}"
    if nms_iou_unsure is not None and not nms_iou <= nms_iou_unsure <= 1.0:
        return "nms_iou_unsure", f"expected an IoU from nms_iou ({nms_iou}) to 1, got {nms_iou_unsure}"
    return None


def write_card(card: ModelCard, path: str | Path) -> None:
    """Write a card atomically."""
    write_json_atomic(path, card.to_json())
