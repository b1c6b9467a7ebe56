"""Typed TOML configuration: every error names the file, the key and what was expected; unknown keys are errors.

Sections are dataclasses; :func:`from_mapping` walks their type hints, so adding a field to a dataclass is all
it takes to add a configuration key. Relative paths are resolved against the configuration file's folder.
Every number is checked at load: it must be finite (no NaN or infinity, in any file this module reads), and in
the range its type declares (``Annotated`` with a :mod:`daemon.constraints` rule, e.g. ``Port``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

from daemon.board import Board
from daemon.constraints import (
    Between,
    Constraint,
    Count,
    FieldError,
    IpAddress,
    NonNegative,
    Port,
    Positive,
    PositiveInt,
    Score,
)
from daemon.picking import PickRules
from daemon.pose.sizes import PartSizes
from daemon.pose.tuning import PART_LENGTH_MM, PART_THICKNESS_MM, PoseTuning
from daemon.publish.config import ModbusConfig

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


class ConfigError(ValueError):
    """A configuration problem, located by file and dotted key."""

    def __init__(self, file: str | Path, key: str, message: str) -> None:
        self.file, self.key, self.message = str(file), key, message
        super().__init__(f"{file}: {key or '<top level>'}: {message}")


@dataclass(frozen=True)
class ReplayCameraConfig:
    """A recording played back as a camera."""

    path: Path = Path("recording")
    loop: bool = True
    fps: NonNegative = 0.0
    """Pacing in frames per second; 0 plays as fast as frames are read."""


@dataclass(frozen=True)
class StreamConfig:
    """The colour stream a depth camera delivers; depth is aligned to it, so it has the same size."""

    width: PositiveInt = 640
    """Image width in pixels."""
    height: PositiveInt = 480
    """Image height in pixels."""
    fps: PositiveInt = 15
    """Frames per second the device streams at."""


@dataclass(frozen=True)
class OakCameraConfig(StreamConfig):
    """A Luxonis OAK-D (depthai 3.x): colour from CAM_A, stereo depth from CAM_B/CAM_C aligned to colour."""

    device_id: str = ""
    """Device ID (MX ID), name or IP address of the camera to open; empty opens the first one found."""
    stereo_preset: Literal["DEFAULT", "FACE", "HIGH_DETAIL", "ROBOTICS"] = "DEFAULT"
    """StereoDepth profile preset (``dai.node.StereoDepth.PresetMode``)."""
    confidence_threshold: Annotated[int, Between(-1, 255)] = -1
    """Stereo confidence threshold 0..255 (``StereoDepthConfig.setConfidenceThreshold``); -1 keeps the preset's."""


@dataclass(frozen=True)
class RealSenseCameraConfig(StreamConfig):
    """An Intel RealSense D455 (pyrealsense2): colour bgr8 and depth z16, depth aligned to colour."""

    serial: str = ""
    """Serial number of the camera to open; empty opens the first one found."""


@dataclass(frozen=True)
class CameraConfig:
    """Which camera backend to use and its settings."""

    backend: Literal["replay", "oak", "realsense"] = "replay"
    reconnect_s: tuple[Positive, Positive] = (0.5, 10.0)
    """Wait before reconnecting a lost camera: first, then doubling up to the second value (first <= second)."""
    replay: ReplayCameraConfig = field(default_factory=ReplayCameraConfig)
    oak: OakCameraConfig = field(default_factory=OakCameraConfig)
    realsense: RealSenseCameraConfig = field(default_factory=RealSenseCameraConfig)

    def __post_init__(self) -> None:
        """The backoff grows from the first wait to the second, so the first may not exceed it."""
        first, longest = self.reconnect_s
        if first > longest:
            raise FieldError("reconnect_s", f"expected the first wait <= the second, got {list(self.reconnect_s)}")


@dataclass(frozen=True)
class RoiConfig:
    """The rectified bin image the detector sees."""

    size_px: Annotated[int, Between(32)] = 300


@dataclass(frozen=True)
class DetectorConfig:
    """The rotated-box detector: an ONNX model with its card beside it."""

    model: Path = Path("../models/binpick-pens.int8.onnx")
    threads: Annotated[int, Between(1, 64)] = 2
    """Intra-op threads of ONNX Runtime, 1..64: more threads than cores only contend, and each costs memory
    (100000 keep the daemon from ever reaching READY while it grows by 1.5 GiB). 64 covers the largest edge
    machine the appliance runs on, and the limit does not depend on the machine that runs ``config check``."""
    score_threshold: Annotated[float, Between(0, 1, high_open=True)] = 0.0
    """Operating confidence threshold, 0 <= t < 1; 0 uses the model card's."""
    nms_iou: Score = 0.0
    """Rotated-NMS IoU threshold, 0..1; 0 uses the model card's."""
    nms_iou_unsure: Score = 0.0
    """Rotated-NMS IoU threshold for boxes at or below the card's operating threshold (matters only with a lower
    ``score_threshold``); 0 uses the model card's."""
    second_stage: bool = True
    """Re-box each detection with the model card's second stage, where the card has one (about 1 ms a cycle)."""


