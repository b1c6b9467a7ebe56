"""The OAK-D (depthai 3.x) and RealSense (pyrealsense2) backends, against fake libraries, and the camera factory.

Neither library can run without its device, so each test hands the backend a small fake of the library: the
classes and methods the backend calls, recording how it wired the pipeline and returning synthetic frames
(or raising the errors a real device raises) from a script.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from datetime import timedelta
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from helpers.fake_cameras import (
    OAK_DIST,
    FakeImgFrame,
    FakeMessageGroup,
    FakeQueueException,
    H,
    K,
    W,
    color_image,
    depth_image,
    fake_depthai,
    oak_group,
)

from daemon.camera import CameraDisconnected, CameraError, make_camera
from daemon.camera.oak import STEREO_SIZE, OakCamera
from daemon.camera.realsense import RealSenseCamera, forward_from_inverse
from daemon.camera.replay import ReplayCamera
from daemon.config import CameraConfig, ConfigError, OakCameraConfig, RealSenseCameraConfig, load_config


def oak(script: list[Any], config: OakCameraConfig | None = None, **fake: Any) -> tuple[OakCamera, Any]:
    dai = fake_depthai(script, **fake)
    return OakCamera(config or OakCameraConfig(width=W, height=H, fps=10), dai=dai), dai


# --- OAK-D ---------------------------------------------------------------------------------------------------------

def test_oak_delivers_aligned_frames_with_K_from_each_frame() -> None:
    other_K = [[40.0, 0.0, 16.0], [0.0, 40.0, 12.0], [0.0, 0.0, 1.0]]
    second = oak_group(2)
    second.messages["color"].K = other_K  # K follows the frame (a crop changes it)
    cam, _ = oak([oak_group(1), second])
    with cam:
        before = time.time()
        a, b = cam.read(), cam.read()
    assert a.color.dtype == np.uint8 and a.color.shape == (H, W, 3) and a.color[0, 0, 0] == 10
    assert a.depth.dtype == np.uint16 and a.depth.shape == (H, W)
    assert a.depth[0, 0] == 0 and a.depth[1, 1] == 1001  # mm as delivered, 0 stays invalid
    np.testing.assert_array_equal(a.K, K)
    np.testing.assert_array_equal(b.K, other_K)
    assert a.K.dtype == np.float64
    assert (a.sequence, b.sequence) == (1, 2)
    assert before - 1.0 < a.timestamp_s <= time.time()  # the steady-clock capture time, as wall-clock time


def test_oak_frames_carry_the_lens_distortion_of_each_frame() -> None:
    undistorted = oak_group(2)
    undistorted.messages["color"].dist = [0.0] * 14  # the device undistorted this output
    cam, _ = oak([oak_group(1), undistorted])
    with cam:
        a, b = cam.read(), cam.read()
    np.testing.assert_array_equal(a.dist, OAK_DIST)
    assert a.dist is not None and a.dist.dtype == np.float64
    np.testing.assert_array_equal(b.dist, np.zeros(14))


def test_oak_fisheye_colour_camera_is_an_error() -> None:
    fisheye = oak_group(1)
    fisheye.messages["color"].model = "Fisheye"
    cam, _ = oak([fisheye])
    with cam, pytest.raises(CameraError, match="Fisheye"):
        cam.read()


def test_oak_pipeline_wiring() -> None:
    config = OakCameraConfig(width=W, height=H, fps=12, stereo_preset="ROBOTICS", confidence_threshold=200)
    cam, dai = oak([], config)
    cam.open()
    pipeline = dai.state.pipelines[0]
    rgb, left, right = pipeline.node(dai.node.Camera)
    (stereo,), (sync,) = pipeline.node(dai.node.StereoDepth), pipeline.node(dai.node.Sync)
    assert (rgb.socket, left.socket, right.socket) == ("CAM_A", "CAM_B", "CAM_C")
    (color,) = rgb.outputs
    assert color.request == {"size": (W, H), "type": "BGR888i", "fps": 12}
    assert color.links == ["stereo.inputAlignTo", "sync.color"]  # depth aligned to this very output
    assert left.outputs[0].request["size"] == right.outputs[0].request["size"] == STEREO_SIZE
    assert left.outputs[0].links == ["stereo.left"] and right.outputs[0].links == ["stereo.right"]
    assert stereo.depth.links == ["sync.depth"]
    assert (stereo.preset, stereo.confidence) == ("ROBOTICS", 200)
    assert sync.threshold == timedelta(seconds=0.5 / 12)
    assert dai.state.queue_args == (2, False)
    assert pipeline.running and dai.state.opened == [None]
    cam.close()


def test_oak_confidence_minus_one_keeps_the_preset() -> None:
    cam, dai = oak([])
    cam.open()
    (stereo,) = dai.state.pipelines[0].node(dai.node.StereoDepth)
    assert (stereo.preset, stereo.confidence) == ("DEFAULT", None)
    cam.close()


def test_oak_opens_the_configured_device() -> None:
    cam, dai = oak([], OakCameraConfig(device_id="18443010D1"))
    cam.open()
    assert [info.device_id for info in dai.state.opened] == ["18443010D1"]
    cam.close()


def test_oak_read_waits_at_most_the_timeout() -> None:
    cam, dai = oak([oak_group(1)])
    with cam:
        cam.read(timeout_s=0.25)
        with pytest.raises(CameraDisconnected, match=r"no frame within 0\.05 s"):
            cam.read(timeout_s=0.05)  # the queue timed out (None)
    assert dai.state.queue.timeouts == [timedelta(seconds=0.25), timedelta(seconds=0.05)]


def test_oak_missing_depth_is_all_zero() -> None:
    cam, _ = oak([oak_group(1, depth=False)])
    with cam:
        frame = cam.read()
    assert frame.depth.shape == (H, W) and frame.depth.dtype == np.uint16 and not frame.depth.any()
    assert frame.color[0, 0, 0] == 10


def test_oak_unaligned_depth_is_an_error() -> None:
    cam, _ = oak([oak_group(1, depth_shape=(20, 32))])
    with cam, pytest.raises(CameraError, match="oak: unusable frame: depth must be uint16 24x32"):
        cam.read()


def test_oak_group_without_colour_is_an_error() -> None:
    cam, _ = oak([FakeMessageGroup(depth=FakeImgFrame(depth_image(5)))])
    with cam, pytest.raises(CameraError, match="without a colour frame"):
        cam.read()


@pytest.mark.parametrize("error", [FakeQueueException("queue closed"), RuntimeError("X_LINK_ERROR")])
def test_oak_queue_error_is_a_disconnect(error: Exception) -> None:
    cam, _ = oak([oak_group(1), error])
    with cam:
        cam.read()
        with pytest.raises(CameraDisconnected, match=rf"^oak: device lost \({error}\)$"):
            cam.read()


def test_oak_stopped_pipeline_is_a_disconnect() -> None:
    cam, dai = oak([oak_group(1), oak_group(2)])
    with cam:
        cam.read()
        dai.state.lost = True
        with pytest.raises(CameraDisconnected, match=r"^oak: the pipeline stopped \(device lost\?\)$"):
            cam.read()
    assert dai.state.closed == 1  # released although stop() failed on the lost device


def test_oak_close_is_idempotent_and_reopen_reconnects() -> None:
    cam, dai = oak([oak_group(1), oak_group(2)], devices=2)
    cam.close()  # never opened
    cam.open()
    cam.read()
    cam.close()
    cam.close()
    assert dai.state.pipelines[0].stopped and dai.state.closed == 1
    with pytest.raises(CameraError, match="not open"):
        cam.read()
    cam.open()  # the daemon's reconnect: a new device and pipeline
    assert cam.read().sequence == 2  # sequence numbers keep increasing across reconnects
    cam.close()
    assert len(dai.state.pipelines) == 2 and dai.state.closed == 2


def test_oak_no_device_is_a_clear_error() -> None:
    cam, _ = oak([], devices=0)
    with pytest.raises(CameraError, match=r"oak: cannot open any device \(No available devices\)"):
        cam.open()
    cam.close()


def test_oak_pipeline_start_failure_releases_the_device() -> None:
    cam, dai = oak([], start_error=RuntimeError("Pipeline is host only"))
    with pytest.raises(CameraError, match="oak: cannot start the pipeline"):
        cam.open()
    assert dai.state.closed == 1


def test_oak_without_depthai_installed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "depthai", None)  # makes `import depthai` raise ImportError
    with pytest.raises(CameraError, match=r"depthai is not installed .*pip install 'binpick\[oak\]'"):
        OakCamera().open()


def test_oak_imports_depthai_when_not_given(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "depthai", fake_depthai([oak_group(3)]))
    with OakCamera(OakCameraConfig(width=W, height=H)) as cam:
        assert cam.read().color[0, 0, 0] == 30


# --- a fake pyrealsense2 -------------------------------------------------------------------------------------------

class FakeRsFrame:
    """``rs.frame`` (colour or depth): data, a timestamp in ms and its domain; falsy when empty."""

    def __init__(self, data: np.ndarray | None, timestamp_ms: float = 0.0, domain: str = "global_time") -> None:
        self.data, self.timestamp_ms, self.domain = data, timestamp_ms, domain

    def __bool__(self) -> bool:
        return self.data is not None

    def get_data(self) -> np.ndarray:
        assert self.data is not None
        return self.data

    def get_timestamp(self) -> float:
        return self.timestamp_ms

    def get_frame_timestamp_domain(self) -> str:
        return self.domain


class FakeFrameset:
    """``rs.composite_frame`` as ``wait_for_frames`` returns it; ``aligned`` once ``rs.align`` processed it."""

    def __init__(self, color: FakeRsFrame, depth: FakeRsFrame, aligned_depth: FakeRsFrame | None = None) -> None:
        self.color, self.depth, self.aligned_depth = color, depth, aligned_depth

    def get_color_frame(self) -> FakeRsFrame:
        return self.color

    def get_depth_frame(self) -> FakeRsFrame:
        return self.depth


def rs_frames(i: int, raw_depth: int = 1000, *, depth: bool = True, domain: str = "global_time") -> FakeFrameset:
    """Frame i: depth unaligned at another size; ``rs.align`` yields it at colour size (value ``raw_depth``)."""
    color = FakeRsFrame(color_image(i), timestamp_ms=1.7e12 + 100.0 * i, domain=domain)
    unaligned = FakeRsFrame(depth_image(raw_depth, (H // 2, W // 2)) if depth else None)
    aligned = FakeRsFrame(depth_image(raw_depth) if depth else None)
    return FakeFrameset(color, unaligned, aligned)


def fake_realsense(script: list[Any], *, depth_scale: float = 0.001, start_error: Exception | None = None,
                   stopped: Callable[[], bool] = lambda: False,
                   distortion: tuple[str, Sequence[float]] = ("brown_conrady", [0.0] * 5)) -> Any:
    """A fake ``pyrealsense2`` whose pipeline plays ``script``; ``state`` records what the backend did."""
    state = SimpleNamespace(streams=[], serial=None, file=None, real_time=None, timeouts=[], align_to=None,
                            started=False, stops=0, lost=False)

    class config:
        def enable_stream(self, *args: Any) -> None:
            state.streams.append(args)

        def enable_device(self, serial: str) -> None:
            state.serial = serial

        def enable_device_from_file(self, file_name: str, repeat_playback: bool = True) -> None:
            state.file = (file_name, repeat_playback)

    playback = SimpleNamespace(set_real_time=lambda v: setattr(state, "real_time", v),
                               current_status=lambda: "stopped" if stopped() else "playing")
    device = SimpleNamespace(first_depth_sensor=lambda: SimpleNamespace(get_depth_scale=lambda: depth_scale),
                             as_playback=lambda: playback)
    intrinsics = SimpleNamespace(fx=K[0][0], fy=K[1][1], ppx=K[0][2], ppy=K[1][2], width=W, height=H,
                                 model=distortion[0], coeffs=list(distortion[1]))
    color_profile = SimpleNamespace(as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: intrinsics))
    profile = SimpleNamespace(get_device=lambda: device,
                              get_stream=lambda s: color_profile if s == "color" else pytest.fail(f"stream {s}"))

    class pipeline:
        def start(self, cfg: config) -> SimpleNamespace:
            if start_error is not None:
                raise start_error
            state.started = True
            return profile

        def wait_for_frames(self, timeout_ms: int = 5000) -> FakeFrameset:
            state.timeouts.append(timeout_ms)
            item = script.pop(0) if script else RuntimeError(f"Frame didn't arrive within {timeout_ms}")
            if isinstance(item, BaseException):
                raise item
            return item

        def stop(self) -> None:
            state.stops += 1
            if state.lost:
                raise RuntimeError("device disconnected")

    class align:
        def __init__(self, align_to: str) -> None:
            state.align_to = align_to

        def process(self, frames: FakeFrameset) -> FakeFrameset:
            return FakeFrameset(frames.color, frames.aligned_depth or frames.depth)

    return SimpleNamespace(
        config=config, pipeline=pipeline, align=align,
        stream=SimpleNamespace(color="color", depth="depth"), format=SimpleNamespace(bgr8="bgr8", z16="z16"),
        timestamp_domain=SimpleNamespace(hardware_clock="hardware_clock", global_time="global_time",
                                         system_time="system_time"),
        playback_status=SimpleNamespace(playing="playing", stopped="stopped"),
        distortion=SimpleNamespace(**{m: m for m in ("none", "brown_conrady", "modified_brown_conrady",
                                                      "inverse_brown_conrady", "ftheta", "kannala_brandt4")}),
        state=state,
    )


def realsense(script: list[Any], config: RealSenseCameraConfig | None = None, *, playback: Path | None = None,
              **fake: Any) -> tuple[RealSenseCamera, Any]:
    rs = fake_realsense(script, **fake)
    return RealSenseCamera(config or RealSenseCameraConfig(width=W, height=H, fps=30), playback=playback, rs=rs), rs


# --- RealSense -----------------------------------------------------------------------------------------------------

def test_realsense_delivers_aligned_frames_in_mm() -> None:
    cam, rs = realsense([rs_frames(1), rs_frames(2)])
    with cam:
        a, b = cam.read(), cam.read()
    assert rs.state.streams == [("color", W, H, "bgr8", 30), ("depth", W, H, "z16", 30)]
    assert rs.state.align_to == "color" and rs.state.serial is None and rs.state.file is None
    assert a.color.dtype == np.uint8 and a.color.shape == (H, W, 3) and b.color[0, 0, 0] == 20
    assert a.depth.dtype == np.uint16 and a.depth.shape == (H, W)  # aligned to colour (the raw depth is smaller)
    assert a.depth[0, 0] == 0 and a.depth[1, 1] == 1000
    np.testing.assert_array_equal(a.K, K)
    assert (a.sequence, b.sequence) == (1, 2)
    assert (a.timestamp_s, b.timestamp_s) == pytest.approx((1.7e9 + 0.1, 1.7e9 + 0.2))  # global time, ms → s


def test_realsense_frames_carry_the_colour_lens_distortion() -> None:
    coeffs = [-0.055, 0.066, -0.0005, 0.0007, -0.021]
    cam, _ = realsense([rs_frames(1)], distortion=("modified_brown_conrady", coeffs))
    with cam:
        frame = cam.read()
    np.testing.assert_allclose(frame.dist, coeffs)  # OpenCV's model but for the tangential terms' order


def test_realsense_inverse_brown_conrady_becomes_forward_coefficients() -> None:
    """A D455's colour stream: coefficients mapping distorted → undistorted points; OpenCV wants the way back."""
    inverse = np.array([0.05, -0.06, 0.0005, -0.0007, 0.02])
    cam, _ = realsense([rs_frames(1)], distortion=("inverse_brown_conrady", inverse))
    with cam:
        frame = cam.read()
    assert frame.dist is not None
    np.testing.assert_allclose(frame.dist, forward_from_inverse(inverse, np.array(K), (W, H)))
    # at a realistic size, distorting the undistorted points with them gives the pixels back to 0.1 px
    K640 = np.array([[380.0, 0.0, 320.0], [0.0, 380.0, 240.0], [0.0, 0.0, 1.0]])
    forward = forward_from_inverse(inverse, K640, (640, 480))
    pixels = np.array([[0.0, 0.0], [639.0, 479.0], [100.0, 400.0], [320.0, 240.0]])
    xd = (pixels - K640[[0, 1], [2, 2]]) / K640[[0, 1], [0, 1]]
    r2 = (xd ** 2).sum(1)
    radial = 1 + inverse[0] * r2 + inverse[1] * r2 ** 2 + inverse[4] * r2 ** 3
    xu = np.c_[xd[:, 0] * radial + 2 * inverse[2] * xd[:, 0] * xd[:, 1] + inverse[3] * (r2 + 2 * xd[:, 0] ** 2),
               xd[:, 1] * radial + 2 * inverse[3] * xd[:, 0] * xd[:, 1] + inverse[2] * (r2 + 2 * xd[:, 1] ** 2)]
    back, _ = cv2.projectPoints(np.c_[xu, np.ones(len(xu))], np.zeros(3), np.zeros(3), K640, forward)
    np.testing.assert_allclose(back.reshape(-1, 2), pixels, atol=0.1)


