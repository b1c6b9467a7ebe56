"""Short soak (45 s) of the daemon at full speed with 2 PLC clients: no errors, no lost or duplicated pick,
bounded memory, a clean SIGTERM; and the lost/duplicate accounting itself."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers.env import PROJECT_ROOT

from tools.cli import main
from tools.reliability.plc import check_acks
from tools.reliability.soak import run_soak, verdict


@pytest.fixture(scope="module")
def soak() -> dict:
    return run_soak(PROJECT_ROOT / "config" / "demo.toml", 45.0, clients=2, sample_s=2.0, warmup_s=5.0,
                    progress=False)


@pytest.mark.slow
def test_short_soak_has_no_errors_and_stops_cleanly(soak: dict) -> None:
    assert soak["daemon_errors"] == 0, soak["daemon_error_lines"]
    assert soak["final_state"] == "ready" and soak["states_seen"] == ["ready"]
    assert soak["exit_code"] == 0 and soak["stop_s"] <= 2.0
    assert soak["cycles_per_s"] > 5, soak["cycles_per_s"]  # full speed, not the demo's 2 fps
    assert verdict(soak) == []


@pytest.mark.slow
def test_short_soak_loses_and_duplicates_no_pick(soak: dict) -> None:
    plc = soak["modbus"]
    assert plc["errors"] == 0, plc["first_errors"]
    assert plc["acknowledged"] >= 20 and plc["lost"] == 0 and plc["duplicates"] == 0, plc
    assert plc["epochs_seen"] == 1


@pytest.mark.slow
def test_short_soak_memory_is_bounded(soak: dict) -> None:
    assert soak["memory_mib"]["growth"] < 50.0, soak["memory_mib"]
    assert soak["samples"] >= 15


def test_ack_accounting_finds_gaps_repeats_and_wraps() -> None:
    assert check_acks([1, 2, 3]) == {"acknowledged": 3, "lost": 0, "duplicates": 0}
    assert check_acks([1, 3, 3, 4]) == {"acknowledged": 3, "lost": 1, "duplicates": 1}
    assert check_acks([65534, 65535, 1, 2], first=65534)["lost"] == 0  # wraps past 0
    assert check_acks([2, 3])["lost"] == 1  # the first target (seq 1) was never acknowledged


@pytest.mark.slow
def test_soak_cli_writes_the_report(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    code = main(["soak", "--config", str(PROJECT_ROOT / "config" / "demo.toml"), "--minutes", "0.2",
                 "--modbus-clients", "1", "--sample-s", "1", "--warmup-s", "2", "--json", str(out)])
    report = json.loads(out.read_text())
    assert code == 0 and report["problems"] == [] and report["modbus"]["acknowledged"] >= 1
