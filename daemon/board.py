"""The marker board: ArUco dictionary, marker size and marker centres in board millimetres (FORMATS.md §2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

ROI_MARKER_IDS = (0, 1, 2, 3)
"""Markers whose centres map to the ROI corners (0,0), (S,0), (0,S), (S,S)."""

_CORNER_SIGNS = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)


def aruco_dictionary_names() -> list[str]:
    """All predefined ArUco dictionary names OpenCV knows (``DICT_4X4_50`` …)."""
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))


@dataclass(frozen=True)
class Board:
    """Four (or more) ArUco markers fixed in the cell; marker i's centre at ``markers[i]`` (mm, board frame)."""

    dictionary: str = "DICT_ARUCO_ORIGINAL"
    marker_size_mm: float = 48.0
    markers: dict[int, tuple[float, float]] = field(
        default_factory=lambda: {0: (0.0, 0.0), 1: (550.0, 0.0), 2: (0.0, 550.0), 3: (550.0, 550.0)}
    )

    def aruco_dictionary(self) -> cv2.aruco.Dictionary:
        """The OpenCV dictionary object for :attr:`dictionary`."""
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def centre_mm(self, marker_id: int) -> np.ndarray:
        """Marker centre (x, y) in board mm."""
        return np.asarray(self.markers[marker_id], dtype=np.float64)

    def corners_mm(self, marker_id: int) -> np.ndarray:
        """The 4 corners (x, y) in ArUco order TL, TR, BR, BL; markers are upright (top edge toward −y)."""
        return self.centre_mm(marker_id) + _CORNER_SIGNS * (self.marker_size_mm / 2.0)

    def roi_centres_mm(self) -> np.ndarray:
        """Centres of markers 0..3 as a (4, 2) array, in ROI-corner order."""
        return np.stack([self.centre_mm(i) for i in ROI_MARKER_IDS])

    def problems(self) -> list[tuple[str, str]]:
        """What is wrong with this board, as (key, message) pairs; empty when it is usable."""
        out = []
        if self.dictionary not in aruco_dictionary_names():
            out.append(("dictionary", f"unknown ArUco dictionary {self.dictionary!r}"))
        if self.marker_size_mm <= 0:
            out.append(("marker_size_mm", "expected a positive size in mm"))
        missing = [i for i in ROI_MARKER_IDS if i not in self.markers]
        if missing:
            out.append(("markers", f"markers {missing} missing; IDs 0..3 define the ROI"))
        return out

    def to_json(self) -> dict[str, Any]:
        """The recording.json ``board`` object."""
        return {
            "dictionary": self.dictionary,
            "marker_size_mm": self.marker_size_mm,
            "markers": {str(k): [float(v[0]), float(v[1])] for k, v in sorted(self.markers.items())},
        }
