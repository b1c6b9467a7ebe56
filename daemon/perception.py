"""One perception cycle, the same for the daemon, ``binpick eval`` and ``binpick bench``.

markers → ROI (homography, board pose) → warp (colour, and the height map where the network or its second stage
takes it) → network → decode + NMS → second stage (each box re-boxed from its own crop, if the model card has
one) → edge angle refinement → back to the image (paper Eq. 8) → pose of every detection, and each box moved
along its part to where the pose's depth put the part's middle; each stage timed. With a commissioning baseline
the markers are also checked for drift: moved markers, or fewer than two agreeing, stop the cycle before
detection; hidden markers with the visible ones agreeing use the baseline's homography.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from daemon.board import Board
from daemon.calibration import MarkerBaseline
from daemon.config import Config
from daemon.detect.detector import Detector, detector_for
from daemon.detect.model_card import ModelCard, ModelError, card_path
from daemon.detect.postprocess import Detections
from daemon.detect.refine import refine_angles
from daemon.drift import MarkerCheck, MarkerState, check_markers
from daemon.height_map import roi_height_map
from daemon.markers import MarkerDetector, RoiView, locate_roi, marker_centres, roi_homography, warp_roi
from daemon.pose import Pose
from daemon.pose.metric import boxes_in_roi, metric_poses
from daemon.pose.paper import paper_pose
from daemon.pose.sizes import ClassSizes, PartSizes, class_sizes, grasp_depth_problem, grasp_point
from daemon.pose.tuning import (
    DEFAULT_TUNING,
    PART_LENGTH_MM,
    PART_THICKNESS_MM,
    PoseTuning,
    class_tunings,
    unknown_classes,
)
from daemon.projection import camera_height_mm, outlines_px
from daemon.stage_timer import StageTimer

PoseMethod = Literal["metric", "paper"]
STAGES = ("markers", "warp", "infer", "decode_nms", "pose", "total")
ClassIds = Sequence[int] | np.ndarray
"""Class ids, as detections number the model card's classes (from 1)."""


@dataclass
class PerceptionResult:
    """What one frame gave: where the ROI is, the detections (ROI px), their poses, and stage timings."""

    view: RoiView | None
    roi: np.ndarray | None
    detections: Detections
    poses: list[Pose]
    timings_ms: dict[str, float] = field(default_factory=dict)
    markers: MarkerCheck | None = None
    """The drift check against the baseline (None without a baseline)."""

    def outlines_px(self) -> np.ndarray:
        """Each detection's corners in camera pixels (N, 4, 2), through the inverse homography."""
        if self.view is None or not len(self.detections):
            return np.zeros((0, 4, 2))
        return np.stack(outlines_px(np.linalg.inv(self.view.H), self.detections.boxes))


