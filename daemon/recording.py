"""Recording / dataset directories, format ``binpick-recording/1`` (FORMATS.md §2): validated reader, atomic writer.

A frame counts as written once its ``NNNNNN.json`` exists; colour and depth are renamed into place before it,
so an interrupted recording never leaves a frame that reads back half-written.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from daemon.atomic import write_json_atomic, write_png_atomic
from daemon.board import Board
from daemon.config import ConfigError, from_mapping

FORMAT = "binpick-recording/1"
_FRAME_JSON = re.compile(r"^(\d{6})\.json$")


class RecordingError(ValueError):
    """A malformed or unreadable recording; the message names the offending file."""

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = str(path)
        super().__init__(f"{path}: {message}")


@dataclass(frozen=True)
class CameraInfo:
    """Intrinsics of the colour camera; depth is pixel-aligned to it."""

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    depth_unit_mm: float = 1.0

    def to_json(self) -> dict[str, Any]:
        return {"width": self.width, "height": self.height, "K": np.asarray(self.K, float).tolist(),
                "dist": np.asarray(self.dist, float).tolist(), "depth_unit_mm": self.depth_unit_mm}


@dataclass(frozen=True)
class RecordingInfo:
    """The contents of ``recording.json``."""

    source: str
    camera: CameraInfo
    board: Board
    roi_size_px: int = 300

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "source": self.source, "camera": self.camera.to_json(),
                "board": self.board.to_json(), "roi": {"size_px": self.roi_size_px}}


@dataclass(frozen=True)
class GroundTruthObject:
    """One labelled object of a frame (FORMATS.md §2)."""

    rbox: tuple[float, float, float, float, float]
    position_mm: tuple[float, float, float] | None = None
    yaw_deg: float | None = None
    visible_fraction: float = 1.0
    class_name: str = "pen"
    tilt_deg: float | None = None
    """The long axis's angle above the table, in (−90, 90), positive when it rises toward ``yaw_deg``'s direction
    (optional: None where not labelled)."""
    marked_difficult: bool = False
    """Marked difficult by whoever labelled it (``"difficult": true``), whatever its visible fraction."""

    @property
    def difficult(self) -> bool:
        """PASCAL VOC 'difficult': less than half of the object is visible, or marked so by its labeller."""
        return self.marked_difficult or self.visible_fraction < 0.5

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rbox": [round(float(v), 3) for v in self.rbox]}
        if self.position_mm is not None:
            out["position_mm"] = [round(float(v), 3) for v in self.position_mm]
        if self.yaw_deg is not None:
            out["yaw_deg"] = round(float(self.yaw_deg), 3)
        if self.tilt_deg is not None:
            out["tilt_deg"] = round(float(self.tilt_deg), 3)
        out["visible_fraction"] = round(float(self.visible_fraction), 4)
        out["class"] = self.class_name
        if self.marked_difficult:
            out["difficult"] = True
        return out


@dataclass
class RecordedFrame:
    """One frame as stored: images, metadata and (when known) ground truth."""

    index: int
    color: np.ndarray
    depth: np.ndarray
    timestamp_s: float
    K: np.ndarray
    objects: list[GroundTruthObject] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RecordingError(path, "file missing") from None
    except json.JSONDecodeError as e:
        raise RecordingError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise RecordingError(path, f"cannot read ({e})") from None


def _matrix(value: Any, shape: tuple[int, ...], path: Path, key: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RecordingError(path, f"{key}: expected numbers of shape {shape}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise RecordingError(path, f"{key}: expected finite numbers of shape {shape}, got shape {arr.shape}")
    return arr


def parse_recording_info(data: Any, path: Path) -> RecordingInfo:
    """Validate a parsed ``recording.json``."""
    if not isinstance(data, dict):
        raise RecordingError(path, "expected a JSON object")
    if data.get("format") != FORMAT:
        raise RecordingError(path, f"format: expected {FORMAT!r}, got {data.get('format')!r}")
    cam = data.get("camera")
    if not isinstance(cam, dict):
        raise RecordingError(path, "camera: missing or not an object")
    try:
        width, height = int(cam["width"]), int(cam["height"])
    except (KeyError, TypeError, ValueError, OverflowError):
        raise RecordingError(path, "camera.width/height: expected integers") from None
    if width <= 0 or height <= 0:
        raise RecordingError(path, f"camera.width/height: expected positive sizes, got {width}x{height}")
    K = _matrix(cam.get("K"), (3, 3), path, "camera.K")
    dist = _matrix(cam.get("dist", [0.0] * 5), (5,), path, "camera.dist")
    unit = cam.get("depth_unit_mm", 1.0)
    if not isinstance(unit, int | float) or unit <= 0:
        raise RecordingError(path, "camera.depth_unit_mm: expected a positive number")
    try:
        board = from_mapping(Board, data.get("board"), file=path, key="board")
    except ConfigError as e:
        raise RecordingError(path, f"{e.key}: {e.message}") from None
    problems = board.problems()
    if problems:
        key, message = problems[0]
        raise RecordingError(path, f"board.{key}: {message}")
    roi = data.get("roi", {"size_px": 300})
    size = roi.get("size_px") if isinstance(roi, dict) else None
    if not isinstance(size, int) or size < 32:
        raise RecordingError(path, "roi.size_px: expected an integer >= 32")
    return RecordingInfo(source=str(data.get("source", "unknown")),
                         camera=CameraInfo(width, height, K, dist, float(unit)), board=board, roi_size_px=size)


def _parse_objects(value: Any, path: Path) -> list[GroundTruthObject]:
    if not isinstance(value, list):
        raise RecordingError(path, "objects: expected an array")
    out = []
    for i, o in enumerate(value):
        where = f"objects[{i}]"
        if not isinstance(o, dict) or "rbox" not in o:
            raise RecordingError(path, f"{where}: expected an object with an 'rbox'")
        rbox = _matrix(o["rbox"], (5,), path, f"{where}.rbox")
        pos = _matrix(o["position_mm"], (3,), path, f"{where}.position_mm") if "position_mm" in o else None
        yaw = o.get("yaw_deg")
        if yaw is not None and not isinstance(yaw, int | float):
            raise RecordingError(path, f"{where}.yaw_deg: expected a number")
        vis = o.get("visible_fraction", 1.0)
        if not isinstance(vis, int | float) or not 0.0 <= vis <= 1.0:
            raise RecordingError(path, f"{where}.visible_fraction: expected a number in [0, 1]")
        tilt = o.get("tilt_deg")
        if tilt is not None and (isinstance(tilt, bool) or not isinstance(tilt, int | float) or not -90 < tilt < 90):
            raise RecordingError(path, f"{where}.tilt_deg: expected a number in (-90, 90)")
        marked = o.get("difficult", False)
        if not isinstance(marked, bool):
            raise RecordingError(path, f"{where}.difficult: expected true or false")
        out.append(GroundTruthObject(tuple(rbox.tolist()), None if pos is None else tuple(pos.tolist()),
                                     None if yaw is None else float(yaw), float(vis), str(o.get("class", "pen")),
                                     None if tilt is None else float(tilt), marked))
    return out


class Recording:
    """Read access to a recording directory; every problem raises :class:`RecordingError` naming the file."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise RecordingError(self.root, "not a directory")
        meta = self.root / "recording.json"
        self.info = parse_recording_info(_read_json(meta), meta)
        frames_dir = self.root / "frames"
        if not frames_dir.is_dir():
            raise RecordingError(frames_dir, "folder missing")
        self.indices = sorted(int(m.group(1)) for p in frames_dir.iterdir() if (m := _FRAME_JSON.match(p.name)))

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[RecordedFrame]:
        for i in self.indices:
            yield self.read(i)

    def frame_path(self, index: int, suffix: str) -> Path:
        """Path of a frame file, ``suffix`` one of ``color.png``, ``depth.png``, ``json``."""
        return self.root / "frames" / f"{index:06d}.{suffix}"

    def read_meta(self, index: int) -> dict[str, Any]:
        """The frame's JSON metadata, validated."""
        path = self.frame_path(index, "json")
        meta = _read_json(path)
        if not isinstance(meta, dict):
            raise RecordingError(path, "expected a JSON object")
        ts = meta.get("timestamp_s", 0.0)
        if not isinstance(ts, int | float):
            raise RecordingError(path, "timestamp_s: expected a number")
        if "K" in meta:
            meta["K"] = _matrix(meta["K"], (3, 3), path, "K")
        if "objects" in meta:
            meta["objects"] = _parse_objects(meta["objects"], path)
        return meta

    def read(self, index: int) -> RecordedFrame:
        """Load and validate frame ``index``."""
        meta = self.read_meta(index)
        cam = self.info.camera
        color = self._image(self.frame_path(index, "color.png"), np.uint8, 3)
        depth = self._image(self.frame_path(index, "depth.png"), np.uint16, 1)
        for path, img in ((self.frame_path(index, "color.png"), color), (self.frame_path(index, "depth.png"), depth)):
            if img.shape[:2] != (cam.height, cam.width):
                raise RecordingError(path, f"size {img.shape[1]}x{img.shape[0]} does not match recording.json "
                                           f"camera {cam.width}x{cam.height}")
        K = meta.pop("K", cam.K)
        objects = meta.pop("objects", None)
        return RecordedFrame(index, color, depth, float(meta.pop("timestamp_s", 0.0)), K, objects, meta)

    @staticmethod
    def _image(path: Path, dtype: type, channels: int) -> np.ndarray:
        try:
            raw = np.fromfile(path, dtype=np.uint8)
        except OSError as e:  # missing, or removed/unreadable between listing and reading
            raise RecordingError(path, "file missing" if not path.exists() else f"unreadable ({e})") from None
        img = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
        if img is None:
            raise RecordingError(path, "not a readable PNG image")
        if img.dtype != dtype:
            bits = 8 * np.dtype(dtype).itemsize
            raise RecordingError(path, f"expected {bits}-bit samples, got {img.dtype}")
        got = 1 if img.ndim == 2 else img.shape[2]
        if got != channels:
            raise RecordingError(path, f"expected {channels} channel(s), got {got}")
        return img


