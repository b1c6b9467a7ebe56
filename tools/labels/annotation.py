"""What every label format converts into: one image's rotated boxes with class names, and located errors."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


class LabelError(ValueError):
    """A malformed or inconsistent label file; the message names the file and, when known, the line."""

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path, self.line = str(path), line
        super().__init__(f"{path}:{line}: {message}" if line is not None else f"{path}: {message}")


@dataclass(frozen=True)
class Annotation:
    """The objects of one annotation file, boxes already normalised to FORMATS.md rboxes (ROI/image pixels)."""

    source: Path
    """The annotation file itself (named in errors)."""
    boxes: np.ndarray
    """(N, 5) float64 ``[cx, cy, length, width, angle_deg]``."""
    class_names: list[str]
    difficult: np.ndarray
    """(N,) bool: the format's own 'difficult' flag (DOTA column 10, roLabelImg ``<difficult>``)."""
    image_name: str | None = None
    """The image file the annotation names (roLabelImg ``<filename>``), if it names one."""
