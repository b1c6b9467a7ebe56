"""``calibrate robot`` against the emulated UR controller: the TCP "jogged" to each marker through the
emulator's side channel, read through the supervised ur_rtde worker; typed points; a bad point refused."""

from __future__ import annotations

import builtins
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.rtde_emulator import Emulator

from daemon.board import Board
from daemon.calibration import load_calibration
from tools.calibrate.geometry import rotation_angle_deg
from tools.cli import main as binpick

pytestmark = pytest.mark.timeout(60)
TRUE_R = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(35.0)]))[0] @ np.diag([1.0, -1.0, -1.0])
TRUE_T = np.array([312.5, -145.25, 18.0])
"""Board (z into the table) → base (z up), turned by 35° about base z."""


def taught(offsets: dict[int, tuple[float, float, float]] | None = None) -> dict[str, np.ndarray]:
    board = Board()
    out = {}
    for i in sorted(board.markers):
        p = TRUE_R @ np.array([*board.centre_mm(i), 0.0]) + TRUE_T
        out[f"marker {i}"] = p + np.asarray((offsets or {}).get(i, (0.0, 0.0, 0.0)))
    return out


def report_of(path: Path) -> dict:
    return json.loads(path.read_text())


def check_fit(report: dict) -> tuple[float, float]:
    R, t = np.array(report["figures"]["R"]), np.array(report["figures"]["t_mm"])
    return float(np.abs(t - TRUE_T).max()), rotation_angle_deg(R.T @ TRUE_R)


def test_typed_points_recover_the_transform(tmp_path: Path) -> None:
    points = tmp_path / "points.json"
    points.write_text(json.dumps({k: v.tolist() for k, v in taught().items()}))
    rc = binpick(["calibrate", "robot", "--recording", "config/demo/recording", "--calibration",
                  str(tmp_path / "cal.json"), "--points", str(points), "--json", str(tmp_path / "r.json")])
    assert rc == 0
    dt, dr = check_fit(report_of(tmp_path / "r.json"))
    assert dt <= 0.5 and dr <= 0.1
    cal = load_calibration(tmp_path / "cal.json")
    assert cal.robot is not None and cal.robot.point_names == ("marker 0", "marker 1", "marker 2", "marker 3")


def jog_on_prompt(monkeypatch: pytest.MonkeyPatch, emu: Emulator, poses: dict[str, np.ndarray]) -> list[str]:
    """The technician: at each prompt, jog the emulated arm onto the named marker, then press Enter."""
    asked: list[str] = []

    def technician(prompt: str = "") -> str:
        asked.append(prompt)
        name = re.search(r"marker \d+", prompt)
        assert name, prompt
        p = poses[name.group(0)] / 1000.0
        emu.control.set_outputs(actual_TCP_pose=[*p.tolist(), 0.0, 3.1416, 0.0])
        return ""

    monkeypatch.setattr(builtins, "input", technician)
    return asked


def test_tcp_read_from_the_emulated_controller(ur_rtde: None, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    emu = Emulator("127.0.0.11", tmp_path / "state.json")
    try:
        asked = jog_on_prompt(monkeypatch, emu, taught())
        rc = binpick(["calibrate", "robot", "--recording", "config/demo/recording", "--calibration",
                      str(tmp_path / "cal.json"), "--robot-host", "127.0.0.11", "--json", str(tmp_path / "r.json")])
        assert rc == 0 and len(asked) == 4
        report = report_of(tmp_path / "r.json")
        dt, dr = check_fit(report)
        print(f"robot fit through ur_rtde: translation error {dt:.4f} mm, rotation error {dr:.5f}°, "
              f"rms {report['figures']['rms_mm']} mm")
        assert dt <= 0.5 and dr <= 0.1

        asked = jog_on_prompt(monkeypatch, emu, taught({2: (6.0, -5.0, 0.0)}))  # marker 2 taught carelessly
        before = (tmp_path / "cal.json").read_text()
        rc = binpick(["calibrate", "robot", "--recording", "config/demo/recording", "--calibration",
                      str(tmp_path / "cal.json"), "--robot-host", "127.0.0.11", "--json", str(tmp_path / "b.json")])
        fit = next(c for c in report_of(tmp_path / "b.json")["checks"] if c["name"] == "fit residual")
        assert rc == 1 and not fit["ok"] and "refused: marker 2 disagrees most" in fit["detail"]
        assert (tmp_path / "cal.json").read_text() == before  # a refused fit is not stored
    finally:
        emu.stop()


def test_an_unreachable_robot_fails_with_the_reason(ur_rtde: None, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(builtins, "input", lambda prompt="": "")
    cfg = tmp_path / "cell.toml"
    cfg.write_text('[rtde]\nhost = "127.0.0.12"\ntimeout_s = 0.5\n')
    rc = binpick(["calibrate", "robot", "--config", str(cfg), "--recording", "config/demo/recording",
                  "--calibration", str(tmp_path / "cal.json"), "--json", str(tmp_path / "r.json")])
    detail = json.dumps(report_of(tmp_path / "r.json")["checks"])
    assert rc == 1 and "cannot read the TCP pose from 127.0.0.12" in detail
    assert not (tmp_path / "cal.json").exists()