@dataclass(frozen=True)
class PoseConfig:
    """How detections become 3D pick poses."""

    method: Literal["metric", "paper"] = "metric"
    part_top_height_mm: NonNegative = 20.0
    """Height of a part's top above the table when it lies on the bin floor: used, flagged low-confidence,
    where the depth over a part is missing."""
    part_thickness_mm: NonNegative = PART_THICKNESS_MM
    """The part's own height when lying (a pen: its diameter); its detected box centre is the image of its
    middle, half this below the top."""
    part_length_mm: NonNegative = PART_LENGTH_MM
    """The part's length: where one end of a part lies under another, the middle is this far from the end seen
    in the depth, half of it; 0 takes each detected box's length."""
    tuning: dict[str, PoseTuning] = field(default_factory=dict)
    """``[pose.tuning.<class>]``: the metric pose's tuning for the model's class of that name, over the model
    card's (:class:`~daemon.pose.tuning.PoseTuning`; keys left out take the defaults)."""
    classes: dict[str, PartSizes] = field(default_factory=dict)
    """``[pose.classes.<class>]``: the sizes of the model's class of that name (the keys above,
    ``grasp_offset_mm`` and ``grasp_depth_mm``, each optional), over the model card's ``parts`` and then the numbers
    above (and ``[picking.gripper] grasp_depth_mm``, else half the class's thickness: :mod:`daemon.pose.sizes`)."""


@dataclass(frozen=True)
class TriggerConfig:
    """When the pipeline runs."""

    mode: Literal["continuous", "on_demand"] = "continuous"


@dataclass(frozen=True)
class StatusConfig:
    """The read-only status page and metrics endpoint."""

    enabled: bool = True
    bind: Annotated[str, IpAddress(4)] = "127.0.0.1"
    """The IPv4 address to listen on (the server is IPv4 only): 127.0.0.1, 0.0.0.0 for all, or one interface's."""
    port: Port = 8080


@dataclass(frozen=True)
class CalibrationConfig:
    """The commissioning file (``binpick calibrate``) and the drift threshold checked every frame."""

    path: Path | None = None
    """The calibration JSON; "" (default) runs uncommissioned: no drift check, no robot frame."""
    drift_px: Positive = 3.0
    """A marker farther than this from its baseline position means the camera or board moved: DRIFT."""


@dataclass(frozen=True)
class SnapshotConfig:
    """Where and when snapshots are written."""

    dir: Path | None = None
    """Folder for snapshots; "" (default) disables them."""
    every_n_cycles: Count = 0
    """Also save every N-th cycle; 0 never."""
    on_states: tuple[str, ...] = ("DRIFT", "NO_MARKERS", "NONE_PICKABLE")
    """Save the first cycle of each of these states (state names, see docs)."""
    keep: Count = 50
    """Newest snapshots kept; older ones are deleted."""


@dataclass(frozen=True)
class RtdeConfig:
    """The UR robot over RTDE (needs the board → robot calibration) and the supervision timing."""

    enabled: bool = False
    host: str = "127.0.0.1"
    """The robot controller's address or host name."""
    timeout_s: Positive = 2.0
    """A worker that does not answer within this is killed and restarted."""
    restart_s: Positive = 2.0
    """Wait before starting a new worker after a failure."""


@dataclass(frozen=True)
class PublishConfig:
    """What every output (Modbus, RTDE) hands out."""

    max_target_age_ms: Positive = 500.0
    """A new target comes only from a READY frame at most this old (and taken after the last target's frame)."""


@dataclass(frozen=True)
class Config:
    """The whole binpick configuration file."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    board: Board = field(default_factory=Board)
    roi: RoiConfig = field(default_factory=RoiConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    picking: PickRules = field(default_factory=PickRules)
    trigger: TriggerConfig = field(default_factory=TriggerConfig)
    status: StatusConfig = field(default_factory=StatusConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    snapshots: SnapshotConfig = field(default_factory=SnapshotConfig)
    publish: PublishConfig = field(default_factory=PublishConfig)
    modbus: ModbusConfig = field(default_factory=ModbusConfig)
    rtde: RtdeConfig = field(default_factory=RtdeConfig)


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML configuration file."""
    path = Path(path)
    config = from_mapping(Config, read_toml(path), file=path, base_dir=path.parent)
    _check_board(config.board, path)
    return config


def read_toml(path: Path) -> dict[str, Any]:
    """The parsed TOML of ``path``; an unreadable or malformed file raises :class:`ConfigError` naming it."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(path, "", f"cannot read file ({e.strerror})") from e
    except UnicodeDecodeError as e:
        raise ConfigError(path, "", f"not valid TOML: not UTF-8 text (byte {e.start})") from e
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, "", f"not valid TOML: {e}") from e
    return data


def load_tagged_json(path: Path, cls: type[T], fmt: str, error: type[Exception], what: str,
                     missing_hint: str = "") -> T:
    """A JSON document with a ``format`` tag (model card, calibration) as dataclass ``cls``; every problem
    raises ``error`` naming the file (and the key)."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: {what} missing{missing_hint}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise error(f"{path}: not a readable JSON {what} ({e})") from None
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise error(f"{path}: format: expected {fmt!r}")
    try:
        return from_mapping(cls, data, file=path)
    except ConfigError as e:
        raise error(str(e)) from None