def test_realsense_fisheye_colour_lens_is_an_error() -> None:
    cam, _ = realsense([], distortion=("kannala_brandt4", [0.1, 0.0, 0.0, 0.0, 0.0]))
    with pytest.raises(CameraError, match="kannala_brandt4"):
        cam.open()


def test_realsense_depth_scale_converts_to_mm() -> None:
    cam, _ = realsense([rs_frames(1, raw_depth=12345)], depth_scale=1e-4)  # 0.1 mm units (a D405's)
    with cam:
        depth = cam.read().depth
    assert depth.dtype == np.uint16 and depth[1, 1] == 1234 and depth[0, 0] == 0  # rounded; invalid stays 0


def test_realsense_hardware_clock_frames_get_the_delivery_time() -> None:
    cam, _ = realsense([rs_frames(1, domain="hardware_clock")])
    with cam:
        before = time.time()
        frame = cam.read()
    assert before <= frame.timestamp_s <= time.time()


def test_realsense_opens_the_configured_serial() -> None:
    cam, rs = realsense([], RealSenseCameraConfig(serial="213622070151"))
    cam.open()
    assert rs.state.serial == "213622070151"
    assert rs.state.streams == [("color", 640, 480, "bgr8", 15), ("depth", 640, 480, "z16", 15)]
    cam.close()


