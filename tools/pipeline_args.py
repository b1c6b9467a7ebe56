"""The detector options of the CLIs that run the daemon's pipeline (``binpick eval``, ``binpick bench``), and the
configuration they give: ``--config`` (or the built-in defaults) with those options in place of its
``[detector]`` keys, each option checked by the rule of its key, so that what the tools measure is what the
daemon runs (``Perception.from_config``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path

from daemon.config import Config, ConfigError, DetectorConfig, RoiConfig, from_mapping, load_config
from daemon.detect.model_card import ModelError, card_path, load_card
from daemon.recording import RecordingError

DEFAULT_MODEL = Path("models/binpick-pens.int8.onnx")
STARTUP_ERRORS = (ConfigError, ModelError, RecordingError)
"""What opening the pipeline on a recording can raise (:func:`startup_failure` says it)."""


def detector_setting(key: str) -> Callable[[str], float]:
    """An argparse ``type``: a number for ``[detector] key``, refused as the configuration refuses it."""

    def parse(text: str) -> float:
        try:
            value: float = int(text)
        except ValueError:
            try:
                value = float(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        try:
            return getattr(from_mapping(DetectorConfig, {key: value}, file="command line"), key)
        except ConfigError as e:
            raise argparse.ArgumentTypeError(e.message) from None

    return parse


def add_arguments(parser: argparse.ArgumentParser, config_help: str, *, score_threshold: float | None = None,
                  score_help: str = "default: the configuration's, else the model card's operating threshold"
                  ) -> None:
    """``--config`` and the detector options: ``--model``, ``--threads``, ``--no-second-stage``,
    ``--score-threshold`` (default ``score_threshold``, described by ``score_help``), ``--nms-iou`` and
    ``--nms-iou-unsure``."""
    parser.add_argument("--config", help=config_help)
    parser.add_argument("--model", type=Path, help=f"ONNX model with its card (default: the configuration's "
                                                   f"[detector] model, or {DEFAULT_MODEL} without --config)")
    parser.add_argument("--threads", type=detector_setting("threads"), default=2,
                        help="ONNX Runtime intra-op threads (1 .. 64, as [detector] threads; default 2)")
    parser.add_argument("--no-second-stage", action="store_true", help="leave out the card's second stage (re-boxing)")
    parser.add_argument("--score-threshold", type=detector_setting("score_threshold"), default=score_threshold,
                        help=f"keep detections above this score, 0 <= t < 1 ({score_help})")
    parser.add_argument("--nms-iou", type=detector_setting("nms_iou"),
                        help="rotated-NMS IoU threshold, 0 .. 1 (default: the configuration's, else the model card's)")
    parser.add_argument("--nms-iou-unsure", type=detector_setting("nms_iou_unsure"),
                        help="rotated-NMS IoU threshold at or below the card's operating threshold, 0 .. 1 "
                             "(default: the configuration's, else the card's)")


def configured(args: argparse.Namespace) -> Config:
    """``--config``, or the built-in defaults with ``--model`` (their ``[roi]`` then the model's input size), as
    the daemon would run it. Raises ``ConfigError``, ``ModelError``."""
    if args.config:
        return load_config(args.config)
    model = args.model or DEFAULT_MODEL
    roi = RoiConfig(size_px=load_card(card_path(model)).input_size_px) if model.is_file() else RoiConfig()
    return Config(roi=roi, detector=DetectorConfig(model=model))  # a missing model is reported by its loading


def with_options(config: Config, args: argparse.Namespace) -> Config:
    """``config`` with the command line's detector options in place of its ``[detector]`` keys."""
    d = config.detector
    thresholds = {k: getattr(args, k) for k in ("score_threshold", "nms_iou", "nms_iou_unsure")}
    d = dataclasses.replace(d, model=args.model or d.model, threads=args.threads,
                            second_stage=d.second_stage and not args.no_second_stage,
                            **{k: v for k, v in thresholds.items() if v is not None})
    return dataclasses.replace(config, detector=d)


def startup_failure(e: Exception) -> int:
    """Print a start-up error; the exit status: 2 for a bad configuration, 1 for a model or recording that
    cannot be used."""
    print(f"error: {e}", file=sys.stderr)
    return 2 if isinstance(e, ConfigError) else 1
