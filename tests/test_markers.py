"""Marker detection keeps the markers that lie as the board does: a part decoded as a board id never moves the ROI."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from daemon.board import ROI_MARKER_IDS, Board
from daemon.markers import MarkerDetector, consistent_markers, layout_residual_px, marker_centres
from tools.synth.generate import generate_frame
from tools.synth.part_spec import load_part_specs
from tools.synth.presets import PRESETS

PARTS = Path(__file__).resolve().parents[1] / "config" / "parts"


def _seen(board: Board, noise_px: float = 0.2) -> dict[int, np.ndarray]:
    """The board's marker corners as a camera tilted over it sees them, with sub-pixel noise."""
    rng = np.random.default_rng(4)
    H = np.array([[0.62, 0.05, 140.0], [-0.03, 0.58, 95.0], [2e-5, 4e-5, 1.0]])
    out = {}
    for i in board.markers:
        p = cv2.perspectiveTransform(board.corners_mm(i).reshape(-1, 1, 2).astype(np.float64), H).reshape(4, 2)
        out[i] = p + rng.normal(0.0, noise_px, p.shape)
    return out


def test_of_two_candidates_for_an_id_the_one_that_lies_as_the_board_does_is_kept() -> None:
    board = Board()
    true = _seen(board)
    false = true[0] + (190.0, 140.0)  # a pen's pattern decoded as marker 0, inside the bin
    assert layout_residual_px(true, board) < 1.0 and layout_residual_px({**true, 0: false}, board) > 10.0
    for order in ([false, true[0]], [true[0], false]):
        chosen = consistent_markers({0: order, **{i: [true[i]] for i in (1, 2, 3)}}, board)
        assert sorted(chosen) == [0, 1, 2, 3]
        np.testing.assert_array_equal(chosen[0], true[0])


def test_a_false_marker_whose_true_one_is_hidden_is_dropped_and_the_others_kept() -> None:
    board = Board()
    true = _seen(board)
    chosen = consistent_markers({0: [true[0] + (190.0, 140.0)], **{i: [true[i]] for i in (1, 2, 3)}}, board)
    assert sorted(chosen) == [1, 2, 3]  # marker 0 is then predicted from the board pose, as a hidden one
    assert consistent_markers({i: [true[i]] for i in (1, 2)}, board).keys() == {1, 2}  # too few to judge: kept


def test_a_generated_frame_with_a_false_marker_on_a_pen_keeps_the_true_roi() -> None:
    """Frame 186 of seed 26000 (pens and AA cells of the example specs): a pen's black body and yellow cap decode
    as marker 0 inside the bin, found before the true marker 0. Every marker centre must be the board's."""
    preset = replace(PRESETS["paper"], parts=load_part_specs([PARTS / "pens.toml", PARTS / "aa-cell.toml"]))
    board = Board()
    f = generate_frame(26000, 186, preset, board)
    detector = MarkerDetector(board)
    raw = detector._search(cv2.cvtColor(f.color, cv2.COLOR_BGR2GRAY), (0, 0))
    assert len(raw[0]) == 2  # the case: two candidates for marker 0
    centres = marker_centres(detector.detect(f.color))
    R, t = np.array(f.extra["synthetic"]["camera_pose"]["R"]), np.array(f.extra["synthetic"]["camera_pose"]["t"])
    truth, _ = cv2.projectPoints(np.c_[board.roi_centres_mm(), np.zeros(4)], cv2.Rodrigues(R)[0], t, f.K, None)
    for k, i in enumerate(ROI_MARKER_IDS):
        assert np.linalg.norm(centres[i] - truth.reshape(-1, 2)[k]) < 1.5, (i, centres[i], truth.reshape(-1, 2)[k])
