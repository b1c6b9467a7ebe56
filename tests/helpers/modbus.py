"""What the Modbus tests share: the unit id they address, and targets and cycles as the pipeline hands them to
a publisher."""

from __future__ import annotations

from dataclasses import dataclass, field

from daemon.states import State

UNIT = 1


@dataclass
class Tgt:
    """A pick target as the pipeline hands it over."""

    position_mm: tuple[float, float, float]
    rank: int = 0
    class_id: int = 1
    yaw_deg: float = 12.34
    score: float = 0.9
    low_confidence: bool = False
    tilt_deg: float = 0.0
    tilt_low_confidence: bool = False


@dataclass
class Cycle:
    """A pipeline cycle as publish() reads it."""

    number: int
    targets: list[Tgt] = field(default_factory=list)
    state: State = State.READY
    message: str = ""
    not_pickable: int = 0
    not_pickable_reason: int = 0
