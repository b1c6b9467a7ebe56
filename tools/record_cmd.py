"""Record the configured camera into a recording folder: ``binpick record --config FILE --out DIR``.

Reads frames from whichever backend the configuration selects (``camera.backend``) and writes them in the
``binpick-recording/1`` format (FORMATS.md §2): ``recording.json`` names the source (``oak-d``,
``realsense-d455`` or ``replay``) and holds the camera's K from the first frame, the configuration's board and
ROI size; every frame also stores its own K. Timestamps count seconds from the first frame. Each frame is
written atomically (its JSON last), so the frames written so far stay valid whatever stops the recording.

It stops after ``--frames N``, at the end of a non-looping replay, or on Ctrl-C; these exit 0. A camera error
(device lost, no frame within the timeout) or a write error ends it with one ``error:`` line on stderr and
exit code 1, keeping the frames written so far. Exit code 2 is a usage or configuration error (a configuration
that does not load, an output folder that is not new or empty, a bad option).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tqdm import tqdm

from daemon.camera import Camera, CameraError, make_camera
from daemon.config import Config, ConfigError, load_config
from daemon.recording import CameraInfo, RecordingInfo, RecordingWriter
from tools.cli import int_at_least, positive_float

SOURCES = {"replay": "replay", "oak": "oak-d", "realsense": "realsense-d455"}
"""``recording.json`` ``source`` for each camera backend."""
READ_TIMEOUT_S = 5.0
"""How long to wait for a frame (a starting OAK takes a second or two) before calling the camera lost."""


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``binpick record``."""
    parser.epilog = ("exit codes: 0 recorded (N frames, end of a replay, or Ctrl-C), 1 camera or write error (frames "
                     "written so far are kept), 2 usage or configuration error")
    parser.add_argument("--config", type=Path, required=True, metavar="FILE", help="the TOML configuration file")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output recording (new or empty folder)")
    parser.add_argument("--frames", type=int_at_least(1), metavar="N",
                        help="stop after N frames (default: at the end of a replay, or on Ctrl-C)")
    parser.add_argument("--fps", type=positive_float, metavar="F",
                        help="record at most F frames per second (default: every frame the camera delivers)")


def main(args: argparse.Namespace) -> int:
    """Load the configuration, open its camera and record; returns the exit code."""
    try:
        config = load_config(args.config)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out: Path = args.out
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        print(f"error: {out}: exists and is not an empty folder; record into a new one", file=sys.stderr)
        return 2
    camera = make_camera(config.camera)
    try:
        camera.open()
        return record(camera, config, out, frames=args.frames, fps=args.fps)
    except CameraError as e:  # from open: record() reports its own
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        camera.close()  # also when Ctrl-C interrupts a slow open


def record(camera: Camera, config: Config, out: Path, *, frames: int | None = None, fps: float | None = None) -> int:
    """Write frames of the open ``camera`` to ``out`` until one of the stop conditions; returns the exit code."""
    writer: RecordingWriter | None = None
    written, t0, due = 0, 0.0, time.monotonic()
    try:
        with tqdm(total=frames, desc="record", unit="frame", disable=None) as bar:
            while frames is None or written < frames:
                if fps:
                    time.sleep(max(0.0, due - time.monotonic()))
                    due = max(due, time.monotonic()) + 1.0 / fps
                frame = camera.read(READ_TIMEOUT_S)
                if writer is None:
                    height, width = frame.depth.shape
                    info = RecordingInfo(SOURCES[config.camera.backend], CameraInfo(width, height, frame.K),
                                         config.board, config.roi.size_px)
                    writer, t0 = RecordingWriter(out, info), frame.timestamp_s
                writer.write(written, frame.color, frame.depth, timestamp_s=frame.timestamp_s - t0, K=frame.K)
                written += 1
                bar.update()
        ending = "--frames reached"
    except StopIteration:
        ending = "end of the replayed recording"
    except KeyboardInterrupt:
        ending = "stopped by Ctrl-C"  # a frame cut short has no JSON yet, so readers do not see it
    except (CameraError, OSError) as e:
        print(f"error: {e}; {_kept(written, out)}", file=sys.stderr)
        return 1
    if not written:
        print(f"error: no frame recorded ({ending})", file=sys.stderr)
        return 1
    print(f"{_kept(written, out)} ({ending})")
    return 0


def _kept(written: int, out: Path) -> str:
    """What is on disk, for the closing message."""
    return f"{written} frame(s) written to {out}" if written else "no frame written"
