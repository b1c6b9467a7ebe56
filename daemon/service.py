"""The daemon: one long-running process per cell (``binpick run --config FILE``, ``python -m daemon``).

A capture thread keeps the freshest frame; the pipeline thread runs perception → drift check → pick
selection → publishers, in ``continuous`` mode on every new frame, in ``on_demand`` mode on a trigger with a
frame taken after it. Everything that can be checked before serving — configuration, model, calibration — is
checked at start-up, so a bad install fails before READY with a clear message and a non-zero exit.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import cv2
import numpy as np

from daemon import __version__
from daemon.annotate import GREEN, RED, YELLOW, draw_rboxes, put_label, scale_rboxes
from daemon.calibration import Calibration, CalibrationError, RobotTransform, load_calibration
from daemon.camera import make_camera
from daemon.config import Config
from daemon.detect.detector import Detector
from daemon.drift import MarkerCheck, MarkerState
from daemon.grabber import FrameGrabber
from daemon.perception import STAGES, Perception, PerceptionResult
from daemon.picking import AvoidList, Outcome, candidates, select_picks
from daemon.publish.arbiter import Arbiter
from daemon.publish.handshake import Action
from daemon.publish.modbus import ModbusPublisher
from daemon.publish.publisher import Publisher
from daemon.publish.robot_frame import base_point_mm
from daemon.publish.rtde import RtdePublisher
from daemon.reasons import NO_REASON, Reason, summarize
from daemon.sdnotify import Notifier
from daemon.snapshots import Snapshots
from daemon.states import State
from daemon.status_http import Metric, StatusServer

log = logging.getLogger("binpick")


@dataclass(frozen=True)
class Target:
    """One detected object: a pick target in pick order (the board-frame pose and what the PLC / robot need with
    it), or an object pick selection left out, with its reason."""

    rank: int | None
    """Pick order, 0 = the next pick; None for an object that is not pickable."""
    class_id: int
    class_name: str
    position_mm: tuple[float, float, float]
    yaw_deg: float
    score: float
    low_confidence: bool
    rbox_roi: tuple[float, ...]
    reason: Reason | None = None
    """Why the object is not pickable; None for a pick target."""
    tilt_deg: float = 0.0
    """How steeply the part's axis rises along the yaw's direction (:attr:`daemon.pose.Pose.tilt_deg`)."""
    tilt_low_confidence: bool = False
    """True when the depth could not say how the part leans (``tilt_deg`` is then 0)."""

    def to_json(self) -> dict[str, Any]:
        return {"rank": self.rank, "class_id": self.class_id, "class": self.class_name,
                "position_mm": [round(v, 2) for v in self.position_mm], "yaw_deg": round(self.yaw_deg, 2),
                "tilt_deg": round(self.tilt_deg, 2), "tilt_low_confidence": self.tilt_low_confidence,
                "score": round(self.score, 4), "low_confidence": self.low_confidence,
                "rbox_roi": [round(v, 2) for v in self.rbox_roi], "pickable": self.reason is None,
                "reason": None if self.reason is None else self.reason.label,
                "reason_code": NO_REASON if self.reason is None else int(self.reason)}


@dataclass
class Cycle:
    """The result of one pipeline cycle."""

    number: int
    frame_time: float
    state: State
    message: str
    targets: list[Target]
    rejected: list[Target]
    """The detected objects that are not pickable, each with its reason, surest detection first."""
    timings_ms: dict[str, float]
    markers: MarkerCheck | None
    annotated: np.ndarray | None = None
    seen: int = 0
    """Objects detected (targets are the pickable ones)."""
    captured_at: float = 0.0
    """When the cycle's frame was taken (monotonic s): publishers hand out targets only from fresh frames."""

    @property
    def not_pickable(self) -> int:
        """How many detected objects are not pickable."""
        return summarize(t.reason for t in self.rejected if t.reason is not None)[0]

    @property
    def not_pickable_reason(self) -> int:
        """The code of the most common reason among them (0: none)."""
        return summarize(t.reason for t in self.rejected if t.reason is not None)[1]


