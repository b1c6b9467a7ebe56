"""A recording opened for labelling: each frame's ROI as the daemon sees it, the boxes to start from, and the save.

A frame's ROI, and the boxes a model pre-fills where the frame has no labels yet, come from one run of the
daemon's own perception on it (:class:`daemon.perception.Perception`), kept per frame. A save is checked whole
(:func:`tools.labels.label_objects.parse_objects`), posed on the frame's depth, and written atomically into the
frame's JSON with every other key as it was; a refused save leaves the file untouched.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from daemon.atomic import write_json_atomic
from daemon.markers import RoiView
from daemon.perception import Perception
from daemon.recording import Recording, RecordingError
from tools.labels.label_objects import SaveError, box_poses, labelled_objects, parse_objects


@dataclass(frozen=True)
class FrameView:
    """What the perception found in one frame: where its ROI is, the ROI image (PNG) and the model's boxes."""

    view: RoiView | None
    roi_png: bytes | None
    boxes: np.ndarray
    """(N, 5) the model's detections in ROI px, at the daemon's operating threshold."""
    class_names: list[str]


class Labeller:
    """Labels the frames of one recording with one perception; thread-safe (one request at a time)."""

    def __init__(self, recording: Recording, perception: Perception) -> None:
        self.recording = recording
        self.perception = perception
        self.classes: list[str] = list(perception.detector.card.classes)
        self.roi_size_px = perception.size
        self._views: dict[int, FrameView] = {}
        self._lock = threading.Lock()

    def frames(self) -> list[dict[str, Any]]:
        """Every frame's index and whether it has labels (``objects``) yet."""
        with self._lock:
            return [{"index": i, "labelled": "objects" in self._raw_meta(i)} for i in self.recording.indices]

    def frame(self, index: int) -> dict[str, Any]:
        """The page's view of a frame: its labels if it has them (``source`` "labels"), else the model's boxes
        ("model"); ``roi`` false (with a ``message``) where its markers cannot be resolved."""
        with self._lock:
            self._check_index(index)
            view = self._view(index)
            meta = self.recording.read_meta(index)
            if "objects" in meta:
                source, objects = "labels", [_page_object(o.to_json()) for o in meta["objects"]]
            else:
                source = "model"
                objects = [{"rbox": [round(float(v), 3) for v in b], "class": c, "difficult": False,
                            "visible_fraction": 1.0} for b, c in zip(view.boxes, view.class_names, strict=True)]
            out: dict[str, Any] = {"index": index, "source": source, "objects": objects,
                                   "roi": view.roi_png is not None}
            if view.roi_png is None:
                out["message"] = f"frame {index}: its markers cannot be resolved, so it has no ROI to label"
            return out

    def roi_png(self, index: int) -> bytes:
        """The frame's ROI image as PNG; :class:`SaveError` where it has none."""
        with self._lock:
            self._check_index(index)
            png = self._view(index).roi_png
        if png is None:
            raise SaveError(f"frame {index}: its markers cannot be resolved, so it has no ROI image")
        return png

    def save(self, index: int, payload: Any) -> list[dict[str, Any]]:
        """Check ``payload`` (:func:`parse_objects`), pose its boxes and write them as the frame's ``objects``;
        returns the objects written. Raises :class:`SaveError` (nothing written) for a save it refuses."""
        with self._lock:
            self._check_index(index)
            boxes = parse_objects(payload, self.classes, self.roi_size_px)
            view = self._view(index).view
            if view is None or view.pose is None:
                raise SaveError(f"frame {index}: its markers cannot be resolved, so its boxes cannot be posed")
            frame = self.recording.read(index)
            poses = box_poses(boxes, self.classes, self.perception, view, frame.depth, frame.K)
            objects = [o.to_json() for o in labelled_objects(boxes, poses)]
            meta = self._raw_meta(index)
            meta["objects"] = objects
            write_json_atomic(self.recording.frame_path(index, "json"), meta)
            return objects

    def _check_index(self, index: int) -> None:
        if index not in self.recording.indices:
            first, last = self.recording.indices[0], self.recording.indices[-1]
            raise SaveError(f"frame {index}: no such frame in {self.recording.root} (frames {first} .. {last})"
                            if self.recording.indices else f"frame {index}: {self.recording.root} has no frames")

    def _raw_meta(self, index: int) -> dict[str, Any]:
        """The frame's JSON as stored (validated first, so that a save never rewrites a broken file)."""
        self.recording.read_meta(index)
        path = self.recording.frame_path(index, "json")
        meta = json.loads(path.read_text())
        if not isinstance(meta, dict):  # read_meta checked it; kept for the type checker
            raise RecordingError(path, "expected a JSON object")
        return meta

    def _view(self, index: int) -> FrameView:
        """The frame's perception, run once."""
        if index not in self._views:
            frame = self.recording.read(index)
            result = self.perception.process(frame.color, frame.depth, frame.K, self.recording.info.camera.dist)
            png = None
            if result.roi is not None:
                ok, buf = cv2.imencode(".png", result.roi)
                png = buf.tobytes() if ok else None
            det = result.detections
            names = [self.classes[int(c) - 1] for c in det.class_ids]
            self._views[index] = FrameView(result.view, png, np.asarray(det.boxes, np.float64).reshape(-1, 5), names)
        return self._views[index]


def _page_object(obj: dict[str, Any]) -> dict[str, Any]:
    """A stored object as the page edits it: the box, class, difficult flag and visible fraction."""
    return {"rbox": obj["rbox"], "class": obj["class"], "difficult": bool(obj.get("difficult", False)),
            "visible_fraction": obj["visible_fraction"]}
