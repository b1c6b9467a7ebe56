"""``binpick record``: a recording (FORMATS.md §2) from the configured camera, replay or a fake OAK-D.

Covers the stop conditions (N frames, end of a replay, Ctrl-C, camera errors) and that every frame written
before a stop reads back valid.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.fake_cameras import FakeQueueException, K, fake_depthai, oak_group

from daemon.board import Board
from daemon.recording import Recording
from tools.cli import main as cli_main
from tools.synth.generate import generate

BOARD = """
[board]
dictionary = "DICT_4X4_50"
marker_size_mm = 40
[board.markers]
0 = [0, 0]
1 = [500, 0]
2 = [0, 500]
3 = [500, 500]
[roi]
size_px = 256
"""
CONFIG_BOARD = Board(dictionary="DICT_4X4_50", marker_size_mm=40.0,
                     markers={0: (0.0, 0.0), 1: (500.0, 0.0), 2: (0.0, 500.0), 3: (500.0, 500.0)})


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic recording to replay."""
    out = tmp_path_factory.mktemp("source") / "rec"
    generate(out, 3, seed=1, progress=False)
    return out


def write_config(tmp_path: Path, camera: str) -> Path:
    path = tmp_path / "binpick.toml"
    path.write_text(camera + BOARD)
    return path


def record(config: Path, out: Path, *extra: str) -> int:
    return cli_main(["record", "--config", str(config), "--out", str(out), *extra])


def test_records_a_replay(tmp_path: Path, source: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = write_config(tmp_path, f'[camera.replay]\npath = "{source}"\nloop = false\n')
    assert record(config, tmp_path / "out") == 0
    assert "3 frame(s) written" in capsys.readouterr().out
    rec, src = Recording(tmp_path / "out"), Recording(source)
    assert len(rec) == 3
    assert rec.info.source == "replay"
    assert rec.info.board == CONFIG_BOARD and rec.info.roi_size_px == 256  # from the configuration
    assert (rec.info.camera.width, rec.info.camera.height) == (src.info.camera.width, src.info.camera.height)
    np.testing.assert_allclose(rec.info.camera.K, src.read(0).K)
    timestamps = []
    for got, want in zip(rec, src, strict=True):
        np.testing.assert_array_equal(got.color, want.color)
        np.testing.assert_array_equal(got.depth, want.depth)
        np.testing.assert_allclose(got.K, want.K)
        assert got.objects is None  # a camera knows no ground truth
        timestamps.append(got.timestamp_s)
    assert timestamps[0] == 0.0 and timestamps == sorted(timestamps)


def test_frames_limit_and_rate(tmp_path: Path, source: Path) -> None:
    config = write_config(tmp_path, f'[camera.replay]\npath = "{source}"\n')  # looping: only --frames stops it
    start = time.monotonic()
    assert record(config, tmp_path / "out", "--frames", "5", "--fps", "50") == 0
    assert time.monotonic() - start >= 4 / 50  # five frames at most 50 per second: four periods at least
    assert len(Recording(tmp_path / "out")) == 5


def oak_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, script: list[Any], **fake: Any) -> Path:
    """A configuration selecting the OAK backend, whose ``import depthai`` gets a fake playing ``script``."""
    monkeypatch.setitem(sys.modules, "depthai", fake_depthai(script, **fake))
    return write_config(tmp_path, '[camera]\nbackend = "oak"\n[camera.oak]\nwidth = 32\nheight = 24\n')


def test_records_an_oak_until_it_is_lost(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    config = oak_config(tmp_path, monkeypatch, [oak_group(1), oak_group(2), oak_group(3),
                                                FakeQueueException("device lost")])
    assert record(config, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert "error: oak: device lost" in err and "3 frame(s) written to" in err
    rec = Recording(tmp_path / "out")  # the frames before the error are kept, and valid
    assert rec.info.source == "oak-d" and (rec.info.camera.width, rec.info.camera.height) == (32, 24)
    np.testing.assert_array_equal(rec.info.camera.K, K)
    frames = list(rec)
    assert [int(f.color[0, 0, 0]) for f in frames] == [10, 20, 30]
    assert [int(f.depth[1, 1]) for f in frames] == [1001, 1002, 1003] and frames[0].depth[0, 0] == 0


def test_ctrl_c_keeps_the_frames_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    config = oak_config(tmp_path, monkeypatch, [oak_group(1), oak_group(2), KeyboardInterrupt()])
    assert record(config, tmp_path / "out") == 0
    out = capsys.readouterr().out
    assert "2 frame(s) written" in out and "stopped by Ctrl-C" in out
    assert [int(f.color[0, 0, 0]) for f in Recording(tmp_path / "out")] == [10, 20]
    assert sys.modules["depthai"].state.closed == 1  # the device is released


def test_no_device(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    config = oak_config(tmp_path, monkeypatch, [], devices=0)
    assert record(config, tmp_path / "out") == 1
    assert "error: oak: cannot open any device" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_no_frame_before_the_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    config = oak_config(tmp_path, monkeypatch, [])  # the queue never delivers: times out
    assert record(config, tmp_path / "out") == 1
    assert "no frame within 5 s; no frame written" in capsys.readouterr().err
    assert not (tmp_path / "out" / "recording.json").exists()


def test_output_must_be_new_or_empty(tmp_path: Path, source: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = write_config(tmp_path, f'[camera.replay]\npath = "{source}"\n')
    assert record(config, source) == 2
    assert "exists and is not an empty folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert record(config, tmp_path / "empty", "--frames", "1") == 0


def test_bad_configuration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = write_config(tmp_path, '[camera]\nbackend = "kinect"\n')
    assert record(config, tmp_path / "out") == 2
    assert "camera.backend" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--frames", "0"], ["--fps", "0"], ["--fps", "x"]])
def test_usage_errors(tmp_path: Path, argv: list[str]) -> None:
    with pytest.raises(SystemExit) as info:
        record(tmp_path / "c.toml", tmp_path / "out", *argv)
    assert info.value.code == 2