@dataclass
class _Counters:
    cycles: int = 0
    detections: int = 0
    faults: dict[str, int] = field(default_factory=lambda: {"drift": 0, "no_markers": 0})


class Service:
    """Wires camera, perception, picking and publishers; ``run()`` blocks until ``stop()``.

    ``stop``: the event that stops it (``daemon.signals.Signals.stop``), which may be set before the service
    exists or runs: ``run()`` then ends without ever reporting READY.
    """

    def __init__(self, config: Config, *, camera_factory: Callable[[], Any] | None = None,
                 stop: threading.Event | None = None) -> None:
        self.config = config
        self.calibration: Calibration | None = self._load_calibration()
        self.perception = self._perception(self.calibration)
        self.detector = self.perception.detector
        self.grabber = FrameGrabber(camera_factory or (lambda: make_camera(config.camera)),
                                    backoff_s=config.camera.reconnect_s)
        self.avoid = AvoidList(cycles=config.picking.avoid_cycles)
        self.snapshots = Snapshots(config.snapshots, config.board, self.detector.size)
        self.notifier = Notifier()
        self.status_server = (StatusServer(_StatusView(self), config.status.bind, config.status.port)
                              if config.status.enabled else None)
        self._commands: queue.SimpleQueue[Action] = queue.SimpleQueue()
        self.arbiter = Arbiter()
        """Which consumer each handed-out part went to: no part goes to two."""
        self.publishers: list[Publisher] = self._publishers()
        self._stop = stop if stop is not None else threading.Event()
        self.serving = threading.Event()
        """Set once READY is reported (a SIGHUP during start-up waits for it)."""
        self._trigger_time: float | None = None
        self._lock = threading.Lock()
        self.latest: Cycle | None = None
        self.state, self.message = State.STARTING, "starting"
        self._cycle_times: deque[float] = deque(maxlen=20)
        self.counters = _Counters()
        self.started = time.monotonic()
        self.listeners: list[Callable[[Cycle], None]] = []
        """Called after every cycle, after the publishers (the console printer)."""

    def _publishers(self) -> list[Publisher]:
        """The configured outputs, sharing the arbiter and the target age limit."""
        cfg = self.config
        max_age_s = cfg.publish.max_target_age_ms / 1000.0
        out: list[Publisher] = []
        if cfg.modbus.enabled:
            out.append(ModbusPublisher(cfg.modbus, self._commands.put, self._robot_transform(), arbiter=self.arbiter,
                                       max_age_s=max_age_s))
        if cfg.rtde.enabled:
            out.append(RtdePublisher(cfg.rtde, self._required_robot(self.calibration), arbiter=self.arbiter,
                                     max_age_s=max_age_s))
        return out

    def _required_robot(self, calibration: Calibration | None) -> RobotTransform:
        """The board → robot transform RTDE needs, or a CalibrationError naming the file."""
        if calibration is None or calibration.robot is None:
            raise CalibrationError(f"{self.config.calibration.path or 'calibration.path'}: robot: RTDE needs the "
                                   "board → robot transform (binpick calibrate robot)")
        return calibration.robot

    def _perception(self, calibration: Calibration | None, detector: Detector | None = None) -> Perception:
        """The pipeline for ``calibration`` (its drift baseline; None: uncommissioned, no drift check), on
        ``detector`` (default: load the configured one)."""
        return Perception.from_config(self.config, detector=detector,
                                      baseline=calibration.baseline if calibration else None)

    def _robot_transform(self) -> RobotTransform | None:
        return self.calibration.robot if self.calibration is not None else None

    def _load_calibration(self) -> Calibration | None:
        path = self.config.calibration.path
        return load_calibration(path) if path is not None else None

    def reload_calibration(self) -> None:
        """SIGHUP: read the calibration again and install it everywhere at once; a bad file changes nothing."""
        self.notifier.reloading()
        try:
            calibration = self._load_calibration()
            perception = self._perception(calibration, self.detector)
            if self.config.rtde.enabled:
                self._required_robot(calibration)
        except ValueError as e:
            log.error("calibration reload failed, keeping the previous one: %s", e)
        else:
            self.calibration, self.perception = calibration, perception
            robot = self._robot_transform()
            for publisher in self.publishers:
                publisher.set_robot(robot)
            log.info("calibration reloaded from %s", self.config.calibration.path)
        self.notifier.ready()

    def trigger(self) -> None:
        """On-demand mode: the next cycle uses a frame taken after now."""
        self._trigger_time = time.monotonic()

    def stop(self) -> None:
        self._stop.set()

    def start_publishers(self) -> None:
        """Open every output (raises if the Modbus port or serial device cannot be opened): before READY."""
        for publisher in self.publishers:
            publisher.start()

    def start_status_page(self) -> None:
        """Bind the status page (OSError if its address cannot be bound): before READY."""
        if self.status_server is not None:
            self.status_server.start()

    def run(self) -> None:
        """Serve until stopped (SIGTERM / SIGINT), then shut down cleanly; a stop requested during start-up (before
        this call) ends it without READY. The status page and the publishers are started before."""
        count = 0
        try:
            if self._stop.is_set():
                log.info("stop requested during start-up: stopping before ready")
            else:
                self.grabber.start()
                self.notifier.ready()
                self.serving.set()
                log.info("binpick %s ready: camera %s, model %s, trigger %s", __version__,
                         self.config.camera.backend, self.detector.model_path.name, self.config.trigger.mode)
            while not self._stop.is_set():
                count = self._step(count)
        finally:
            self.notifier.stopping()
            self._set_state(State.STOPPING, "stopping", without_cycle=True)
            if self.serving.is_set():
                self.grabber.stop()
            if self.status_server is not None:
                self.status_server.stop()
            for publisher in self.publishers:
                publisher.stop()
            log.info("stopped")

    def _handle_commands(self) -> None:
        """Act on the PLC's commands (queued by the Modbus thread), in order, once each."""
        while not self._commands.empty():
            action = self._commands.get()
            log.info("PLC command: %s", action.kind)
            if action.kind == "trigger":
                self.trigger()
            elif action.kind == "pick_failed" and action.position_mm is not None:
                self.report_failed_pick(action.position_mm)
            elif action.kind == "snapshot":
                self.snapshots.request()
            elif action.kind == "reset":
                self.avoid.entries.clear()

    def _step(self, count: int) -> int:
        self._handle_commands()
        on_demand = self.config.trigger.mode == "on_demand"
        if on_demand and self._trigger_time is None:
            self._stop.wait(0.05)
            self._heartbeat()
            return count
        got = self.grabber.latest(newer_than=count, after_time=self._trigger_time or 0.0, timeout_s=0.25)
        if got is None:
            if not self.grabber.connected:
                self._set_state(State.CAMERA_FAULT, self.grabber.last_error or "waiting for the camera",
                                without_cycle=True)
            if self.grabber.finished:
                log.info("end of the recording: stopping")
                self._stop.set()
            self._heartbeat()
            return count
        count, frame, received_at = got
        self._trigger_time = None
        cycle = self.process(frame.color, frame.depth, frame.K, frame.timestamp_s, frame.dist, captured_at=received_at)
        self.snapshots.after_cycle(cycle.number, cycle.state.name, frame.color, frame.depth, frame.K,
                                   {"state": cycle.state.name, "message": cycle.message,
                                    "targets": [t.to_json() for t in cycle.targets]})
        for publisher in self.publishers:
            publisher.publish(cycle)  # type: ignore[arg-type]  # its targets all have a rank (None: rejected only)
        for listener in self.listeners:
            listener(cycle)
        self._heartbeat()
        return count

    def process(self, color: np.ndarray, depth: np.ndarray, K: np.ndarray, frame_time: float,
                dist: np.ndarray | None = None, *, captured_at: float | None = None) -> Cycle:
        """One cycle on one frame (``dist``: the camera's lens distortion; taken at ``captured_at``, monotonic s,
        by default now): perception, drift check, pick selection; updates state and status."""
        result = self.perception.process(color, depth, K, dist)
        check = result.markers
        state, message, targets, rejected = self._decide(result, check, depth, K)
        self.avoid.tick()
        self._cycle_times.append(time.monotonic())
        with self._lock:
            self.counters.cycles += 1
            self.counters.detections += len(result.detections)
            cycle = Cycle(self.counters.cycles, frame_time, state, message, targets, rejected, result.timings_ms,
                          check, _annotate(result, targets, rejected, state), len(result.detections),
                          time.monotonic() if captured_at is None else captured_at)
            self.latest = cycle
        self._set_state(state, message)
        return cycle

    def _decide(self, result: PerceptionResult, check: MarkerCheck | None, depth: np.ndarray, K: np.ndarray
                ) -> tuple[State, str, list[Target], list[Target]]:
        if result.view is None or result.view.pose is None:
            self.counters.faults["no_markers"] += 1
            return State.NO_MARKERS, "markers not found", [], []
        if check is not None and check.state is MarkerState.DRIFT:
            self.counters.faults["drift"] += 1
            return (State.DRIFT, f"markers {list(check.moved)} moved {check.max_shift_px:.1f} px from the "
                    "baseline: recommission", [], [])
        if check is not None and check.state is MarkerState.NO_MARKERS:
            self.counters.faults["no_markers"] += 1
            return State.NO_MARKERS, f"only markers {list(check.agreeing)} agree with the baseline", [], []
        det = result.detections
        robot = self._robot_transform()
        sel = select_picks(candidates(det, result.poses, self.perception.sizes_of(det.class_ids)),
                           self.config.picking, depth_mm=depth, K=K, board_pose=result.view.pose, avoid=self.avoid,
                           to_base=partial(base_point_mm, robot) if robot is not None else None)
        names = self.detector.card.classes

        def describe(k: int, rank: int | None, reason: Reason | None) -> Target:
            pose = result.poses[k]
            return Target(rank, int(det.class_ids[k]), names[int(det.class_ids[k]) - 1], pose.position_mm,
                          pose.yaw_deg, float(det.scores[k]), pose.low_confidence,
                          tuple(float(v) for v in det.boxes[k]), reason, pose.tilt_deg, pose.tilt_low_confidence)

        targets = [describe(k, rank, None) for rank, k in enumerate(sel.order)]
        rejected = [describe(k, None, reason)
                    for k, reason in sorted(sel.rejected.items(), key=lambda kr: -float(det.scores[kr[0]]))]
        state = {Outcome.PICKS_AVAILABLE: State.READY, Outcome.NONE_PICKABLE: State.NONE_PICKABLE,
                 Outcome.BIN_EMPTY: State.BIN_EMPTY}[sel.outcome]
        message = f"{len(targets)} of {len(det)} objects pickable"
        if result.view.predicted:
            message += f"; markers {list(result.view.predicted)} hidden, taken from the board pose"
        problems = [p for p in (publisher.link_problem() for publisher in self.publishers) if p]
        if state is State.READY and problems:
            state, message = State.ROBOT_DISCONNECTED, "; ".join([*problems, message])
        return state, message, targets, rejected

    def fps(self) -> float | None:
        """Cycles per second over the last few seconds (None before two cycles)."""
        times = self._cycle_times
        return round((len(times) - 1) / (times[-1] - times[0]), 2) if len(times) > 1 and times[-1] > times[0] else None

    def faults(self) -> dict[str, int]:
        """Fault counts by kind since start (each publisher's link failures under its name)."""
        links = {p.name: p.faults for p in self.publishers}
        return {"camera": self.grabber.faults, "snapshot": self.snapshots.failures, **links, **self.counters.faults}

    def report_failed_pick(self, position_mm: tuple[float, float, float]) -> None:
        """The robot could not pick here: avoid this spot for a few cycles."""
        self.avoid.add(position_mm)

    def _set_state(self, state: State, message: str, *, without_cycle: bool = False) -> None:
        """The daemon's state; one reached ``without_cycle`` (camera lost, stopping) goes to every publisher
        here, a cycle's state goes with the cycle."""
        if state is not self.state:
            log.info("state %s -> %s: %s", self.state.name, state.name, message)
            self.notifier.status(f"{state.name} ({'healthy' if state.healthy else 'unhealthy'}): {message}")
        self.state, self.message = state, message
        if without_cycle:
            for publisher in self.publishers:
                publisher.state(state, message)

    def _heartbeat(self) -> None:
        if self.state.healthy:
            self.notifier.watchdog()


