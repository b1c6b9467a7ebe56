"""A fake ``depthai`` 3.x and the synthetic frames it delivers, for the camera backends' tests without a device.

The fake has the classes and methods the OAK-D backend calls; it records how the backend wired the pipeline
and plays a script of frames (or the errors a real device raises).
"""

from __future__ import annotations

import time
from datetime import timedelta
from types import SimpleNamespace
from typing import Any

import numpy as np

W, H = 32, 24
K = [[30.0, 0.0, 15.5], [0.0, 31.0, 11.5], [0.0, 0.0, 1.0]]
OAK_DIST = [-0.1, 0.02, 0.001, -0.002, 0.003] + [0.0] * 9
"""A colour lens's 14 OpenCV coefficients, as depthai's ``getDistortionCoefficients`` gives them."""


def color_image(i: int) -> np.ndarray:
    """Frame i's colour: value 10·i in every pixel, so a delivered frame tells which one it was."""
    return np.full((H, W, 3), 10 * i, np.uint8)


def depth_image(value: int, shape: tuple[int, int] = (H, W)) -> np.ndarray:
    depth = np.full(shape, value, np.uint16)
    depth[0, 0] = 0  # an invalid pixel
    return depth


# --- a fake depthai 3.x ------------------------------------------------------------------------------------------

class FakeQueueException(Exception):
    """Stands in for ``dai.MessageQueue.QueueException`` (pybind11 derives it from Exception)."""


class FakeImgFrame:
    """``dai.ImgFrame``: image data, the intrinsics and distortion of its transformation, a steady-clock
    timestamp."""

    def __init__(self, data: np.ndarray, K: list[list[float]] = K) -> None:
        self.data, self.K, self.dist, self.model = data, K, OAK_DIST, "Perspective"
        self.timestamp = timedelta(seconds=time.monotonic())

    def getCvFrame(self) -> np.ndarray:
        return self.data

    def getFrame(self) -> np.ndarray:
        return self.data

    def getTransformation(self) -> SimpleNamespace:
        return SimpleNamespace(getIntrinsicMatrix=lambda: self.K, getDistortionCoefficients=lambda: self.dist,
                               getDistortionModel=lambda: self.model)

    def getTimestamp(self) -> timedelta:
        return self.timestamp


class FakeMessageGroup:
    """``dai.MessageGroup``: what a Sync node emits."""

    def __init__(self, **messages: FakeImgFrame) -> None:
        self.messages = messages

    def getMessageNames(self) -> list[str]:
        return list(self.messages)

    def __getitem__(self, name: str) -> FakeImgFrame:
        return self.messages[name]


def oak_group(i: int, *, depth: bool = True, depth_shape: tuple[int, int] = (H, W)) -> FakeMessageGroup:
    """A synced colour + depth pair, frame i (depth 1000 + i mm)."""
    messages = {"color": FakeImgFrame(color_image(i))}
    if depth:
        messages["depth"] = FakeImgFrame(depth_image(1000 + i, depth_shape))
    return FakeMessageGroup(**messages)


class FakeQueue:
    """``dai.MessageQueue``: each ``get`` takes the next scripted item (a group, None = timed out, or an error)."""

    def __init__(self, script: list[Any]) -> None:
        self.script = list(script)
        self.timeouts: list[timedelta] = []

    def get(self, timeout: timedelta) -> Any:
        self.timeouts.append(timeout)
        item = self.script.pop(0) if self.script else None
        if isinstance(item, BaseException):
            raise item
        return item


def fake_depthai(script: list[Any], *, devices: int = 1, start_error: Exception | None = None) -> Any:
    """A fake ``depthai`` module whose Sync queue plays ``script``; ``state`` records what the backend did."""
    state = SimpleNamespace(opened=[], closed=0, pipelines=[], queue=FakeQueue(script), lost=False)

    class Device:
        def __init__(self, info: Any = None) -> None:
            if len(state.opened) >= devices:
                raise RuntimeError("No available devices")
            state.opened.append(info)

        def close(self) -> None:
            state.closed += 1

    class DeviceInfo:
        def __init__(self, device_id: str) -> None:
            self.device_id = device_id

    class Output:
        def __init__(self, **request: Any) -> None:
            self.request, self.links = request, []

        def link(self, target: Any) -> None:
            self.links.append(target)

        def createOutputQueue(self, maxSize: int, blocking: bool) -> FakeQueue:
            state.queue_args = (maxSize, blocking)
            return state.queue

    class Camera:
        def build(self, socket: str) -> Camera:
            self.socket, self.outputs = socket, []
            return self

        def requestOutput(self, size: tuple[int, int], type: Any = None, fps: float | None = None) -> Output:
            out = Output(size=size, type=type, fps=fps)
            self.outputs.append(out)
            return out

    class StereoDepth:
        PresetMode = SimpleNamespace(DEFAULT="DEFAULT", FACE="FACE", HIGH_DETAIL="HIGH_DETAIL", ROBOTICS="ROBOTICS")

        def __init__(self) -> None:
            self.left, self.right, self.inputAlignTo = "stereo.left", "stereo.right", "stereo.inputAlignTo"
            self.depth, self.preset, self.confidence = Output(), None, None
            self.initialConfig = SimpleNamespace(setConfidenceThreshold=lambda v: setattr(self, "confidence", v))

        def setDefaultProfilePreset(self, preset: str) -> None:
            self.preset = preset

    class Sync:
        def __init__(self) -> None:
            self.inputs = {"color": "sync.color", "depth": "sync.depth"}
            self.out, self.threshold = Output(), None

        def setSyncThreshold(self, threshold: timedelta) -> None:
            self.threshold = threshold

    class Pipeline:
        def __init__(self, device: Device) -> None:
            self.device, self.nodes, self.running, self.stopped = device, [], False, False
            state.pipelines.append(self)

        def create(self, cls: type) -> Any:
            node = cls()
            self.nodes.append(node)
            return node

        def start(self) -> None:
            if start_error is not None:
                raise start_error
            self.running = True

        def stop(self) -> None:
            if state.lost:
                raise RuntimeError("X_LINK_ERROR")
            self.running, self.stopped = False, True

        def isRunning(self) -> bool:
            return self.running and not state.lost

        def node(self, cls: type) -> list[Any]:
            return [n for n in self.nodes if isinstance(n, cls)]

    return SimpleNamespace(
        Device=Device, DeviceInfo=DeviceInfo, Pipeline=Pipeline,
        node=SimpleNamespace(Camera=Camera, StereoDepth=StereoDepth, Sync=Sync),
        CameraBoardSocket=SimpleNamespace(CAM_A="CAM_A", CAM_B="CAM_B", CAM_C="CAM_C"),
        ImgFrame=SimpleNamespace(Type=SimpleNamespace(BGR888i="BGR888i")),
        MessageQueue=SimpleNamespace(QueueException=FakeQueueException),
        CameraModel=SimpleNamespace(Perspective="Perspective", Fisheye="Fisheye"),
        state=state,
    )
