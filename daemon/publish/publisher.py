"""What the daemon drives every output through (Modbus, RTDE): one interface, called the same way for each.

The service keeps one list of publishers. Each gets every cycle (``publish``), every state reached without a
cycle (``state``: camera lost, stopping), every new robot calibration (``set_robot``, all of them together), and
hands out targets only from fresh READY cycles, through the daemon's one :class:`~daemon.publish.arbiter.Arbiter`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from daemon.calibration import RobotTransform
from daemon.publish.handshake import TargetLike
from daemon.states import State


class CycleLike(Protocol):
    """What publishers need from a pipeline cycle (daemon.service's cycle fits)."""

    @property
    def state(self) -> State: ...
    @property
    def message(self) -> str: ...
    @property
    def targets(self) -> Sequence[TargetLike]: ...
    @property
    def number(self) -> int: ...
    @property
    def captured_at(self) -> float:
        """When its frame was taken (monotonic s)."""


class Publisher(Protocol):
    """One consumer-facing output of the daemon."""

    name: str
    faults: int
    """Link failures since start."""

    def start(self) -> None:
        """Open the output (raises when it cannot: before READY)."""

    def publish(self, cycle: CycleLike) -> object:
        """A cycle's state and targets; returns at once."""

    def state(self, state: State, message: str) -> None:
        """A state reached without a cycle (no targets with it)."""

    def set_robot(self, robot: RobotTransform | None) -> None:
        """The board → robot transform changed (SIGHUP)."""

    def link_problem(self) -> str | None:
        """Why the consumer cannot be reached now, or None (also for outputs with no link to lose)."""

    def stop(self) -> None:
        """Close the output (bounded time)."""


class NoCycle:
    """A state without a cycle, as publishers see it: no targets; ``number`` is the last cycle's."""

    def __init__(self, state: State, message: str, number: int, captured_at: float = 0.0) -> None:
        self.state, self.message, self.number, self.captured_at = state, message, number, captured_at
        self.targets: list[TargetLike] = []