def _annotate(result: PerceptionResult, targets: list[Target], rejected: list[Target], state: State
              ) -> np.ndarray | None:
    """The ROI ×2 with detections (green: pick order number; red: not pickable, with the reason) and the state."""
    if result.roi is None:
        return None
    left_out = np.array([t.rbox_roi for t in rejected]).reshape(-1, 5)
    img = draw_rboxes(result.roi, left_out, color=RED, scale=2.0,
                      labels=[t.reason.label if t.reason is not None else "" for t in rejected])
    order = np.array([t.rbox_roi for t in targets]).reshape(-1, 5)
    img = draw_rboxes(img, scale_rboxes(order, 2.0), color=GREEN, thickness=2,
                      labels=[str(rank + 1) for rank in range(len(targets))])
    put_label(img, f"{state.name}  {result.timings_ms.get('total', 0):.1f} ms", (8, 22),
              YELLOW if state is not State.READY else GREEN, size=0.6)
    return img


class _StatusView:
    """The service as the status page sees it (read-only)."""

    def __init__(self, service: Service) -> None:
        self.s = service

    def status(self) -> dict[str, Any]:
        s, c = self.s, self.s.latest
        markers: dict[str, Any] = {"baseline": s.calibration is not None and s.calibration.baseline is not None}
        if c is not None and c.markers is not None:
            markers.update(state=c.markers.state.value, moved=list(c.markers.moved),
                           max_shift_px=round(c.markers.max_shift_px, 2))
        return {"state": s.state.name.lower(), "state_code": int(s.state), "healthy": s.state.healthy,
                "level": s.state.level, "message": s.message,
                "cycle": c.number if c else 0, "fps": s.fps(),
                "timings_ms": {k: round(v, 2) for k, v in (c.timings_ms if c else {}).items() if k != "total"},
                "faults": s.faults(),
                "camera": {"backend": s.config.camera.backend, "connected": s.grabber.connected,
                           "last_error": s.grabber.last_error},
                "markers": markers, "model": s.detector.model_path.name,
                "classes": [{"id": k, "name": n} for k, n in enumerate(s.detector.card.classes, start=1)],
                "publishers": {p.name: {"connected": p.link_problem() is None, "faults": p.faults}
                               for p in s.publishers},
                "uptime_s": round(time.monotonic() - s.started, 1), "version": __version__, "pid": os.getpid()}

    def targets(self) -> list[dict[str, Any]]:
        """Every object of the last cycle: the pick targets in pick order, then the not-pickable ones."""
        c = self.s.latest
        return [t.to_json() for t in c.targets + c.rejected] if c else []

    def annotated_jpeg(self) -> bytes | None:
        c = self.s.latest
        if c is None or c.annotated is None:
            return None
        ok, buf = cv2.imencode(".jpg", c.annotated, [cv2.IMWRITE_JPEG_QUALITY, 85])
        return buf.tobytes() if ok else None

    def metrics(self) -> list[Metric]:
        s, c = self.s, self.s.latest
        out = [Metric("binpick_state", "Daemon state code (see docs)", "gauge", int(s.state)),
               Metric("binpick_cycles_total", "Pipeline cycles run", "counter", s.counters.cycles),
               Metric("binpick_detections_total", "Objects detected", "counter", s.counters.detections)]
        out += [Metric("binpick_faults_total", "Faults by kind", "counter", n, {"kind": k})
                for k, n in s.faults().items()]
        if c is not None:
            out += [Metric("binpick_stage_ms", "Last cycle's time per stage", "gauge", c.timings_ms.get(k, 0.0),
                           {"stage": k}) for k in STAGES]
            out.append(Metric("binpick_targets", "Pickable targets in the last cycle", "gauge", len(c.targets)))
        return out

