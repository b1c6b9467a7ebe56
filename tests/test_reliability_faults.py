"""The fault matrix against daemon subprocesses: each row must show the expected behaviour."""

from __future__ import annotations

import pytest
from helpers.env import PROJECT_ROOT

from tools.reliability.faults import MATRIX, run_row

DEMO = PROJECT_ROOT / "config" / "demo.toml"

pytestmark = pytest.mark.slow  # each row starts and stops daemon subprocesses


@pytest.mark.parametrize("name", list(MATRIX))
def test_fault_row(name: str) -> None:
    row = run_row(name, DEMO)
    assert row.passed, f"{row.fault}: expected {row.expected}; observed {row.observed}; picks {row.picks}"
    assert not row.picks.startswith("FAIL")
