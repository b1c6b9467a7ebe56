"""The PLC handshake as a pure state machine: offer targets, take acks and commands, no I/O."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

from daemon.publish.arbiter import Arbiter
from daemon.publish.registers import COMMANDS, MEMORY_CYCLES, SAME_OBJECT_MM

RESULT_NONE, RESULT_OK, RESULT_UNKNOWN, RESULT_REJECTED = 0, 1, 2, 3
DETAIL_IDLE, DETAIL_WAIT_ACK, DETAIL_WAIT_NEXT, DETAIL_WAIT_OBJECT, DETAIL_NOT_READY, DETAIL_WAIT_FRAME = range(6)
STATUS_NONE, STATUS_OFFERED, STATUS_ACKED = 0, 1, 2


class TargetLike(Protocol):
    """What the handshake needs from a pick target (daemon.service's targets fit); read-only, so that a target's
    own narrower types (a tuple for the position) fit too."""

    @property
    def rank(self) -> int: ...
    @property
    def class_id(self) -> int: ...
    @property
    def position_mm(self) -> Sequence[float]: ...
    @property
    def yaw_deg(self) -> float: ...
    @property
    def score(self) -> float: ...
    @property
    def low_confidence(self) -> bool: ...
    @property
    def tilt_deg(self) -> float: ...
    @property
    def tilt_low_confidence(self) -> bool: ...


@dataclass(frozen=True)
class TargetRecord:
    """One published target: what the PLC reads in the target record."""

    seq: int
    cycle: int
    rank: int
    class_id: int
    x_mm: float
    y_mm: float
    h_mm: float
    yaw_deg: float
    score: float
    low_confidence: bool
    tilt_deg: float
    """How steeply the part's axis rises along the yaw's direction (:attr:`daemon.pose.Pose.tilt_deg`)."""
    tilt_low_confidence: bool
    """True when the depth could not say how the part leans (``tilt_deg`` is then 0)."""

    @property
    def position_mm(self) -> tuple[float, float, float]:
        """(x, y, h) in mm."""
        return (self.x_mm, self.y_mm, self.h_mm)


@dataclass(frozen=True)
class Action:
    """Something the service must do because of a PLC command (``position_mm`` for pick outcomes)."""

    kind: str
    position_mm: tuple[float, float, float] | None = None


def next_seq(seq: int) -> int:
    """The sequence number after ``seq``: 1..65535, wrapping past 0."""
    return seq % 0xFFFF + 1


@dataclass
class Handshake:
    """Handshake state; ``same_object_mm`` / ``memory_cycles`` decide when a target is an acknowledged one.

    A new target comes only from a frame captured after the last target's and younger than ``max_age_s``; with an
    ``arbiter`` shared by every consumer (``owner`` names this one), never a part another consumer holds.
    """

    same_object_mm: float = SAME_OBJECT_MM
    memory_cycles: int = MEMORY_CYCLES
    max_age_s: float = math.inf
    arbiter: Arbiter | None = None
    owner: str = ""
    seq: int = 0
    current: TargetRecord | None = None
    acked: bool = False
    want_next: bool = True
    last_counter: int = 0
    last_result: int = RESULT_NONE
    remaining: int = 0
    detail: int = DETAIL_WAIT_OBJECT
    handled: list[tuple[tuple[float, float, float], int]] = field(default_factory=list)
    _cycle: int = 0
    _last_captured: float = -math.inf
    """Capture time (monotonic s) of the frame the last new target came from."""

    @property
    def status(self) -> int:
        """STATUS_NONE, STATUS_OFFERED or STATUS_ACKED for the current record."""
        if self.current is None:
            return STATUS_NONE
        return STATUS_ACKED if self.acked else STATUS_OFFERED

    def _is_handled(self, target: TargetLike) -> bool:
        """True when ``target`` is (near) an acknowledged target still remembered."""
        x, y = float(target.position_mm[0]), float(target.position_mm[1])
        return any(math.hypot(x - p[0], y - p[1]) <= self.same_object_mm for p, _ in self.handled)

    def offer(self, targets: Sequence[TargetLike], cycle_number: int, ready: bool = True,
              captured_at: float | None = None, now: float | None = None) -> TargetRecord | None:
        """Take one cycle's ranked targets; return the record to publish (new, kept or None).

        ``captured_at`` (monotonic s) is when the cycle's frame was taken, ``now`` defaults to the monotonic clock;
        without ``captured_at`` the frame counts as fresh.
        """
        self._cycle = cycle_number
        self.handled = [(p, c) for p, c in self.handled if cycle_number - c <= self.memory_cycles]
        fresh = [t for t in targets if not self._is_handled(t)] if ready else []
        if self.arbiter is not None:
            fresh = self.arbiter.free(self.owner, fresh, cycle_number)
        self.remaining = len(fresh)
        if self.current is not None and not self.acked:
            self.remaining = max(0, self.remaining - 1)
            self.detail = DETAIL_WAIT_ACK
            return self.current
        if self.current is not None and not self.want_next:
            self.detail = DETAIL_WAIT_NEXT
            return self.current
        if not ready:
            self.detail = DETAIL_NOT_READY
            return self.current
        if not fresh:
            self.detail = DETAIL_WAIT_OBJECT
            return self.current
        if captured_at is not None and not self._fresh(captured_at, time.monotonic() if now is None else now):
            self.detail = DETAIL_WAIT_FRAME
            return self.current
        t = fresh[0] if self.arbiter is None else self.arbiter.take(self.owner, fresh, cycle_number)
        if t is None:  # another consumer took the last free part meanwhile
            self.detail = DETAIL_WAIT_OBJECT
            return self.current
        if captured_at is not None:
            self._last_captured = captured_at
        self.seq = next_seq(self.seq)
        self.current = TargetRecord(self.seq, cycle_number, int(t.rank), int(t.class_id), float(t.position_mm[0]),
                                    float(t.position_mm[1]), float(t.position_mm[2]), float(t.yaw_deg),
                                    float(t.score), bool(t.low_confidence), float(t.tilt_deg),
                                    bool(t.tilt_low_confidence))
        self.acked, self.want_next = False, False
        self.remaining = len(fresh) - 1
        self.detail = DETAIL_WAIT_ACK
        return self.current

    def _fresh(self, captured_at: float, now: float) -> bool:
        """A frame taken after the last target's frame, and at most ``max_age_s`` old."""
        return captured_at > self._last_captured and now - captured_at <= self.max_age_s

    def _drop_current(self) -> None:
        """No current target any more; the part it was stays held by this consumer for the memory window."""
        self.current, self.acked, self.want_next = None, False, True
        self.detail = DETAIL_WAIT_OBJECT
        if self.arbiter is not None:
            self.arbiter.release(self.owner, self._cycle)

    def on_ack(self, seq: int) -> bool:
        """The PLC wrote ``seq`` to ack_seq; True when that acknowledged the current target now."""
        if self.current is None or self.acked or seq != self.current.seq:
            return False
        self.acked = True
        self.handled.append((self.current.position_mm, self._cycle))
        self.detail = DETAIL_WAIT_NEXT
        return True

    def advance(self) -> bool:
        """Ask for the next target (PLC command 'next', or a robot's ack); refused while one is unacknowledged."""
        if self.current is not None and not self.acked:
            return False
        self._drop_current()
        return True

    def on_command(self, code: int, counter: int) -> list[Action]:
        """The PLC wrote the command block; act once per counter change and return the service's actions."""
        if counter == self.last_counter:
            return []
        self.last_counter = counter
        if code not in COMMANDS:
            self.last_result = RESULT_UNKNOWN
            return []
        name = COMMANDS[code][0]
        self.last_result = RESULT_OK
        if name in ("trigger", "snapshot"):
            return [Action(name)]
        if name == "reset":
            self._drop_current()
            self.handled = []
            return [Action("reset")]
        if name == "next":
            if not self.advance():
                self.last_result = RESULT_REJECTED
                return []
            return [Action("next")]
        if self.current is None or not self.acked:
            self.last_result = RESULT_REJECTED
            return []
        return [Action(name, self.current.position_mm)]
