"""daemon.config (typed TOML, errors naming file + dotted key + expectation) and ``binpick config check``."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import get_type_hints

import pytest
from helpers.processes import free_port
from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusException

from daemon.board import Board
from daemon.config import (
    CameraConfig,
    Config,
    ConfigError,
    DetectorConfig,
    ReplayCameraConfig,
    RoiConfig,
    load_config,
)
from daemon.pose.tuning import PoseTuning
from daemon.publish import registers as reg
from daemon.publish.config import allows
from daemon.publish.modbus import ModbusPublisher
from tools.cli import main as cli_main

EXAMPLE = Path(__file__).resolve().parent.parent / "config" / "example.toml"

VALID = """
[camera]
backend = "replay"
[camera.replay]
path = "recs/cell1"
loop = false
fps = 15
[board]
dictionary = "DICT_4X4_50"
marker_size_mm = 40
[board.markers]
0 = [0, 0]
1 = [600.5, 0]
2 = [0, 590]
3 = [600.5, 590]
7 = [300, -20]
[roi]
size_px = 256
"""


def write(tmp_path: Path, text: str, name: str = "binpick.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def config_error(tmp_path: Path, text: str) -> tuple[Path, ConfigError]:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return path, info.value


# --- valid files -----------------------------------------------------------------------------------------------

def test_valid_file_loads_into_typed_objects(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, VALID))
    assert config == Config(
        camera=CameraConfig(backend="replay",
                            replay=ReplayCameraConfig(path=tmp_path / "recs/cell1", loop=False, fps=15.0)),
        board=Board(dictionary="DICT_4X4_50", marker_size_mm=40.0,
                    markers={0: (0.0, 0.0), 1: (600.5, 0.0), 2: (0.0, 590.0), 3: (600.5, 590.0), 7: (300.0, -20.0)}),
        roi=RoiConfig(size_px=256),
        detector=DetectorConfig(model=tmp_path / DetectorConfig().model),
    )
    assert isinstance(config.camera.replay.fps, float)  # an integer in TOML becomes the declared float
    assert isinstance(config.board.marker_size_mm, float)
    assert all(isinstance(k, int) for k in config.board.markers)
    assert all(isinstance(v, tuple) and all(isinstance(c, float) for c in v) for v in config.board.markers.values())


def test_empty_file_gives_defaults(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, ""))
    assert config.camera == CameraConfig(replay=ReplayCameraConfig(path=tmp_path / "recording"))
    assert config.board == Board()
    assert config.roi == RoiConfig()


@pytest.mark.parametrize("value", ["rec", "sub/rec", "./rec", "../elsewhere/rec"])
def test_relative_paths_resolve_against_config_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                       value: str) -> None:
    folder = tmp_path / "etc" / "binpick"
    folder.mkdir(parents=True)
    monkeypatch.chdir(tmp_path)  # the working directory must not matter
    config = load_config(write(folder, f'[camera.replay]\npath = "{value}"\n'))
    assert config.camera.replay.path == folder / value


def test_absolute_path_is_kept(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, '[camera.replay]\npath = "/srv/recording"\n'))
    assert config.camera.replay.path == Path("/srv/recording")


@pytest.mark.parametrize("text", ["", "[camera]\n", '[camera]\nbackend = "oak"\n', "[camera.replay]\nloop = false\n"])
def test_default_path_also_resolves_against_config_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         text: str) -> None:
    folder = tmp_path / "cfg"
    folder.mkdir()
    monkeypatch.chdir(tmp_path)
    assert load_config(write(folder, text)).camera.replay.path == folder / "recording"


# --- the shipped example -----------------------------------------------------------------------------------------

def _keys(cls: type, prefix: str = "") -> set[str]:
    """Every dotted key of a config dataclass; dict-valued fields count as one key."""
    out = set()
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out |= _keys(tp, f"{key}.")
        else:
            out.add(key)
    return out


def _flatten(data: dict, prefix: str = "",
             stop: frozenset[str] = frozenset({"board.markers", "pose.tuning", "pose.classes"})) -> set[str]:
    out = set()
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key not in stop:
            out |= _flatten(v, f"{key}.", stop)
        else:
            out.add(key)
    return out


def test_example_states_every_key() -> None:
    data = tomllib.loads(EXAMPLE.read_text())
    assert _flatten(data) == _keys(Config)


def test_example_loads_and_equals_defaults(tmp_path: Path) -> None:
    config = load_config(EXAMPLE)
    assert config.camera.replay.path == EXAMPLE.parent / "recording"
    # Defaults are what an empty file in the same folder gives (paths relative to that folder).
    shutil.copy(EXAMPLE, tmp_path / "example.toml")
    assert load_config(tmp_path / "example.toml") == load_config(write(tmp_path, "", "empty.toml"))
    # And, paths aside, the dataclass defaults themselves.
    assert dataclasses.replace(
        config, camera=dataclasses.replace(config.camera, replay=dataclasses.replace(config.camera.replay,
                                                                                    path=Path("recording"))),
        detector=dataclasses.replace(config.detector, model=DetectorConfig().model)) == Config()


def test_example_every_key_is_commented() -> None:
    lines = EXAMPLE.read_text().splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            prev = lines[i - 1].strip()
            assert prev.startswith("#") or "=" in prev, f"example.toml line {i + 1} has no comment above: {line}"


# --- errors: every one names the file, the dotted key and what was expected -----------------------------------

@pytest.mark.parametrize(("text", "key", "expected"), [
    ('[camera.replay]\nfps = "5"\n', "camera.replay.fps", "expected a number, got a string"),
    ("[roi]\nsize_px = 300.0\n", "roi.size_px", "expected an integer, got a number"),
    ("[roi]\nsize_px = true\n", "roi.size_px", "expected an integer, got a boolean"),
    ("[camera.replay]\nloop = 1\n", "camera.replay.loop", "expected true or false, got an integer"),
    ('[camera.replay]\nloop = "yes"\n', "camera.replay.loop", "expected true or false, got a string"),
    ("[camera.replay]\nfps = true\n", "camera.replay.fps", "expected a number, got a boolean"),
    ("[board]\nmarker_size_mm = false\n", "board.marker_size_mm", "expected a number, got a boolean"),
    ("[camera.replay]\npath = 3\n", "camera.replay.path", "expected a path string, got an integer"),
    ("[board]\ndictionary = 4\n", "board.dictionary", "expected a string, got an integer"),
    ('camera = "replay"\n', "camera", "expected a table, got a string"),
    ("[board]\nmarkers = [1, 2]\n", "board.markers", "expected a table, got an array"),
])
def test_wrong_type(tmp_path: Path, text: str, key: str, expected: str) -> None:
    path, e = config_error(tmp_path, text)
    assert (e.file, e.key) == (str(path), key)
    assert expected in e.message
    assert str(e) == f"{path}: {key}: {e.message}"


@pytest.mark.parametrize(("text", "key", "listing"), [
    ("colour = 1\n", "colour",
     "board, calibration, camera, detector, modbus, picking, pose, publish, roi, rtde, snapshots, status, trigger"),
    ("[camera]\nbackends = 'oak'\n", "camera.backends", "backend, oak, realsense, reconnect_s, replay"),
    ("[camera.replay]\nspeed = 2\n", "camera.replay.speed", "fps, loop, path"),
    ("[roi]\nsize = 300\n", "roi.size", "size_px"),
])
def test_unknown_key(tmp_path: Path, text: str, key: str, listing: str) -> None:
    path, e = config_error(tmp_path, text)
    assert (e.file, e.key) == (str(path), key)
    assert "unknown key" in e.message and listing in e.message


def test_unknown_literal_value(tmp_path: Path) -> None:
    path, e = config_error(tmp_path, '[camera]\nbackend = "foo"\n')
    assert (e.file, e.key) == (str(path), "camera.backend")
    assert "'replay', 'oak', 'realsense'" in e.message and "'foo'" in e.message


@pytest.mark.parametrize(("value", "key", "expected"), [
    ("[1.0]", "board.markers.2", "expected an array of 2 values, got 1"),
    ("[1.0, 2.0, 3.0]", "board.markers.2", "expected an array of 2 values, got 3"),
    ('"0,550"', "board.markers.2", "expected an array of 2, got a string"),
    ('[0, "550"]', "board.markers.2[1]", "expected a number, got a string"),
])
def test_bad_marker_centre(tmp_path: Path, value: str, key: str, expected: str) -> None:
    text = f"[board.markers]\n0 = [0, 0]\n1 = [550, 0]\n2 = {value}\n3 = [550, 550]\n"
    path, e = config_error(tmp_path, text)
    assert (e.file, e.key) == (str(path), key)
    assert expected in e.message


def test_marker_id_not_an_integer(tmp_path: Path) -> None:
    path, e = config_error(tmp_path, "[board.markers]\nzero = [0, 0]\n")
    assert (e.file, e.key) == (str(path), "board.markers.zero")
    assert "expected an integer key" in e.message


def test_unknown_aruco_dictionary(tmp_path: Path) -> None:
    path, e = config_error(tmp_path, '[board]\ndictionary = "DICT_9X9_1"\n')
    assert (e.file, e.key) == (str(path), "board.dictionary")
    assert "unknown ArUco dictionary 'DICT_9X9_1'" in e.message


def test_missing_marker_ids(tmp_path: Path) -> None:
    path, e = config_error(tmp_path, "[board.markers]\n0 = [0, 0]\n2 = [0, 550]\n5 = [9, 9]\n")
    assert (e.file, e.key) == (str(path), "board.markers")
    assert "[1, 3] missing" in e.message and "0..3" in e.message


@pytest.mark.parametrize(("text", "key", "expected"), [
    ("[board]\nmarker_size_mm = 0\n", "board.marker_size_mm", "positive"),
    ("[board]\nmarker_size_mm = -48\n", "board.marker_size_mm", "positive"),
    ("[roi]\nsize_px = 16\n", "roi.size_px", "expected an integer >= 32, got 16"),
    ("[pose]\npart_length_mm = -130\n", "pose.part_length_mm", "expected a number >= 0, got -130.0"),
    ("[detector]\nscore_threshold = 1.0\n", "detector.score_threshold", "number >= 0 and < 1, got 1.0"),
    ("[detector]\nnms_iou_unsure = 1.5\n", "detector.nms_iou_unsure", "number >= 0 and <= 1, got 1.5"),
    ("[detector]\nnms_iou = -0.1\n", "detector.nms_iou", "number >= 0 and <= 1, got -0.1"),
    ("[pose.tuning.pen]\nend_search_mm = 0\n", "pose.tuning.pen.end_search_mm", "expected a number > 0, got 0.0"),
    ("[pose.tuning.pen]\nline_bins = 1\n", "pose.tuning.pen.line_bins", "expected an integer >= 2, got 1"),
    ("[pose.tuning.pen]\nmax_tilt_deg = 90\n", "pose.tuning.pen.max_tilt_deg", "number >= 0 and < 90, got 90.0"),
    ("[pose.tuning.pen]\ninner_width = 0.6\n", "pose.tuning.pen.inner_width", "at most strip_width (0.5), got 0.6"),
    ("[pose.tuning.pen]\nstrip_length = 1.6\n", "pose.tuning.pen.far_strip_length",
     "at least strip_length (1.6), got 1.5"),
])
def test_out_of_range(tmp_path: Path, text: str, key: str, expected: str) -> None:
    path, e = config_error(tmp_path, text)
    assert (e.file, e.key) == (str(path), key)
    assert expected in e.message


def test_pose_tuning_is_set_per_class_and_refuses_unknown_keys(tmp_path: Path) -> None:
    """``[pose.tuning.<class>]``: the keys given, the defaults for the rest; a misspelt key is named with the file."""
    config = load_config(write(tmp_path, "[pose.tuning.pen]\nend_search_mm = 25\nmin_end_samples = 4\n"))
    assert config.pose.tuning == {"pen": PoseTuning(end_search_mm=25.0, min_end_samples=4)}
    path, e = config_error(tmp_path, "[pose.tuning.pen]\nend_search = 25\n")
    assert (e.file, e.key) == (str(path), "pose.tuning.pen.end_search") and "end_search_mm" in e.message


@pytest.mark.parametrize("text", ["[camera\nbackend = 'replay'\n", "roi.size_px = \n", "a = 1\na = 2\n"])
def test_toml_syntax_error(tmp_path: Path, text: str) -> None:
    path, e = config_error(tmp_path, text)
    assert (e.file, e.key) == (str(path), "")
    assert e.message.startswith("not valid TOML")
    assert "line" in e.message  # tomllib says where
    assert str(e).startswith(f"{path}: <top level>: ")


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes("# Größe\n".encode("latin-1"))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.file == str(path) and "not UTF-8" in info.value.message


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.file == str(path)
    assert "cannot read file (No such file or directory)" in info.value.message


def test_unreadable_file(tmp_path: Path) -> None:
    path = tmp_path / "a-folder.toml"  # a folder: unreadable even as root, where chmod 000 is not
    path.mkdir()
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.file == str(path)
    assert "cannot read file (Is a directory)" in info.value.message


# --- binpick config check -----------------------------------------------------------------------------------------

def test_check_valid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "recs" / "cell1").mkdir(parents=True)
    path = write(tmp_path, VALID)
    assert cli_main(["config", "check", str(path)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert f"{path}: OK" in out
    assert f"camera: replay of {tmp_path / 'recs/cell1'}, once, 15 fps" in out
    assert "board: DICT_4X4_50, markers 40 mm" in out
    assert "0: (0, 0), 1: (600.5, 0), 2: (0, 590), 3: (600.5, 590), 7: (300, -20)" in out
    assert "roi: 256 x 256 px" in out


def test_check_example(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["config", "check", str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    assert "camera: replay of" in out and "(folder not found)" in out and "looping, unpaced" in out
    assert "DICT_ARUCO_ORIGINAL, markers 48 mm" in out and "roi: 300 x 300 px" in out


def test_check_other_backend(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["config", "check", str(write(tmp_path, '[camera]\nbackend = "oak"\n'))]) == 0
    assert "camera: oak" in capsys.readouterr().out


@pytest.mark.parametrize("text", ['[camera]\nbackend = "foo"\n', "[camera\n", None])
def test_check_invalid_or_missing(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str | None) -> None:
    path = write(tmp_path, text) if text is not None else tmp_path / "missing.toml"
    assert cli_main(["config", "check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert len(err.splitlines()) == 1
    assert err.startswith(f"error: {path}: ")


def test_check_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli_main(["config", "check"])
    assert info.value.code == 2
    assert "FILE" in capsys.readouterr().err


def test_config_check_summarises_what_a_technician_needs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = write(tmp_path, '[camera]\nbackend = "oak"\n[camera.oak]\ndevice_id = "1844301"\n'
                          '[modbus]\nenabled = true\nport = 1502\n[detector]\nmodel = "none.onnx"\n')
    assert cli_main(["config", "check", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "camera: oak 1844301, 640x480 at 15 fps" in out
    assert f"detector: {tmp_path / 'none.onnx'} (file not found)" in out
    assert "modbus: TCP 127.0.0.1:1502 unit 1" in out and "status page: http://127.0.0.1:8080/" in out


# --- hostile numbers: refused at load (config check and daemon start alike), naming the key -------------------

HOSTILE = [  # (file text, the key named, what the message says); the first ones are the issue's, each did damage
    ("[camera]\nreconnect_s = [-1, -1]\n", "camera.reconnect_s[0]", "expected a number > 0, got -1.0"),
    ("[camera]\nreconnect_s = [nan, nan]\n", "camera.reconnect_s[0]", "expected a finite number, got nan"),
    ("[detector]\nthreads = 100000\n", "detector.threads", "expected an integer >= 1 and <= 64, got 100000"),
    ("[detector]\nscore_threshold = nan\n", "detector.score_threshold", "expected a finite number, got nan"),
    ("[status]\nport = 99999\n", "status.port", "expected an integer >= 1 and <= 65535, got 99999"),
    ('[modbus]\nallow = ["not-an-address"]\n', "modbus.allow", "expected an IP address or network"),
    ("[camera]\nreconnect_s = [inf, inf]\n", "camera.reconnect_s[0]", "expected a finite number, got inf"),
    ("[camera]\nreconnect_s = [0.5, 0]\n", "camera.reconnect_s[1]", "expected a number > 0, got 0.0"),
    ("[camera]\nreconnect_s = [10, 0.5]\n", "camera.reconnect_s", "the first wait <= the second, got [10.0, 0.5]"),
    ("[camera.replay]\nfps = -inf\n", "camera.replay.fps", "expected a finite number, got -inf"),
    ("[detector]\nthreads = 0\n", "detector.threads", "expected an integer >= 1 and <= 64, got 0"),
    ("[detector]\nnms_iou = inf\n", "detector.nms_iou", "expected a finite number, got inf"),
    ("[status]\nport = 0\n", "status.port", "expected an integer >= 1 and <= 65535, got 0"),
    ("[modbus]\nport = -502\n", "modbus.port", "expected an integer >= 1 and <= 65535, got -502"),
    ('[modbus]\nallow = ["127.0.0.1", "10.0.0.5/24"]\n', "modbus.allow",
     "got '10.0.0.5/24' (10.0.0.5/24 has host bits set)"),
    ('[modbus]\nbind = "plc-side"\n', "modbus.bind", "expected an IP address such as 127.0.0.1"),
    ('[status]\nbind = "localhost"\n', "status.bind", "expected an IP address such as 127.0.0.1 or 0.0.0.0"),
    ('[status]\nbind = "::1"\n', "status.bind", "expected an IPv4 address, got '::1'"),
    ("[modbus]\nbaud = 0\n", "modbus.baud", "expected an integer >= 1, got 0"),
    ("[modbus]\nunit_id = 300\n", "modbus.unit_id", "1..247"),
    ("[rtde]\ntimeout_s = 0\n", "rtde.timeout_s", "expected a number > 0, got 0.0"),
    ("[rtde]\nrestart_s = nan\n", "rtde.restart_s", "expected a finite number"),
    ("[picking]\nmin_score = 1.5\n", "picking.min_score", "expected a number >= 0 and <= 1, got 1.5"),
    ("[picking]\navoid_cycles = -1\n", "picking.avoid_cycles", "expected an integer >= 0, got -1"),
    ("[picking]\nnearest_to_mm = [nan, 0]\n", "picking.nearest_to_mm[0]", "expected a finite number"),
    ("[picking]\nbin_polygon_mm = [[0, 0], [500, 500]]\n", "picking.bin_polygon_mm", "3 or more [x, y] corners, got 2"),
    ("[picking.gripper]\nopening_mm = 0\n", "picking.gripper.opening_mm", "expected a number > 0, got 0.0"),
    ("[picking.gripper]\ngrasp_depth_mm = -inf\n", "picking.gripper.grasp_depth_mm", "expected a finite number"),
    ("[board]\nmarker_size_mm = nan\n", "board.marker_size_mm", "expected a finite number"),
    ("[board.markers]\n0 = [0, 0]\n1 = [inf, 0]\n2 = [0, 550]\n3 = [550, 550]\n", "board.markers.1[0]",
     "expected a finite number"),
    ("[calibration]\ndrift_px = 0\n", "calibration.drift_px", "expected a number > 0, got 0.0"),
    ("[snapshots]\nkeep = -1\n", "snapshots.keep", "expected an integer >= 0, got -1"),
    ("[camera.oak]\nconfidence_threshold = 256\n", "camera.oak.confidence_threshold", "<= 255, got 256"),
    ("[camera.realsense]\nfps = 0\n", "camera.realsense.fps", "expected an integer >= 1, got 0"),
    ("[pose]\npart_top_height_mm = inf\n", "pose.part_top_height_mm", "expected a finite number"),
]


@pytest.mark.parametrize(("text", "key", "expected"), HOSTILE)
def test_hostile_value_refused_naming_the_key(tmp_path: Path, text: str, key: str, expected: str) -> None:
    path, e = config_error(tmp_path, text)
    assert (e.file, e.key) == (str(path), key)
    assert expected in e.message, e.message


@pytest.mark.parametrize(("text", "key", "expected"), HOSTILE)
def test_config_check_refuses_hostile_value(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str,
                                            expected: str) -> None:
    path = write(tmp_path, text)
    assert cli_main(["config", "check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith(f"error: {path}: {key}: ") and expected in err


def _float_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key of a config dataclass that holds one number (float)."""
    hints = get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += _float_keys(tp, f"{prefix}{f.name}.")
        elif tp is float:
            out.append(f"{prefix}{f.name}")
    return out


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_every_number_key_refuses_nan_and_infinity(tmp_path: Path, value: str) -> None:
    keys = _float_keys(Config)
    assert len(keys) >= 15 and "camera.replay.fps" in keys and "picking.gripper.opening_mm" in keys
    for key in keys:
        _, e = config_error(tmp_path, f"{key} = {value}\n")  # a TOML dotted key sets the nested table's key
        assert (e.key, e.message) == (key, f"expected a finite number, got {value}")


