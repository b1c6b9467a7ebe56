"""Where the tests run: the project root, the real recordings in ``../shared/real``, and whether this is CI.

In a user's own clone ``../shared`` or a Debian tool may be missing: those tests skip and say why. Under
``CI=true`` the same absence is a failure, so a CI run can never turn green by skipping them.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[2]
SHARED_REAL = PROJECT_ROOT.parent / "shared" / "real"


def in_ci() -> bool:
    """True when running under CI (``CI=true``, as CI runs ``.ci/run``)."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def skip_or_fail(reason: str) -> None:
    """Skip the test locally; fail it under CI, where everything it needs must be present."""
    if in_ci():
        pytest.fail(f"{reason} (required under CI=true)", pytrace=False)
    pytest.skip(reason)


def real_recording(name: str) -> Path:
    """Path of ``../shared/real/<name>``, skipping (or failing under CI) when it is absent."""
    path = SHARED_REAL / name
    if not (path / "recording.json").is_file():
        skip_or_fail(f"real recording {path} not found (../shared/real beside the project root)")
    return path