def test_realsense_read_waits_at_most_the_timeout() -> None:
    cam, rs = realsense([rs_frames(1)])
    with cam:
        cam.read(timeout_s=0.25)
        with pytest.raises(CameraDisconnected, match="realsense: Frame didn't arrive within 50"):
            cam.read(timeout_s=0.05)
    assert rs.state.timeouts == [250, 50]


def test_realsense_device_error_is_a_disconnect() -> None:
    cam, rs = realsense([rs_frames(1), RuntimeError("No device connected")])
    with cam:
        cam.read()
        rs.state.lost = True
        with pytest.raises(CameraDisconnected, match="No device connected"):
            cam.read()
    assert rs.state.stops == 1  # stop() failing on the lost device does not escape close()


def test_realsense_missing_depth_is_all_zero() -> None:
    cam, _ = realsense([rs_frames(1, depth=False)])
    with cam:
        frame = cam.read()
    assert frame.depth.shape == (H, W) and frame.depth.dtype == np.uint16 and not frame.depth.any()


def test_realsense_frameset_without_colour_is_an_error() -> None:
    frames = rs_frames(1)
    frames.color = FakeRsFrame(None)
    cam, _ = realsense([frames])
    with cam, pytest.raises(CameraError, match="without a colour frame"):
        cam.read()