class Perception:
    """Turns an RGB-D frame into detections with poses; :meth:`from_config` builds the one a configuration
    asks for."""

    def __init__(self, board: Board, detector: Detector, *, pose_method: PoseMethod = "metric",
                 fallback_height_mm: float = 20.0, part_thickness_mm: float = PART_THICKNESS_MM,
                 part_length_mm: float = PART_LENGTH_MM, baseline: MarkerBaseline | None = None,
                 drift_px: float = 3.0, tuning: Mapping[int, PoseTuning] | None = None,
                 sizes: Mapping[int, ClassSizes] | None = None) -> None:
        self.board = board
        self.detector = detector
        self.size = detector.size
        self.markers = MarkerDetector(board)
        self.pose_method = pose_method
        self.fallback_height_mm = fallback_height_mm
        self.part_thickness_mm = part_thickness_mm
        self.part_length_mm = part_length_mm
        self.baseline = baseline
        self.drift_px = drift_px
        self.tuning = dict(tuning or {})
        """Class id → the metric pose's tuning for that class (classes not in it: the defaults)."""
        self.sizes = dict(sizes or {})
        """Class id → its part's sizes and grasp (classes not in it: the numbers above, grasped at the middle)."""
        self._last_corners: dict[int, np.ndarray] | None = None
        """All markers of the last frame that had them all: where the next frame looks first."""
        c = board.roi_centres_mm()
        self.mm_per_px = float(np.linalg.norm(c[1] - c[0])) / self.size

    @classmethod
    def from_config(cls, config: Config, *, detector: Detector | None = None, board: Board | None = None,
                    baseline: MarkerBaseline | None = None) -> Perception:
        """The perception ``config`` runs (``[detector]``, ``[pose]``, the drift threshold), for the daemon,
        ``binpick eval``, ``binpick bench`` and the calibration steps alike, so that they cannot differ.

        ``detector``: the one ``[detector]`` asks for, already loaded (the daemon keeps its own across
        calibration reloads; default: load it); ``board``: the board as a recording describes it (default
        ``[board]``); ``baseline``: the commissioning baseline (drift check). Each class's pose tuning is
        ``[pose.tuning.<class>]``, else the model card's ``pose_tuning``, else the defaults; its sizes
        (:func:`config_sizes`). Raises :class:`ModelError` for a model that cannot be loaded, whose input size is
        not ``[roi] size_px``, that does not detect a class ``[pose.tuning]`` or ``[pose.classes]`` names, or
        one of whose classes would be grasped deeper than it is thick."""
        detector = detector or detector_for(config.detector)
        check_roi_size(config.roi.size_px, detector.card, detector.model_path)
        p = config.pose
        check_tuned_classes(p.tuning, detector.card, detector.model_path)
        sizes = config_sizes(config, detector.card, detector.model_path)
        return cls(board or config.board, detector, pose_method=p.method, fallback_height_mm=p.part_top_height_mm,
                   part_thickness_mm=p.part_thickness_mm, part_length_mm=p.part_length_mm, baseline=baseline,
                   drift_px=config.calibration.drift_px,
                   tuning=class_tunings(detector.card.classes, detector.card.pose_tuning, p.tuning), sizes=sizes)

    def process(self, color: np.ndarray, depth: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None
                ) -> PerceptionResult:
        """Run the whole pipeline on one frame (``dist``: the colour lens's OpenCV distortion coefficients, as
        the camera delivers them); an unresolved ROI gives no detections."""
        timer = StageTimer()
        view = locate_roi(self.markers, color, K, dist, self.size, self._last_corners)
        self._last_corners = dict(view.corners) if view is not None and len(view.corners) >= 4 else None
        check = None
        if self.baseline is not None and view is not None:
            check = check_markers(marker_centres(view.corners), self.baseline, self.drift_px)
            if check.state is MarkerState.OK and view.predicted:
                view = replace(view, H=roi_homography(self.baseline.roi_centres(), self.size))
        timer.lap("markers")
        if view is None or view.pose is None or (check is not None and check.state is not MarkerState.OK):
            return PerceptionResult(view, None, Detections.empty(), [], timer.timings_ms(STAGES), check)
        roi = warp_roi(color, view.H, self.size)
        height = roi_height_map(depth, view.H, K, view.pose, self.size) if self.detector.needs_height else None
        timer.lap("warp")
        # the second stage is network inference: it counts in "infer" (FORMATS.md §4 names the stages)
        loc, conf = self.detector.infer(roi, height if self.detector.takes_height else None)
        timer.lap("infer")
        det = self.detector.decode(loc, conf)
        timer.lap("decode_nms")
        det = self.detector.rebox(roi, height, det)
        timer.lap("infer")
        det = replace(det, boxes=refine_angles(roi, det.boxes))
        timer.lap("decode_nms")
        poses = self._poses(det, view, depth, K)
        if self.pose_method == "metric":
            det, poses = self._off_the_floor(det, poses)
            centred = self._centred_on_poses(det, poses, view, K)
            unsure = det.scores <= self.detector.sure_score
            if unsure.any():  # posed again, the sure parts' depth hidden where they lie (none at the card's threshold)
                again = self._poses(det, view, depth, K, occluder_boxes=centred)
                poses = [again[k] if unsure[k] else p for k, p in enumerate(poses)]
                det, poses = self._off_the_floor(det, poses)
                centred = self._centred_on_poses(det, poses, view, K)
            det = replace(det, boxes=centred)
        poses = self.grasped(poses, det.class_ids)
        timer.lap("pose")
        return PerceptionResult(view, roi, det, poses, timer.timings_ms(STAGES), check)

    def tunings_of(self, class_ids: ClassIds) -> list[PoseTuning]:
        """The pose tuning of each class id (as detections number the card's classes, from 1)."""
        return [self.tuning.get(int(c), DEFAULT_TUNING) for c in class_ids]

    def sizes_of(self, class_ids: ClassIds) -> list[ClassSizes]:
        """The part sizes and grasp of each class id (one per detection, as :func:`daemon.picking.candidates`
        takes them)."""
        return [self.sizes.get(int(c)) or self._base_sizes for c in class_ids]

    @property
    def _base_sizes(self) -> ClassSizes:
        """The sizes of a class without its own: the single numbers this perception was made with."""
        return ClassSizes(self.part_length_mm, self.part_thickness_mm, self.fallback_height_mm)

    def _off_the_floor(self, det: Detections, poses: list[Pose]) -> tuple[Detections, list[Pose]]:
        """The detections without those whose depth shows the floor: a box measured lower than ``floor_share``
        of a part's thickness above the table holds no part; it lies between parts."""
        floor = np.array([not p.low_confidence and p.position_mm[2] < t.floor_share * s.part_thickness_mm
                          for p, t, s in zip(poses, self.tunings_of(det.class_ids), self.sizes_of(det.class_ids),
                                             strict=True)], bool)
        if not floor.any():
            return det, poses
        keep = np.flatnonzero(~floor)
        return (Detections(det.boxes[keep], det.scores[keep], det.class_ids[keep]),
                [poses[k] for k in keep])

    def _centred_on_poses(self, det: Detections, poses: list[Pose], view: RoiView, K: np.ndarray) -> np.ndarray:
        """The boxes centred on their poses' middles (those measured in the depth): the ends of a part in the
        depth place it along its axis more finely than the network's box does. Over a stack the network's box
        lies between the upper part and the one under it; centred, it is the upper part's, as its pose already
        was. Where both ends were seen, the box also takes the part's measured length, the network box's least
        accurate side."""
        measured = np.flatnonzero([not p.low_confidence for p in poses])
        if not len(measured):
            return det.boxes
        assert view.pose is not None
        out = det.boxes.copy()
        sizes = self.sizes_of(det.class_ids)
        seen = boxes_in_roi([poses[k] for k in measured], view.H, K, view.pose,
                            [sizes[k].part_thickness_mm for k in measured], [sizes[k].part_length_mm for k in measured])
        out[measured, :2] = seen[:, :2]
        own = np.array([poses[k].length_mm > 0 for k in measured], bool)
        out[measured[own], 2] = seen[own, 2]
        return out

    def _poses(self, det: Detections, view: RoiView, depth: np.ndarray, K: np.ndarray,
               occluder_boxes: np.ndarray | None = None) -> list[Pose]:
        """The detections' poses; with ``metric``, the sure ones' depth hidden where they (or ``occluder_boxes``,
        one per detection) lie over others."""
        H_inv = np.linalg.inv(view.H)
        assert view.pose is not None
        if self.pose_method == "paper":
            h_c = camera_height_mm(view.pose)
            return [paper_pose(b, H_inv, depth, self.mm_per_px, h_c) for b in det.boxes]
        return self.metric_poses(det.boxes, det.class_ids, view, depth, K,
                                 occluders=det.scores > self.detector.sure_score, occluder_boxes=occluder_boxes)

    def metric_poses(self, boxes: np.ndarray, class_ids: ClassIds, view: RoiView, depth: np.ndarray,
                     K: np.ndarray, *, occluders: np.ndarray | None = None, occluder_boxes: np.ndarray | None = None
                     ) -> list[Pose]:
        """The metric poses of ``boxes`` (ROI px) on a frame's depth, each measured with its class's tuning and
        sizes (:func:`daemon.pose.metric.metric_poses`, whose ``occluders`` and ``occluder_boxes`` these are);
        at the parts' middles, not yet moved to their grasp (:meth:`grasped`)."""
        assert view.pose is not None
        sizes = self.sizes_of(class_ids)
        return metric_poses(boxes, np.linalg.inv(view.H), depth, K, view.pose,
                            fallback_height_mm=[s.part_top_height_mm for s in sizes],
                            part_thickness_mm=[s.part_thickness_mm for s in sizes],
                            part_length_mm=[s.part_length_mm for s in sizes],
                            occluders=occluders, occluder_boxes=occluder_boxes, tunings=self.tunings_of(class_ids))

    def grasped(self, poses: Sequence[Pose], class_ids: ClassIds) -> list[Pose]:
        """Each pose moved to its class's grasp point (``grasp_offset_mm`` along the part's axis)."""
        return [grasp_point(p, s.grasp_offset_mm) for p, s in zip(poses, self.sizes_of(class_ids), strict=True)]


