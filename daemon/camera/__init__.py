"""Camera hardware-abstraction layer: a :class:`Frame` type, the :class:`Camera` interface and its backends."""

from daemon.camera.base import Camera, CameraDisconnected, CameraError, Frame
from daemon.camera.oak import OakCamera
from daemon.camera.realsense import RealSenseCamera
from daemon.camera.replay import ReplayCamera
from daemon.config import CameraConfig

__all__ = ["Camera", "CameraDisconnected", "CameraError", "Frame", "make_camera"]


def make_camera(config: CameraConfig) -> Camera:
    """The backend ``config.backend`` selects, configured and not yet opened (the caller opens and reconnects)."""
    if config.backend == "oak":
        return OakCamera(config.oak)
    if config.backend == "realsense":
        return RealSenseCamera(config.realsense)
    r = config.replay
    return ReplayCamera(r.path, loop=r.loop, fps=r.fps)
