"""Bounded fuzz: random frames against the Modbus server, hypothesis on the config and recording readers."""

from __future__ import annotations

import json

import pytest
from hypothesis import given

from daemon.publish import registers as reg
from tools.reliability.modbus_fuzz import Frame, fuzz_modbus, judge
from tools.reliability.reader_fuzz import (
    ORIGINALS,
    PROPERTIES,
    check_recording_json,
    edge_sweep,
    fuzz_settings,
    replaced,
    resolves,
)


@pytest.mark.slow
def test_modbus_server_survives_2000_random_frames() -> None:
    report = fuzz_modbus(2000, seed=1)
    assert report.failures == [] and report.frames == 2000 and report.health_checks == 40
    answered = sum(n for k, n in report.outcomes.items() if "exception" in k or "answer" in k)
    assert answered > 1000, report.outcomes  # most frames were complete requests that got a reply


def test_the_judge_rejects_wrong_replies() -> None:
    read = Frame("read", bytes.fromhex("0001000000060103000a0002"), 1, True, (10, 2))
    assert judge(read, bytes.fromhex("00010000000701030400010002")) is None
    assert judge(read, bytes.fromhex("000100000003018302")) is None
    assert "data returned" in judge(Frame("read", read.data, 1, True, (reg.MAP_SIZE - 1, 2)),
                                    bytes.fromhex("00010000000701030400010002"))
    assert "malformed" in judge(read, bytes.fromhex("00020000000701030400010002"))  # another transaction id
    assert "registers answered" in judge(read, bytes.fromhex("000100000005010302000a"))


@pytest.mark.slow
@pytest.mark.parametrize("name", list(PROPERTIES))
def test_reader_property(name: str) -> None:
    strategy, check = PROPERTIES[name]
    fuzz_settings(200, derandomize=True)(given(strategy)(check))()


def test_infinite_camera_size_in_recording_json_is_a_recording_error() -> None:
    """Found by the edge sweep: int(1e999) raised OverflowError, which escaped the reader."""
    check_recording_json(replaced(json.loads(ORIGINALS["recording.json"]), ("camera", "width"), 1e999))


@pytest.mark.slow
def test_edge_value_sweep_of_recording_metadata() -> None:
    assert edge_sweep() == []


def test_key_resolution() -> None:
    data = {"board": {"markers": {"0": [1, 2]}}, "camera": {"reconnect_s": [0.5, "x"]}}
    assert resolves(data, "") and resolves(data, "board.markers.0") and resolves(data, "camera.reconnect_s[1]")
    assert not resolves(data, "board.size") and not resolves(data, "camera.reconnect_s[2]")
