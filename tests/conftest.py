"""Shared fixtures: the real recording in ``../shared/real``, local tools and ur_rtde, each skipped locally when
missing and required in CI (``tests/helpers/env.py``). Shared code that is not a fixture lives in ``tests/helpers``.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from helpers.env import real_recording, skip_or_fail


@pytest.fixture
def real_scene() -> Path:
    """The labelled real D455 frame of the paper's cell, ``../shared/real/paper_scene_1``."""
    return real_recording("paper_scene_1")


@pytest.fixture
def require_tool() -> Callable[[str], str]:
    """``require_tool("mbpoll")`` → the tool's path; skips when missing locally, fails under CI."""

    def require(name: str) -> str:
        found = shutil.which(name)
        if found is None:
            skip_or_fail(f"tool {name!r} not found on PATH (Debian package; .ci/run installs it)")
        return str(found)

    return require


@pytest.fixture
def ur_rtde() -> None:
    """Require the real ur_rtde (``pip install -e '.[robot]'``): skip locally, fail under CI."""
    try:
        import rtde_io  # noqa: F401
        import rtde_receive  # noqa: F401
    except ImportError as exc:
        skip_or_fail(f"ur_rtde not importable ({exc}); install the 'robot' extra: pip install -e '.[robot]'")
