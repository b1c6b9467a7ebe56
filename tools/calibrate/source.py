"""What a calibration step works on: the cell (configuration, board, calibration file) and its frames.

Frames come from the configured camera, or from a recording (``--recording``), which replaces the camera;
the board is the configuration's, or the recording's when no configuration is given.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from daemon.board import Board
from daemon.camera import CameraError, Frame, make_camera
from daemon.camera.replay import ReplayCamera
from daemon.config import Config, load_config
from daemon.recording import Recording

READ_TIMEOUT_S = 5.0


class StepError(RuntimeError):
    """A step cannot run (no frames, no calibration file, robot unreachable); the message says what to do."""


@dataclass(frozen=True)
class Cell:
    """The cell a step calibrates."""

    config: Config
    board: Board
    calibration_path: Path | None
    recording: Path | None

    @property
    def source(self) -> str:
        """The recording path or the camera backend, as stored with the step."""
        return str(self.recording) if self.recording else f"camera:{self.config.camera.backend}"

    def require_calibration_path(self) -> Path:
        if self.calibration_path is None:
            raise StepError("no calibration file: pass --calibration FILE or set [calibration] path in the "
                            "configuration")
        return self.calibration_path

    def read_frames(self, count: int) -> list[Frame]:
        """``count`` frames (fewer if a recording ends sooner, at least one) from the recording or camera."""
        camera = (ReplayCamera(self.recording, loop=False) if self.recording is not None
                  else make_camera(self.config.camera))
        frames: list[Frame] = []
        try:
            camera.open()
            while len(frames) < count:
                frames.append(camera.read(READ_TIMEOUT_S))
        except StopIteration:
            pass
        except CameraError as e:
            raise StepError(f"camera: {e}") from e
        finally:
            camera.close()
        if not frames:
            raise StepError(f"no frame from {self.source}")
        return frames


def open_cell(config_path: Path | None, recording: Path | None, calibration: Path | None) -> Cell:
    """The cell from the command-line options; raises ConfigError/RecordingError/StepError."""
    if config_path is None and recording is None:
        raise StepError("nothing to calibrate: pass --config FILE (the cell's camera) and/or --recording DIR")
    config = load_config(config_path) if config_path is not None else Config()
    board = config.board if config_path is not None else Recording(recording).info.board  # type: ignore[arg-type]
    return Cell(config, board, calibration or config.calibration.path, recording)