class RecordingWriter:
    """Writes a recording directory frame by frame; every file is written atomically."""

    def __init__(self, root: str | Path, info: RecordingInfo) -> None:
        self.root = Path(root)
        self.info = info
        (self.root / "frames").mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.root / "recording.json", info.to_json())

    @classmethod
    def existing(cls, root: str | Path, info: RecordingInfo) -> RecordingWriter:
        """A writer adding frames to a recording whose recording.json is already written (parallel writers)."""
        writer = cls.__new__(cls)
        writer.root, writer.info = Path(root), info
        return writer

    def write(self, index: int, color: np.ndarray, depth: np.ndarray, *, timestamp_s: float,
              K: np.ndarray | None = None, objects: list[GroundTruthObject] | None = None,
              extra: dict[str, Any] | None = None) -> None:
        """Write frame ``index``: colour (BGR uint8), depth (uint16, depth units), metadata last."""
        cam = self.info.camera
        if color.shape != (cam.height, cam.width, 3) or color.dtype != np.uint8:
            raise ValueError(f"colour must be uint8 {cam.height}x{cam.width}x3, got {color.dtype} {color.shape}")
        if depth.shape != (cam.height, cam.width) or depth.dtype != np.uint16:
            raise ValueError(f"depth must be uint16 {cam.height}x{cam.width}, got {depth.dtype} {depth.shape}")
        base = self.root / "frames" / f"{index:06d}"
        write_png_atomic(f"{base}.color.png", color)
        write_png_atomic(f"{base}.depth.png", depth)
        meta: dict[str, Any] = {"timestamp_s": float(timestamp_s)}
        if K is not None:
            meta["K"] = np.asarray(K, float).tolist()
        if objects is not None:
            meta["objects"] = [o.to_json() for o in objects]
        meta.update(extra or {})
        write_json_atomic(f"{base}.json", meta)
