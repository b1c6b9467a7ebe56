"""Demo: generate a few paper-like scenes, find the markers, warp the ROI and save an annotated preview.

It shows the data the detector is trained and evaluated on: the camera frame with its markers, and the
300 px ROI with the ground-truth boxes (the README's picture comes from it).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from daemon.annotate import draw_markers, draw_rboxes, put_label
from daemon.board import ROI_MARKER_IDS
from daemon.markers import MarkerDetector, locate_roi, marker_centres, warp_roi
from daemon.recording import Recording
from tools.synth.generate import generate


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    parser.add_argument("--frames", type=int, default=4, help="frames to generate (default 4)")
    parser.add_argument("--seed", type=int, default=2026, help="dataset seed (default 2026)")


def preview(rec: Recording, index: int) -> np.ndarray:
    """Camera frame (markers) beside the ROI ×2 (ground-truth boxes), one picture."""
    frame = rec.read(index)
    board, size = rec.info.board, rec.info.roi_size_px
    view = locate_roi(MarkerDetector(board), frame.color, frame.K, rec.info.camera.dist, size)
    corners = view.corners if view else {}
    left = draw_markers(frame.color, corners, dict(zip(ROI_MARKER_IDS, view.centres_px, strict=True)) if view else {})
    if view is None:
        right = np.zeros((480, 600, 3), np.uint8)
        put_label(right, "markers not resolved", (20, 40))
    else:
        roi = warp_roi(frame.color, view.H, size)
        boxes = np.array([o.rbox for o in frame.objects or []]).reshape(-1, 5)
        objects = frame.objects or []
        labels = [f"{k} h={o.position_mm[2]:.0f}" if o.position_mm else str(k) for k, o in enumerate(objects)]
        right = draw_rboxes(roi, boxes, labels=labels, scale=2.0)
        right = cv2.copyMakeBorder(right, 0, max(0, 480 - right.shape[0]), 0, 0, cv2.BORDER_CONSTANT)[:480]
    put_label(left, f"frame {index}: {len(corners)} of 4 markers detected", (8, 20), size=0.5)
    put_label(right, f"ROI {size} px, {len(frame.objects or [])} pens (ground truth)", (8, 20), size=0.5)
    return np.hstack([left, right])


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    rec_dir = out / "recording"
    generate(rec_dir, args.frames, args.seed, "paper")
    rec = Recording(rec_dir)
    for i in rec.indices:
        frame = rec.read(i)
        corners = MarkerDetector(rec.info.board).detect(frame.color)
        centres = marker_centres(corners)
        print(f"frame {i}: markers {sorted(centres)}, {len(frame.objects or [])} pens: " + ", ".join(
            f"({o.position_mm[0]:.0f}, {o.position_mm[1]:.0f}, {o.position_mm[2]:.0f}) mm yaw {o.yaw_deg:.0f}°"
            for o in frame.objects or []))
    path = out / "preview.png"
    cv2.imwrite(str(path), np.vstack([preview(rec, i) for i in rec.indices[:2]]))
    print(f"preview: {path}")
    return 0
