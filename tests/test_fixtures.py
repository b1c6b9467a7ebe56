"""The shared fixtures (tests/conftest.py, tests/helpers/env.py): absent data or tools skip locally, fail under CI."""

from __future__ import annotations

from collections.abc import Callable

import pytest
from helpers.env import real_recording


@pytest.mark.parametrize(("ci", "outcome"), [("true", pytest.fail.Exception), ("", pytest.skip.Exception),
                                              ("false", pytest.skip.Exception), ("TRUE", pytest.fail.Exception)])
def test_absent_real_recording(monkeypatch: pytest.MonkeyPatch, ci: str, outcome: type[BaseException]) -> None:
    monkeypatch.setenv("CI", ci)
    with pytest.raises(outcome, match="no-such-scene"):
        real_recording("no-such-scene")


@pytest.mark.parametrize(("ci", "outcome"), [("true", pytest.fail.Exception), ("", pytest.skip.Exception)])
def test_absent_tool(monkeypatch: pytest.MonkeyPatch, require_tool: Callable[[str], str], ci: str,
                     outcome: type[BaseException]) -> None:
    monkeypatch.setenv("CI", ci)
    with pytest.raises(outcome, match="binpick-no-such-tool"):
        require_tool("binpick-no-such-tool")


def test_present_tool(require_tool: Callable[[str], str]) -> None:
    assert require_tool("sh").endswith("/sh")
