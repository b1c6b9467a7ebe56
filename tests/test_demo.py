"""The demo command and the annotation helpers it draws with."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from daemon.annotate import draw_rboxes
from tools.cli import main as cli


def test_draw_rboxes_outlines_the_box_where_it_is() -> None:
    img = np.zeros((100, 200, 3), np.uint8)
    out = draw_rboxes(img, np.array([[100, 50, 80, 20, 0.0]]), color=(0, 255, 0))
    assert img.max() == 0  # input untouched
    assert out[40, 100, 1] > 100 and out[60, 100, 1] > 100  # long sides at y = 40 and 60
    assert out[50, 60, 1] > 100 and out[50, 140, 1] > 100  # short sides at x = 60 and 140
    assert out[45, 80, 1] == 0  # inside, off the axis line
    big = draw_rboxes(img, np.array([[100, 50, 80, 20, 90.0]]), color=(0, 255, 0), scale=2.0)
    assert big.shape == (200, 400, 3)
    assert big[2 * 50 + 1, 2 * 90, 1] > 100  # vertical box: long sides at x = 90, 110 (×2)


def test_demo_writes_a_preview(tmp_path: Path) -> None:
    assert cli(["demo", "--out", str(tmp_path), "--frames", "1", "--seed", "3"]) == 0
    preview = cv2.imread(str(tmp_path / "preview.png"))
    assert preview is not None and preview.shape[0] == 480 and preview.shape[1] > 640