def _check_board(board: Board, file: Path) -> None:
    problems = board.problems()
    if problems:
        key, message = problems[0]
        raise ConfigError(file, f"board.{key}", message)


def from_mapping(cls: type[T], data: Any, *, file: str | Path, key: str = "", base_dir: Path | None = None) -> T:
    """Build dataclass ``cls`` from a parsed TOML/JSON mapping, checking keys and types."""
    if not isinstance(data, dict):
        raise ConfigError(file, key, f"expected a table, got {_kind(data)}")
    hints = get_type_hints(cls, include_extras=True)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{key}.{unknown[0]}" if key else unknown[0]
        raise ConfigError(file, where, f"unknown key (expected one of: {', '.join(sorted(fields))})")
    values = {
        name: _convert(hints[name], value, file=file, key=f"{key}.{name}" if key else name, base_dir=base_dir)
        for name, value in data.items()
    }
    try:
        obj = cls(**values)
    except ConfigError:
        raise
    except FieldError as e:  # a check across the section's fields, naming the one to change
        raise ConfigError(file, f"{key}.{e.field}" if key else e.field, e.message) from None
    except ValueError as e:  # the section's own consistency checks (__post_init__)
        raise ConfigError(file, key, str(e)) from None
    if base_dir is not None:  # defaults of omitted keys are relative to the configuration file too
        rebased = {name: _rebase_paths(getattr(obj, name), base_dir) for name in fields if name not in data}
        obj = dataclasses.replace(obj, **rebased)
    return obj


def _rebase_paths(value: Any, base_dir: Path) -> Any:
    if isinstance(value, Path):
        return value if value.is_absolute() else base_dir / value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.replace(value, **{f.name: _rebase_paths(getattr(value, f.name), base_dir)
                                             for f in dataclasses.fields(value) if f.init})
    return value


def _convert(tp: Any, value: Any, *, file: str | Path, key: str, base_dir: Path | None) -> Any:
    origin, args = get_origin(tp), get_args(tp)
    if tp is Any:  # free-form data (e.g. a model card's provenance), kept as parsed
        return value
    if origin is Annotated:  # a type with its rules (daemon.constraints), checked once the value has the type
        converted = _convert(args[0], value, file=file, key=key, base_dir=base_dir)
        for rule in tp.__metadata__:
            if isinstance(rule, Constraint) and (problem := rule.problem(converted)) is not None:
                raise ConfigError(file, key, problem)
        return converted
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_mapping(tp, value, file=file, key=key, base_dir=base_dir)
    if origin in (Union, types.UnionType):
        if (value is None or value == "") and type(None) in args:  # TOML has no null: "" means none
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, file=file, key=key, base_dir=base_dir)
    if origin is Literal:
        if value not in args:
            raise ConfigError(file, key, f"expected one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, f"expected true or false, got {_kind(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, f"expected an integer, got {_kind(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(file, key, f"expected a number, got {_kind(value)}")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond any float (JSON has no size limit)
            number = math.inf
        if not math.isfinite(number):  # NaN passes every range comparison, and inf is no setting either
            raise ConfigError(file, key, f"expected a finite number, got {value!r}")
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, f"expected a string, got {_kind(value)}")
        return value
    if tp is Path:
        if not isinstance(value, str):
            raise ConfigError(file, key, f"expected a path string, got {_kind(value)}")
        p = Path(value).expanduser()
        return p if p.is_absolute() or base_dir is None else (base_dir / p)
    if origin is tuple:
        variadic = len(args) == 2 and args[1] is Ellipsis  # tuple[X, ...]: any number of X
        if not isinstance(value, list | tuple):
            count = "" if variadic else f" of {len(args)}"
            raise ConfigError(file, key, f"expected an array{count}, got {_kind(value)}")
        if variadic:
            return tuple(_convert(args[0], v, file=file, key=f"{key}[{i}]", base_dir=base_dir)
                         for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(file, key, f"expected an array of {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, file=file, key=f"{key}[{i}]", base_dir=base_dir)
                     for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(file, key, f"expected an array, got {_kind(value)}")
        return [_convert(args[0], v, file=file, key=f"{key}[{i}]", base_dir=base_dir) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"expected a table, got {_kind(value)}")
        out = {}
        for k, v in value.items():
            if args[0] is int:
                try:
                    kk: Any = int(k)
                except ValueError:
                    raise ConfigError(file, f"{key}.{k}", "expected an integer key") from None
            else:
                kk = k
            out[kk] = _convert(args[1], v, file=file, key=f"{key}.{k}", base_dir=base_dir)
        return out
    raise TypeError(f"config type {tp!r} at {key} is not supported")  # a programming error, not user input


def _kind(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "an array",
            dict: "a table"}.get(type(value), type(value).__name__)