@pytest.mark.parametrize("text", [
    "[camera]\nreconnect_s = [1, 1]\n",
    "[detector]\nthreads = 64\nscore_threshold = 0.3\nnms_iou = 1\n",
    '[status]\nbind = "0.0.0.0"\nport = 65535\n',
    '[modbus]\nbind = "::"\nport = 1\nallow = ["127.0.0.0/8", "192.168.1.10", "::1", "fd00::/8"]\n',
    "[picking]\nbin_polygon_mm = [[0, 0], [500, 0], [500, 500]]\navoid_cycles = 0\n",
])
def test_values_at_the_edge_of_their_range_are_accepted(tmp_path: Path, text: str) -> None:
    load_config(write(tmp_path, text))


def start_refused(cfg: Path) -> tuple[int, str]:
    """The daemon started on ``cfg`` as a subprocess: its exit code and stderr (killed, -9, if it keeps running)."""
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "--config", str(cfg)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate(timeout=10)
    return proc.returncode, err


@pytest.mark.parametrize("index", [0, 1, 2, 3, 4, 5])  # the list (each start costs about a second)
def test_daemon_refuses_to_start_on_hostile_value(tmp_path: Path, index: int) -> None:
    text, key, expected = HOSTILE[index]
    cfg = write(tmp_path, text)
    code, err = start_refused(cfg)
    assert code == 2, err
    assert f"cannot start: {cfg}: {key}: " in err and expected in err
    assert "ready" not in err.lower()