def test_realsense_close_is_idempotent() -> None:
    cam, rs = realsense([rs_frames(1)])
    cam.close()
    cam.open()
    cam.read()
    cam.close()
    cam.close()
    assert rs.state.stops == 1
    with pytest.raises(CameraError, match="not open"):
        cam.read()


def test_realsense_no_device_is_a_clear_error() -> None:
    cam, _ = realsense([], start_error=RuntimeError("No device connected"))
    with pytest.raises(CameraError, match=r"cannot stream colour and depth 32x24 at 30 fps from any camera "
                                          r"\(No device connected\)"):
        cam.open()


def test_realsense_without_pyrealsense2_installed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(CameraError, match=r"pyrealsense2 is not installed .*pip install 'binpick\[realsense\]'"):
        RealSenseCamera().open()


def test_realsense_plays_a_bag_file_once(tmp_path: Path) -> None:
    bag = tmp_path / "cell.bag"
    bag.write_bytes(b"")
    script = [rs_frames(1), rs_frames(2)]
    cam, rs = realsense(script, playback=bag, stopped=lambda: not script)
    with cam:
        assert [cam.read().color[0, 0, 0] for _ in range(2)] == [10, 20]
        with pytest.raises(StopIteration, match="end of"):
            cam.read()
    assert rs.state.file == (str(bag), False)
    assert rs.state.real_time is False  # every recorded frame, not the ones that happen to be current


