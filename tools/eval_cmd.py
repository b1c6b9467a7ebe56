"""Evaluate a model on a labelled recording (``binpick eval``): FORMATS.md §3 JSON, PR curves, annotated frames.

Runs the whole pipeline per frame (markers → ROI → detector → pose) as the daemon does, built by the daemon's own
code from ``--config`` (``[detector]``, ``[pose]``, ``[roi]``, ``[picking]``; the recording's board and lens
distortion); only the score threshold is the evaluation's, low enough for the whole PR curve, and picks are
taken above the daemon's. Frames whose markers cannot be resolved count their objects as missed. A ``.rbox``
image set gets a detection-only evaluation (its ``pose`` block has ``matched: 0``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from daemon.annotate import GREEN, RED, WHITE, YELLOW, draw_rboxes, put_label, scale_rboxes
from daemon.detect.detector import Detector
from daemon.detect.model_card import ModelError, card_path, load_card, write_card
from daemon.markers import MarkerDetector, locate_roi, warp_roi
from daemon.perception import Perception, PerceptionResult
from daemon.picking import PickRules, candidates, select_picks
from daemon.recording import Recording, RecordingError
from daemon.stage_timer import StageTimes
from tools import pipeline_args
from tools.evaluation.ap import EvalFrame, all_point_ap, ariou180, match_frame
from tools.evaluation.picks import FramePicks, frame_picks, picks_block
from tools.evaluation.pose_errors import LEANING_DEG
from tools.evaluation.report import (
    HardCase,
    build_report,
    class_block,
    evaluate,
    hard_cases,
    per_class,
    plot_pr_curves,
    pr_curves,
    write_report,
)
from tools.labels.rbox_set import read_rbox_set


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="a labelled recording or a .rbox image set")
    parser.add_argument("--json", required=True, help="where to write the FORMATS.md §3 report")
    parser.add_argument("--pose-method", choices=("metric", "paper"),
                        help="pose method (default: the configuration's [pose] method, metric without --config)")
    parser.add_argument("--plots", help="folder for the PR curves and annotated detections")
    parser.add_argument("--annotate", type=int, default=6, help="annotated frames written with --plots")
    parser.add_argument("--worst", type=int, default=10,
                        help="matched objects with the largest position errors listed in the report (with --plots, "
                             "their frames are drawn, as are the frames of every object never found)")
    parser.add_argument("--update-card", action="store_true", help="record the figures in the model card")
    pipeline_args.add_arguments(parser, "the daemon configuration whose pipeline is evaluated: [detector] (model, "
                                        "NMS, second stage; its score_threshold is the picks'), [pose], [roi] and "
                                        "[picking] (default: the built-in defaults)", score_threshold=0.05,
                                score_help="default 0.05: AP needs the whole PR curve; the daemon uses the "
                                           "configuration's or the card's operating threshold")


def _figure(roi: np.ndarray, frame: EvalFrame, label: str, focus: Sequence[int] = (),
            min_score: float = 0.0) -> np.ndarray:
    """ROI ×2: ground truth (yellow), detections (green true / red false positive at ArIoU 0.5), scores.

    With ``focus`` (ground-truth indices), those objects are labelled and the detections drawn are the ones
    above ``min_score`` or overlapping them (ArIoU180 > 0.3): the boxes that explain what happened there.
    """
    m = match_frame(frame.det_boxes, frame.det_scores, frame.gt_boxes, frame.gt_difficult, ariou180, 0.5)
    img = draw_rboxes(roi, frame.gt_boxes, color=YELLOW, scale=2.0)
    shown = frame.det_scores >= min_score
    if len(focus):
        img = draw_rboxes(img, scale_rboxes(frame.gt_boxes[list(focus)], 2.0), color=WHITE, thickness=2,
                          labels=[f"object {g}" for g in focus])
        if len(frame.det_boxes):
            shown |= (ariou180(frame.det_boxes, frame.gt_boxes[list(focus)]) > 0.3).any(axis=1)
    det = scale_rboxes(frame.det_boxes, 2.0)
    for ok in (True, False):
        pick = (m.tp.astype(bool) == ok) & shown
        img = draw_rboxes(img, det[pick], color=GREEN if ok else RED, thickness=2,
                          labels=[f"{s:.2f}" for s in frame.det_scores[pick]])
    put_label(img, label, (8, 20), size=0.5)
    return img


def _picks(result: PerceptionResult, perception: Perception, rules: PickRules, operating: float, depth: np.ndarray,
           K: np.ndarray) -> list[int]:
    """The detections (indices) the daemon would offer the robot, in pick order: of those it has, the ones above
    its ``operating`` threshold (above the card's, the evaluation's boxes and poses are the daemon's), each
    class's fingers at its own grasp depth (``perception``'s sizes)."""
    if result.view is None or result.view.pose is None:
        return []
    det = result.detections
    above = [c for c in candidates(det, result.poses, perception.sizes_of(det.class_ids)) if c.score > operating]
    return select_picks(above, rules, depth_mm=depth, K=K, board_pose=result.view.pose).order


def class_ids(names: Sequence[str], classes: list[str]) -> np.ndarray:
    """The class id of each label's class name: its place in ``classes`` (the model card's, from 1). A name the
    model does not know is appended to ``classes``: a class of its own, which no detection can match, so that its
    objects count as missed (in its AP, and through it in the mean)."""
    classes += [n for n in dict.fromkeys(names) if n not in classes]
    return np.array([classes.index(n) + 1 for n in names], np.int64)


def _recording_frames(args: argparse.Namespace, rec: Recording, perception: Perception, rules: PickRules,
                      plots: Path | None, operating: float, classes: list[str]
                      ) -> tuple[list[EvalFrame], list[str], StageTimes, list[FramePicks]]:
    """Each labelled frame's evaluation input, its name (frame number), the stage timings and the errors of the
    picks the daemon would offer; label classes the model does not know are added to ``classes``."""
    dist = rec.info.camera.dist
    frames, timings, picks = [], StageTimes(), []
    labelled = [i for i in rec.indices if "objects" in rec.read_meta(i)]
    for n, i in enumerate(tqdm(labelled, desc="eval", unit="frame", disable=None)):
        f = rec.read(i)
        objs = f.objects or []
        result = perception.process(f.color, f.depth, f.K, dist)
        timings.add(result.timings_ms)
        gt_pos = np.array([o.position_mm for o in objs], float).reshape(-1, 3) if objs else np.zeros((0, 3))
        ef = EvalFrame(result.detections.boxes, result.detections.scores,
                       np.array([o.rbox for o in objs], float).reshape(-1, 5),
                       np.array([o.difficult for o in objs], bool), det_classes=result.detections.class_ids,
                       gt_classes=class_ids([o.class_name for o in objs], classes),
                       det_position_mm=np.array([p.position_mm for p in result.poses], float).reshape(-1, 3),
                       det_yaw_deg=np.array([p.yaw_deg for p in result.poses], float),
                       gt_position_mm=gt_pos, gt_yaw_deg=np.array([o.yaw_deg or 0.0 for o in objs], float),
                       det_tilt_deg=np.array([p.tilt_deg for p in result.poses], float),
                       gt_tilt_deg=np.array([np.nan if o.tilt_deg is None else o.tilt_deg for o in objs], float))
        frames.append(ef)
        order = _picks(result, perception, rules, operating, f.depth, f.K)
        picks.append(frame_picks(ef.det_position_mm[order], ef.det_yaw_deg[order], gt_pos, ef.gt_yaw_deg))
        if plots is not None and n < args.annotate and result.roi is not None:
            cv2.imwrite(str(plots / f"detections_{i:06d}.png"), _figure(result.roi, ef, f"frame {i}"))
    return frames, [f"{i:06d}" for i in labelled], timings, picks


def _rbox_frames(args: argparse.Namespace, detector: Detector, plots: Path | None, classes: list[str]
                 ) -> tuple[list[EvalFrame], list[str]]:
    """Each image's evaluation input and its name; the set's classes the model does not know are added to
    ``classes``."""
    rs = read_rbox_set(args.dataset)
    names = rs.classes or ["pen"]  # a set without class names labels the one class, as binpick train reads it
    frames = []
    for n, item in enumerate(tqdm(rs.images, desc="eval", unit="image", disable=None)):
        roi = cv2.imread(str(item.image), cv2.IMREAD_COLOR)
        if roi is None or roi.shape[:2] != (detector.size, detector.size):
            raise ValueError(f"{item.image}: expected a {detector.size}x{detector.size} ROI image")
        det = detector.detect(roi)
        ef = EvalFrame(det.boxes, det.scores, item.boxes, np.zeros(len(item.boxes), bool),
                       det_classes=det.class_ids,
                       gt_classes=class_ids([names[int(c) - 1] if 1 <= c <= len(names) else str(int(c))
                                             for c in item.class_ids], classes))
        frames.append(ef)
        if plots is not None and n < args.annotate:
            cv2.imwrite(str(plots / f"detections_{item.image.stem}.png"), _figure(roi, ef, item.image.name))
    return frames, [item.image.stem for item in rs.images]


def _roi_reader(dataset: str, size_px: int) -> Callable[[str], np.ndarray | None]:
    """A function giving the ROI image of one frame (recording frame number) or image (``.rbox`` stem) of the
    data set: markers and warp only, the detections being those already evaluated."""
    if (Path(dataset) / "recording.json").is_file():
        rec = Recording(dataset)
        markers = MarkerDetector(rec.info.board)

        def recorded(name: str) -> np.ndarray | None:
            f = rec.read(int(name))
            view = locate_roi(markers, f.color, f.K, rec.info.camera.dist, size_px)
            return None if view is None else warp_roi(f.color, view.H, size_px)
        return recorded
    images = {item.image.stem: item.image for item in read_rbox_set(dataset).images}
    return lambda name: cv2.imread(str(images[name]), cv2.IMREAD_COLOR)


def _hard_case_figures(args: argparse.Namespace, detector: Detector, plots: Path, frames: list[EvalFrame],
                       names: list[str], missed: list[HardCase], worst: list[HardCase]) -> None:
    """``missed_<frame>.png`` for every frame with an object never found, ``worst_<frame>.png`` for the frames of
    the largest position errors: the pictures to look at first when improving a model."""
    roi_of = _roi_reader(args.dataset, detector.size)
    for prefix, cases in (("missed", missed), ("worst", worst)):
        by_frame: dict[int, list[HardCase]] = {}
        for c in cases:
            by_frame.setdefault(c.frame, []).append(c)
        for n, cs in by_frame.items():
            roi = roi_of(names[n])
            if roi is None:
                continue
            what = ", ".join(f"object {c.object}" + (f" {c.position_error_mm:.1f} mm off"
                                                     if np.isfinite(c.position_error_mm) else "") for c in cs)
            label = f"{names[n]}: " + ("never found: " if prefix == "missed" else "") + what
            figure = _figure(roi, frames[n], label, [c.object for c in cs], detector.sure_score)
            cv2.imwrite(str(plots / f"{prefix}_{names[n]}.png"), figure)


def _stat(value: float | None) -> str:
    """A statistic for the console: two decimals, or "n/a" over nothing (``null`` in the JSON)."""
    return "n/a" if value is None else f"{value:.2f}"


def main(args: argparse.Namespace) -> int:
    if args.update_card and args.no_second_stage:
        print("error: --update-card records the model as its card has it: not with --no-second-stage", file=sys.stderr)
        return 2
    if args.worst < 0:
        print(f"error: --worst {args.worst}: the number of worst matches to list must be 0 or more", file=sys.stderr)
        return 2
    try:
        configured = pipeline_args.configured(args)
        config = pipeline_args.with_options(configured, args)
        if args.pose_method:
            config = dataclasses.replace(config, pose=dataclasses.replace(config.pose, method=args.pose_method))
        is_recording = (Path(args.dataset) / "recording.json").is_file()
        rec = Recording(args.dataset) if is_recording else None
        perception = Perception.from_config(config, board=rec.info.board if rec else None)
    except pipeline_args.STARTUP_ERRORS as e:
        return pipeline_args.startup_failure(e)
    detector = perception.detector
    if Path(args.json).resolve() == card_path(detector.model_path).resolve():
        print(f"error: --json {args.json} would overwrite the model's card; choose another file", file=sys.stderr)
        return 2
    rules = config.picking
    plots = Path(args.plots) if args.plots else None
    if plots is not None:
        plots.mkdir(parents=True, exist_ok=True)
    picks: list[FramePicks] = []
    classes = list(detector.card.classes)
    try:
        if rec is not None:
            operating = configured.detector.score_threshold or detector.sure_score
            frames, names, timings, picks = _recording_frames(args, rec, perception, rules, plots, operating,
                                                              classes)
        else:
            (frames, names), timings = _rbox_frames(args, detector, plots, classes), StageTimes()
    except (ModelError, RecordingError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    evaluation = evaluate(frames)
    pose_method = config.pose.method
    report = build_report(evaluation, model=str(detector.model_path),
                          pose_method=pose_method if is_recording else "none")
    report["score_threshold"] = detector.score_threshold
    report["nms_iou"] = detector.nms_iou
    report["nms_iou_unsure"] = detector.nms_iou_unsure
    report["never_found"] = {f"{t:.1f}": n for t, n in evaluation.never_found.items()}
    report["ap_all_point"] = {f"{t:.1f}": all_point_ap(r) for t, r in evaluation.ap11.items()}
    missed, worst = hard_cases(frames, evaluation, args.worst)
    report["never_found_objects"] = [{"frame": names[c.frame], "object": c.object} for c in missed]
    if is_recording:
        report["worst_position_errors"] = [{"frame": names[c.frame], "object": c.object, "score": round(c.score, 3),
                                            "position_error_mm": round(c.position_error_mm, 2)} for c in worst]
        report["picks"] = picks_block(picks, rules)
    report["per_class"] = {name: class_block(e) for name, e in
                           per_class(frames, dict(enumerate(classes, start=1))).items()}
    if timings:
        report["stages_ms_median"] = timings.median()
    write_report(args.json, report)
    if plots is not None:
        plot_pr_curves(pr_curves(evaluation), plots / "pr_curves.png")
        _hard_case_figures(args, detector, plots, frames, names, missed, worst)
    ap = report["ap11"]
    pose = report["pose"]
    print(f"{report['frames']} frames, {report['objects']} objects ({report['difficult']} difficult), "
          f"{report['detections']} detections")
    print("AP11 " + "  ".join(f"{t}: {ap[t]:.3f}" for t in ("0.1", "0.3", "0.5", "0.7", "0.9"))
          + f"  | polygon IoU 0.5: {report['ap11_polygon_iou50']:.3f}")
    print(f"never found at ArIoU 0.5: {evaluation.never_found[0.5]} of "
          f"{report['objects'] - report['difficult']} objects (difficult ones aside)")
    if pose["matched"]:
        pe, oe = pose["position_error_mm"], pose["orientation_error_deg"]
        print(f"pose ({pose_method}, {pose['matched']} matched): position mean {pe['mean']:.2f} / max "
              f"{pe['max']:.2f} mm, |h| {pose['axis_abs_error_mm']['h']:.2f} mm, yaw mean {oe['mean']:.2f}°, "
              f"90° swaps {pose['swapped_90']}")
        if "tilt_error_deg" in pose:
            te, tl = pose["tilt_error_deg"], pose["tilt_error_deg_leaning"]
            print(f"tilt error mean {_stat(te['mean'])} / p95 {_stat(te['p95'])}° over {te['matched']}; leaning "
                  f"(|tilt| >= {LEANING_DEG:g}°) mean {_stat(tl['mean'])} / p95 {_stat(tl['p95'])}° over "
                  f"{tl['matched']}")
    if is_recording:
        pk = report["picks"]
        first, every = pk["first"], pk["all"]
        print(f"picks (min score {rules.min_score:g}, {rules.order} first): {pk['frames_with_pick']} of {pk['frames']} "
              f"frames; first pick mean {_stat(first['position_error_mm']['mean'])} / max "
              f"{_stat(first['position_error_mm']['max'])} mm from the nearest part, {first['over_15_mm']} over 15 mm; "
              f"all {every['picks']} picks, {every['over_15_mm']} over 15 mm")
    unknown = classes[len(detector.card.classes):]
    if len(classes) > 1:
        print("per class: " + "  ".join(f"{c}: AP11 0.5 {b['ap11']['0.5']:.3f} over {b['objects']} objects"
                                        for c, b in report["per_class"].items())
              + (f" ({', '.join(unknown)}: not a class of the model, counted as missed)" if unknown else ""))
    print(f"report: {args.json}" + (f"; plots: {plots}" if plots else ""))
    if args.update_card:
        path = card_path(detector.model_path)
        card = load_card(path)
        key = f"{Path(args.dataset).name}/{report['pose_method']}"
        figures = {k: v for k, v in report.items() if k not in ("never_found_objects", "worst_position_errors")}
        write_card(dataclasses.replace(card, metrics={**card.metrics, key: figures}), path)  # figures, not lists
    return 0