# --- the Modbus allow list: addresses and CIDR networks, matched as networks ----------------------------------

@pytest.mark.parametrize(("allow", "host", "allowed"), [
    ((), "192.168.7.7", True),
    (("127.0.0.0/8",), "127.0.0.1", True),
    (("127.0.0.0/8",), "127.200.3.4", True),
    (("127.0.0.0/8",), "128.0.0.1", False),
    (("192.168.1.10",), "192.168.1.10", True),  # no prefix: one host
    (("192.168.1.10",), "192.168.1.11", False),
    (("10.0.0.0/8", "192.168.1.0/24"), "192.168.1.99", True),
    (("127.0.0.1",), "::ffff:127.0.0.1", True),  # an IPv4 client on an IPv6 socket
    (("::1",), "::1", True),
    (("::1",), "127.0.0.1", False),
    (("127.0.0.0/8",), "not-an-address", False),
])
def test_allow_entries_are_networks(allow: tuple[str, ...], host: str, allowed: bool) -> None:
    assert allows(allow, host) is allowed


def protocol_version_read(tmp_path: Path, allow: str) -> int | None:
    """The protocol version a loopback pymodbus client reads from a real server built from a file's ``[modbus]``
    with this ``allow`` (free port), or None when the server drops the client."""
    path = write(tmp_path, f"[modbus]\nenabled = true\nport = {free_port()}\nallow = {allow}\n")
    pub = ModbusPublisher(load_config(path).modbus, lambda action: None)
    pub.start()
    client = ModbusTcpClient("127.0.0.1", port=pub.port, timeout=2, retries=0)
    try:
        reply = client.read_holding_registers(reg.FIELDS["protocol_version"].address, count=1, device_id=1)
        return None if reply.isError() else reply.registers[0]
    except (ModbusException, ConnectionError):  # the server dropped the connection without an answer
        return None
    finally:
        client.close()
        pub.stop()


def test_a_loopback_network_in_allow_serves_a_loopback_client(tmp_path: Path) -> None:
    assert protocol_version_read(tmp_path, '["127.0.0.0/8"]') == reg.PROTOCOL_VERSION


def test_a_network_without_the_client_refuses_it(tmp_path: Path) -> None:
    assert protocol_version_read(tmp_path, '["10.0.0.0/8", "127.0.0.2"]') is None
