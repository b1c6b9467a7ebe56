"""Calibration file round trip, validation and backup; the marker-drift monitor."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers.env import PROJECT_ROOT

from daemon.calibration import (
    Calibration,
    CalibrationError,
    MarkerBaseline,
    RobotTransform,
    TablePlane,
    load_calibration,
    save_calibration,
)
from daemon.drift import MarkerState, check_markers

CENTRES = {0: (193.3, 116.7), 1: (455.8, 116.1), 2: (191.7, 380.1), 3: (456.6, 380.6)}
BASE = MarkerBaseline(CENTRES, (640, 480), 30, 0.05)


def _cal() -> Calibration:
    return Calibration(BASE, TablePlane((0.0, 0.0, 1.0), 792.0, 792.0, 0.9, 1.5),
                       RobotTransform(((1, 0, 0), (0, -1, 0), (0, 0, -1)), (100.0, 200.0, 0.0), (0.2, 0.3)))


def test_round_trip_and_backup(tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    save_calibration(_cal(), path)
    cal = load_calibration(path)
    assert cal.baseline == BASE and cal.table.camera_height_mm == 792.0 and cal.created
    np.testing.assert_allclose(cal.robot.apply([[10.0, 20.0, -5.0]]), [[110.0, 180.0, 5.0]])
    first = path.read_text()
    save_calibration(Calibration(BASE), path)
    assert (tmp_path / "calibration.json.bak").read_text() == first
    assert load_calibration(path).robot is None


def test_interrupted_write_keeps_the_previous_calibration(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "calibration.json"
    save_calibration(_cal(), path)
    before = path.read_text()

    def fail(*_: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr("daemon.atomic.os.replace", fail)
    with pytest.raises(OSError):
        save_calibration(Calibration(), path)
    assert path.read_text() == before and load_calibration(path).robot is not None
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize(("edit", "fragment"), [
    (lambda d: d.update(format="x"), "format: expected"),
    (lambda d: d["baseline"].update(frames="many"), "baseline.frames: expected an integer"),
    (lambda d: d["robot"].update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "robot.R: not a rotation"),
    (lambda d: d.update(extra=1), "extra: unknown key"),
])
def test_bad_files_name_the_key(tmp_path: Path, edit: object, fragment: str) -> None:
    path = tmp_path / "c.json"
    save_calibration(_cal(), path)
    data = json.loads(path.read_text())
    edit(data)  # type: ignore[operator]
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=fragment):
        load_calibration(path)


NAN, INF = math.nan, math.inf
HOSTILE: list[tuple[Callable[[dict], None], str]] = [  # (edit of a valid file's JSON, what the error says)
    (lambda d: d["robot"]["t"].__setitem__(0, NAN), "robot.t[0]: expected a finite number, got nan"),
    (lambda d: d["robot"]["t"].__setitem__(2, INF), "robot.t[2]: expected a finite number, got inf"),
    (lambda d: d["robot"].update(t=[100.0, 200.0]), "robot.t: expected an array of 3 values, got 2"),
    (lambda d: d["robot"]["R"][1].__setitem__(1, NAN), "robot.R[1][1]: expected a finite number, got nan"),
    (lambda d: d["robot"]["R"][0].__setitem__(2, -INF), "robot.R[0][2]: expected a finite number, got -inf"),
    (lambda d: d["robot"]["residuals_mm"].__setitem__(0, NAN), "robot.residuals_mm[0]: expected a finite"),
    (lambda d: d["baseline"]["centres_px"]["2"].__setitem__(0, NAN), "baseline.centres_px.2[0]: expected a finite"),
    (lambda d: d["baseline"]["centres_px"]["0"].__setitem__(1, INF), "baseline.centres_px.0[1]: expected a finite"),
    (lambda d: d["baseline"].update(image_size=[0, 480]), "baseline.image_size[0]: expected an integer >= 1"),
    (lambda d: d["table"]["normal"].__setitem__(0, NAN), "table.normal[0]: expected a finite number"),
    (lambda d: d["table"].update(normal=[0.0, 0.0, 2.0]), "table.normal: expected a unit vector, got length 2"),
    (lambda d: d["table"].update(camera_height_mm=-792.0), "table.camera_height_mm: expected a number > 0"),
]


def _hostile_file(tmp_path: Path, edit: Callable[[dict], None]) -> Path:
    """A calibration file written by save_calibration, then edited as JSON (NaN and Infinity as Python writes them)."""
    path = tmp_path / "calibration.json"
    save_calibration(_cal(), path)
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(("edit", "fragment"), HOSTILE)
def test_non_finite_or_ill_formed_numbers_are_refused_naming_the_key(tmp_path: Path, edit: Callable[[dict], None],
                                                                    fragment: str) -> None:
    path = _hostile_file(tmp_path, edit)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path)
    assert str(info.value).startswith(f"{path}: {fragment}"), info.value


@pytest.mark.parametrize("index", [0, 7])  # NaN in robot.t, infinity in the baseline (each start loads the model)
def test_daemon_refuses_to_start_on_a_non_finite_calibration(tmp_path: Path, index: int) -> None:
    edit, fragment = HOSTILE[index]
    cal = _hostile_file(tmp_path, edit)
    cfg = tmp_path / "cell.toml"
    cfg.write_text(f'[detector]\nmodel = "{PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"}"\n'
                   f'[calibration]\npath = "{cal}"\n[status]\nenabled = false\n')
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "--config", str(cfg)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:  # it started on the bad file
        proc.kill()
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 1, err
    assert "cannot start: " in err and f"{cal}: {fragment}" in err
    assert "ready" not in err.lower()


def test_missing_and_unreadable(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="missing"):
        load_calibration(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(CalibrationError, match="not a readable JSON"):
        load_calibration(tmp_path / "bad.json")


def test_drift_monitor() -> None:
    c = {i: np.array(v) for i, v in BASE.centres_px.items()}
    assert check_markers(c, BASE, 2.0).state is MarkerState.OK
    hidden = {i: v for i, v in c.items() if i != 1}
    check = check_markers(hidden, BASE, 2.0)
    assert check.state is MarkerState.OK and check.agreeing == (0, 2, 3)
    assert check_markers({0: c[0]}, BASE, 2.0).state is MarkerState.NO_MARKERS
    bumped = {i: v + np.array([4.0, 1.0]) for i, v in c.items()}
    check = check_markers(bumped, BASE, 2.0)
    assert check.state is MarkerState.DRIFT and check.moved == (0, 1, 2, 3)
    assert check.max_shift_px == pytest.approx(np.hypot(4, 1))
