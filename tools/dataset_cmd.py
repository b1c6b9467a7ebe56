"""``binpick dataset check|roi|show``: validate and summarise a recording, warp its frames into a .rbox ROI set,
or draw its labels on each frame's ROI.

``check`` reads every frame (images included) through ``daemon.recording`` and also checks the ground-truth
rbox convention (FORMATS.md §1: length >= width > 0, angle in [0, 180)); the first problem is one error line
naming the file, and exit code 1. ``roi`` finds the markers of each frame, predicting hidden ones from the
board pose (``daemon.markers.roi_centres``), warps the colour image to the S × S ROI and writes it with the
frame's ground-truth rboxes (already in ROI pixels, scaled when S differs from the recording's ``roi.size_px``).
``show`` draws each labelled frame's ROI (×2) with its boxes, one colour per class, and each object's grasp
point (``position_mm`` seen through the camera): a look at what a recording or a part spec's scenes label.
Frames whose markers cannot be resolved, or that have no ground truth, are skipped and counted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from daemon.annotate import draw_rboxes, put_label, scale_rboxes
from daemon.markers import MarkerDetector, RoiView, locate_roi, project_board_points, warp_roi
from daemon.recording import GroundTruthObject, Recording, RecordingError
from tools.cli import int_at_least
from tools.labels.annotation import LabelError
from tools.labels.import_cmd import add_classes_option
from tools.labels.rbox_set import RboxSetWriter, class_ids


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``binpick dataset``: the ``check``, ``roi`` and ``show`` actions."""
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    check = actions.add_parser("check", help="validate a recording (reads every frame) and print a summary",
                               description="Validate a recording and print a summary; exit 1 on any problem.")
    check.add_argument("dir", type=Path, metavar="DIR", help="recording directory")
    check.add_argument("--json", action="store_true", help="print the summary as JSON instead of text")
    check.set_defaults(_action=_run_check)
    roi = actions.add_parser("roi", help="warp every frame into a ROI image and write a .rbox set",
                             description="Warp each frame into its ROI and write a .rbox set with the ground truth.")
    roi.add_argument("dir", type=Path, metavar="DIR", help="recording directory with ground truth")
    roi.add_argument("--out", type=Path, required=True, metavar="SET", help="output .rbox set (new or empty folder)")
    roi.add_argument("--size", type=int_at_least(32), metavar="S", help="ROI side in pixels (default: the recording's)")
    add_classes_option(roi)
    roi.set_defaults(_action=_run_roi)
    show = actions.add_parser("show", help="draw each labelled frame's ROI with its boxes, classes and grasp points",
                              description="Write OUT/NNNNNN.png per labelled frame: its ROI (x2) with each object's "
                                          "box (a colour per class, thin where difficult) and grasp point (a cross).")
    show.add_argument("dir", type=Path, metavar="DIR", help="recording directory with ground truth")
    show.add_argument("--out", type=Path, required=True, metavar="FOLDER", help="folder for the pictures")
    show.add_argument("--frames", type=int_at_least(1), metavar="N", help="the first N labelled frames (default all)")
    show.set_defaults(_action=_run_show)