def check_roi_size(size_px: int, card: ModelCard, model: Path) -> None:
    """``[roi] size_px`` must be the side of the ROI image the model takes (its card's ``input_size_px``): the
    ROI is warped at the model's size, so another value would be silently ignored."""
    if size_px != card.input_size_px:
        s = card.input_size_px
        raise ModelError(f"roi.size_px = {size_px} in the configuration, but {model} takes {s} x {s} px ROI images "
                         f"(its card's input_size_px): set roi.size_px = {s} or use a model trained at {size_px} px")


def config_sizes(config: Config, card: ModelCard, model: Path) -> dict[int, ClassSizes]:
    """Each class id's sizes and grasp as ``config`` and the card of ``model`` give them, key by key
    ``[pose.classes.<class>]``'s, else the card's ``parts``, else ``[pose]``'s (the grasp depth
    ``[picking.gripper]``'s, else half the class's thickness: :func:`~daemon.pose.sizes.class_sizes`). Raises
    :class:`ModelError` for a ``[pose.classes]`` table of a class the model does not detect, or a class grasped
    deeper than it is thick (the fingertips would stand on what it lies on), naming the key to set."""
    check_tuned_classes(config.pose.classes, card, model, "pose.classes")
    p = config.pose
    sizes = class_sizes(card.classes, card.parts, p.classes,
                        ClassSizes(p.part_length_mm, p.part_thickness_mm, p.part_top_height_mm,
                                   grasp_depth_mm=config.picking.gripper.grasp_depth_mm))
    for k, s in sizes.items():
        if problem := grasp_depth_problem(s.fingertip_depth_mm, s.part_thickness_mm):
            name = card.classes[k - 1]
            raise ModelError(f"pose.classes.{name}.grasp_depth_mm in the configuration: class {name!r} of {model}: "
                             f"{problem}; set it at most {s.part_thickness_mm:g} (half grips a lying part at its "
                             "widest), or leave [picking.gripper] grasp_depth_mm out (each class: half its "
                             "thickness)")
    return sizes


def check_tuned_classes(tuned: Mapping[str, PoseTuning | PartSizes], card: ModelCard, model: Path,
                        key: str = "pose.tuning") -> None:
    """Every ``[pose.tuning.<class>]`` (or ``[pose.classes.<class>]``, ``key``) table must name one of the
    model's classes: a misspelt name would leave its class on the defaults without a word."""
    if unknown := unknown_classes(tuned, card.classes):
        raise ModelError(f"{key}.{unknown[0]} in the configuration: {model} detects no class {unknown[0]!r} "
                         f"(the classes in {card_path(model)}: {', '.join(card.classes)})")
