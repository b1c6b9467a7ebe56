"""Camera hardware-abstraction layer: a :class:`Frame` type, the :class:`Camera` interface and its backends."""

from daemon.camera.base import Camera, CameraDisconnected, CameraError, Frame

__all__ = ["Camera", "CameraDisconnected", "CameraError", "Frame"]