def main(args: argparse.Namespace) -> int:
    """Run the chosen action; any problem is one ``error:`` line on stderr and exit code 1."""
    try:
        return args._action(args)
    except (RecordingError, LabelError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


def summarise(rec: Recording) -> dict[str, Any]:
    """Read every frame of ``rec`` and return the summary ``check`` prints; raises :class:`RecordingError`."""
    if not len(rec):
        raise RecordingError(rec.root / "frames", "no frames (no NNNNNN.json)")
    with_gt = objects = difficult = valid = pixels = 0
    for frame in tqdm(rec, total=len(rec), desc="check", unit="frame", disable=None):
        valid += int(np.count_nonzero(frame.depth))
        pixels += frame.depth.size
        if frame.objects is None:
            continue
        with_gt += 1
        objects += len(frame.objects)
        difficult += sum(o.difficult for o in frame.objects)
        for k, o in enumerate(frame.objects):
            _, _, length, width, angle = o.rbox
            if not (length >= width > 0 and 0.0 <= angle < 180.0):
                raise RecordingError(rec.frame_path(frame.index, "json"),
                                     f"objects[{k}].rbox {list(o.rbox)}: expected length >= width > 0 and "
                                     "angle_deg in [0, 180) (FORMATS.md §1)")
    cam = rec.info.camera
    return {
        "recording": str(rec.root),
        "source": rec.info.source,
        "camera": {"width": cam.width, "height": cam.height, "K": cam.K.tolist(), "depth_unit_mm": cam.depth_unit_mm},
        "board": rec.info.board.to_json(),
        "roi_size_px": rec.info.roi_size_px,
        "frames": len(rec),
        "frames_with_ground_truth": with_gt,
        "objects": objects,
        "difficult": difficult,
        "depth_valid_fraction": round(valid / pixels, 4),
    }


def _run_check(args: argparse.Namespace) -> int:
    s = summarise(Recording(args.dir))
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    cam, board = s["camera"], s["board"]
    (fx, _, cx), (_, fy, cy), _ = cam["K"]
    markers = ", ".join(f"{i} ({x:g}, {y:g})" for i, (x, y) in board["markers"].items())
    print(f"recording  {s['recording']}\n"
          f"source     {s['source']}\n"
          f"camera     {cam['width']}x{cam['height']}, K fx {fx:g} fy {fy:g} cx {cx:g} cy {cy:g}, "
          f"depth unit {cam['depth_unit_mm']:g} mm\n"
          f"board      {board['dictionary']}, {board['marker_size_mm']:g} mm markers at {markers} mm; "
          f"ROI {s['roi_size_px']} px\n"
          f"frames     {s['frames']}, {s['frames_with_ground_truth']} with ground truth\n"
          f"objects    {s['objects']}, {s['difficult']} difficult (visible_fraction < 0.5)\n"
          f"depth      {100 * s['depth_valid_fraction']:.1f} % of pixels valid")
    return 0


def _run_roi(args: argparse.Namespace) -> int:
    rec = Recording(args.dir)
    size = args.size or rec.info.roi_size_px
    scale = np.array([size / rec.info.roi_size_px] * 4 + [1.0])
    labelled = {}  # read every frame's labels first: a bad class name must not leave a half-written set
    for i in rec.indices:
        objects = rec.read_meta(i).get("objects")
        if objects is not None:
            ids = class_ids([o.class_name for o in objects], args.classes, rec.frame_path(i, "json"))
            labelled[i] = (np.array([o.rbox for o in objects], dtype=np.float64).reshape(-1, 5) * scale, ids)
    detector = MarkerDetector(rec.info.board)
    writer = RboxSetWriter(args.out, args.classes)
    unresolved: list[int] = []
    predicted = objects_written = 0
    for i in tqdm(sorted(labelled), desc="roi", unit="frame", disable=None):
        frame = rec.read(i)
        view = locate_roi(detector, frame.color, frame.K, rec.info.camera.dist, size)
        if view is None:
            unresolved.append(i)
            continue
        predicted += bool(view.predicted)
        boxes, ids = labelled[i]
        writer.add(f"{i:06d}.png", warp_roi(frame.color, view.H, size), boxes, ids)
        objects_written += len(boxes)
    written = len(labelled) - len(unresolved)
    print(f"wrote {written} ROI images ({size}x{size} px, {objects_written} objects) to {args.out}; "
          f"{predicted} with markers predicted from the board pose")
    return _skipped(args.dir, len(rec), len(labelled), unresolved, written)


def _skipped(directory: Path, frames: int, labelled: int, unresolved: list[int], written: int) -> int:
    """Say which frames a per-frame action skipped (no ground truth, markers unresolved); exit 1 if none was left."""
    if frames > labelled:
        print(f"skipped {frames - labelled} frames without ground truth")
    if unresolved:
        shown = ", ".join(f"{i:06d}" for i in unresolved[:10]) + (", ..." if len(unresolved) > 10 else "")
        print(f"skipped {len(unresolved)} frames whose markers could not be resolved: {shown}")
    if not written:
        print(f"error: {directory}: no frame with ground truth and resolvable markers", file=sys.stderr)
        return 1
    return 0


CLASS_COLOURS = ((0, 215, 255), (255, 170, 60), (60, 200, 60), (200, 90, 255), (40, 40, 230), (255, 255, 255))
"""BGR colours of a picture's classes, in the order of their names; they repeat past six classes."""
SHOW_SCALE = 2.0


def grasp_points_roi(view: RoiView, positions_mm: np.ndarray, K: np.ndarray, dist: np.ndarray | None
                     ) -> np.ndarray:
    """ROI pixels (N, 2) where the camera sees the points ``positions_mm`` (N, 3) (FORMATS.md §2: board x, y and
    the height above the table); needs the board pose of ``view``."""
    if view.pose is None:
        raise ValueError("the board pose is unknown: the points cannot be projected")
    pts = np.asarray(positions_mm, dtype=np.float64).reshape(-1, 3) * (1.0, 1.0, -1.0)  # board z: into the table
    image = project_board_points(view.pose, pts, K, dist)
    return cv2.perspectiveTransform(image.reshape(-1, 1, 2), view.H).reshape(-1, 2)


def labels_picture(roi: np.ndarray, objects: list[GroundTruthObject], grasp_px: np.ndarray,
                   colours: dict[str, tuple[int, int, int]]) -> np.ndarray:
    """The ROI ×2 with each object's box in its class's colour (labelled with the class; thin where difficult)
    and a cross at its grasp point (``grasp_px``: ROI pixels, one row per object, NaN where it has none)."""
    img = cv2.resize(roi, None, fx=SHOW_SCALE, fy=SHOW_SCALE, interpolation=cv2.INTER_LINEAR)
    for o, g in zip(objects, np.asarray(grasp_px, dtype=np.float64).reshape(-1, 2), strict=True):
        colour = colours[o.class_name]
        label = o.class_name + (" (difficult)" if o.difficult else "")
        img = draw_rboxes(img, scale_rboxes(np.array([o.rbox]), SHOW_SCALE), color=colour, labels=[label],
                          thickness=1 if o.difficult else 2)
        if np.isfinite(g).all():
            centre = np.rint(g * SHOW_SCALE + (SHOW_SCALE - 1) / 2).astype(int)
            cv2.drawMarker(img, (int(centre[0]), int(centre[1])), colour, cv2.MARKER_CROSS, 10, 2, cv2.LINE_AA)
    return img


def _run_show(args: argparse.Namespace) -> int:
    rec = Recording(args.dir)
    labelled = {i: objects for i in rec.indices if (objects := rec.read_meta(i).get("objects")) is not None}
    chosen = sorted(labelled)[:args.frames]
    names = sorted({o.class_name for i in chosen for o in labelled[i]})
    colours = {n: CLASS_COLOURS[k % len(CLASS_COLOURS)] for k, n in enumerate(names)}
    detector = MarkerDetector(rec.info.board)
    size, dist = rec.info.roi_size_px, rec.info.camera.dist
    args.out.mkdir(parents=True, exist_ok=True)
    unresolved: list[int] = []
    for i in tqdm(chosen, desc="show", unit="frame", disable=None):
        frame = rec.read(i)
        view = locate_roi(detector, frame.color, frame.K, dist, size)
        if view is None or view.pose is None:
            unresolved.append(i)
            continue
        objects = labelled[i]
        positions = np.array([o.position_mm or (np.nan,) * 3 for o in objects], dtype=np.float64).reshape(-1, 3)
        img = labels_picture(warp_roi(frame.color, view.H, size), objects,
                             grasp_points_roi(view, positions, frame.K, dist), colours)
        put_label(img, f"frame {i}: " + ", ".join(f"{sum(o.class_name == n for o in objects)} {n}" for n in names),
                  (8, 20), size=0.5)
        cv2.imwrite(str(args.out / f"{i:06d}.png"), img)
    written = len(chosen) - len(unresolved)
    print(f"wrote {written} pictures ({', '.join(names) or 'no objects'}) to {args.out}")
    return _skipped(args.dir, len(rec), len(labelled), unresolved, written)