def test_realsense_missing_bag_file(tmp_path: Path) -> None:
    cam, rs = realsense([], playback=tmp_path / "none.bag")
    with pytest.raises(CameraError, match=r"none\.bag: recording not found"):
        cam.open()
    assert not rs.state.started


# --- the factory and the configuration -----------------------------------------------------------------------------

def test_make_camera_returns_the_configured_backend(tmp_path: Path) -> None:
    oak_cfg, rs_cfg = OakCameraConfig(device_id="x"), RealSenseCameraConfig(serial="y")
    cam = make_camera(CameraConfig(backend="oak", oak=oak_cfg))
    assert isinstance(cam, OakCamera) and cam.config is oak_cfg
    cam = make_camera(CameraConfig(backend="realsense", realsense=rs_cfg))
    assert isinstance(cam, RealSenseCamera) and cam.config is rs_cfg and cam.playback is None
    path = tmp_path / "c.toml"
    path.write_text('[camera.replay]\npath = "rec"\nloop = false\nfps = 5\n')
    cam = make_camera(load_config(path).camera)
    assert isinstance(cam, ReplayCamera) and cam.path == tmp_path / "rec" and not cam.loop and cam.fps == 5.0


def test_device_sections_load(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[camera]\nbackend = "oak"\n[camera.oak]\nwidth = 1280\nheight = 720\nfps = 30\n'
                    'device_id = "10.0.0.5"\nstereo_preset = "HIGH_DETAIL"\nconfidence_threshold = 0\n'
                    '[camera.realsense]\nserial = "123"\n')
    camera = load_config(path).camera
    assert camera.oak == OakCameraConfig(width=1280, height=720, fps=30, device_id="10.0.0.5",
                                         stereo_preset="HIGH_DETAIL", confidence_threshold=0)
    assert camera.realsense == RealSenseCameraConfig(serial="123")


@pytest.mark.parametrize(("text", "key", "expected"), [
    ("[camera.oak]\nfps = 0\n", "camera.oak.fps", "expected an integer >= 1, got 0"),
    ("[camera.realsense]\nwidth = -640\n", "camera.realsense.width", "expected an integer >= 1, got -640"),
    ("[camera.oak]\nconfidence_threshold = 256\n", "camera.oak.confidence_threshold", ">= -1 and <= 255, got 256"),
    ('[camera.oak]\nstereo_preset = "HIGH_ACCURACY"\n', "camera.oak.stereo_preset", "'DEFAULT', 'FACE'"),
    ("[camera.realsense]\nfps = 15.0\n", "camera.realsense.fps", "expected an integer, got a number"),
])
def test_device_section_errors(tmp_path: Path, text: str, key: str, expected: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == key and expected in info.value.message
