"""The Modbus register map, defined once: the table (the v1 map and the registers appended to it, each with the map
version that added it), pure encoding helpers and the generated docs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from daemon.publish.config import ModbusConfig
from daemon.publish.connections import IN_USE_S
from daemon.reasons import MEANINGS, NO_REASON
from daemon.states import State

PROTOCOL_VERSION = 2
"""The map version served in ``protocol_version``: the highest :attr:`Field.since` in the table."""
SAME_OBJECT_MM = 15.0
"""A target this close (x, y) to an acknowledged one is the same object."""
MEMORY_CYCLES = 20
"""How many cycles an acknowledged position is remembered."""
_WIDTH = {"uint16": 1, "int16": 1, "uint32": 2, "int32": 2}
_RANGE = {"uint16": (0, 0xFFFF), "int16": (-0x8000, 0x7FFF), "uint32": (0, 0xFFFFFFFF),
          "int32": (-0x80000000, 0x7FFFFFFF)}


@dataclass(frozen=True)
class Field:
    """One entry of the register map (address is the 0-based PDU address)."""

    name: str
    address: int
    type: str
    access: str
    description: str
    scale: int = 1
    unit: str = ""
    since: int = 1
    """The map version (``protocol_version``) that added the field."""

    @property
    def count(self) -> int:
        """Number of 16-bit registers the field spans."""
        return _WIDTH[self.type]

    @property
    def writable(self) -> bool:
        """True for registers the PLC writes."""
        return self.access == "rw"


MAP_V1: tuple[Field, ...] = (
    Field("protocol_version", 0, "uint16", "r", f"Register map version, {PROTOCOL_VERSION} for this table."),
    Field("heartbeat", 1, "uint16", "r", "Incremented by the server at least once per second (wraps)."),
    Field("epoch", 2, "uint32", "r", "Random at daemon start: a change means the daemon restarted."),
    Field("state", 4, "uint16", "r", "Daemon state code (table below)."),
    Field("detail", 5, "uint16", "r", "Handshake detail code (table below)."),
    Field("cycle", 6, "uint32", "r", "Number of the last pipeline cycle published."),
    Field("seen", 8, "uint16", "r", "Objects detected in the last cycle."),
    Field("pickable", 9, "uint16", "r", "Objects that passed pick selection in the last cycle."),
    Field("remaining", 10, "uint16", "r", "Pickable objects not yet handed out (excl. acknowledged ones)."),
    Field("robot_frame", 11, "uint16", "r", "1 when robot_x … robot_rz hold the target in the robot base frame "
          "(a robot calibration is loaded), else 0."),
    Field("target_seq", 12, "uint16", "r", "Sequence number of the target record; 0 = no target (skips 0)."),
    Field("target_status", 13, "uint16", "r", "0 = none, 1 = offered (waiting for ack), 2 = acknowledged."),
    Field("target_age", 14, "uint32", "r", "Time since the target was published.", unit="ms"),
    Field("target_class", 16, "uint16", "r", "Class id of the target: 1 = the model card's first class, 2 = its "
          "second…; `/api/status` lists each id with its class name."),
    Field("target_rank", 17, "uint16", "r", "Rank of the target in its cycle (0 = first choice)."),
    Field("target_x", 18, "int32", "r", "Target x in the board frame.", scale=10, unit="0.1 mm"),
    Field("target_y", 20, "int32", "r", "Target y in the board frame.", scale=10, unit="0.1 mm"),
    Field("target_h", 22, "int32", "r", "Target height above the board.", scale=10, unit="0.1 mm"),
    Field("target_yaw", 24, "int32", "r", "Target yaw in the board frame.", scale=100, unit="0.01°"),
    Field("target_score", 26, "uint16", "r", "Detection score × 1000.", scale=1000, unit="1/1000"),
    Field("target_low_confidence", 27, "uint16", "r", "1 when the pose is low-confidence (e.g. poor depth)."),
    Field("robot_x", 28, "int32", "r", "Pick point x in the robot base frame (0 without robot calibration).",
          scale=10, unit="0.1 mm"),
    Field("robot_y", 30, "int32", "r", "Pick point y in the robot base frame.", scale=10, unit="0.1 mm"),
    Field("robot_z", 32, "int32", "r", "Pick point z in the robot base frame.", scale=10, unit="0.1 mm"),
    Field("robot_rx", 34, "int32", "r", "UR rotation vector x of the top-down grasp (tool z down, tool x along "
          "the part).", scale=10000, unit="0.0001 rad"),
    Field("robot_ry", 36, "int32", "r", "UR rotation vector y of the grasp.", scale=10000, unit="0.0001 rad"),
    Field("robot_rz", 38, "int32", "r", "UR rotation vector z of the grasp.", scale=10000, unit="0.0001 rad"),
    Field("command_code", 40, "uint16", "rw", "Command to execute (table below); written by the PLC."),
    Field("command_counter", 41, "uint16", "rw", "Written by the PLC: a change of value executes command_code once."),
    Field("ack_seq", 42, "uint16", "rw", "Written by the PLC: the target_seq it accepts."),
    Field("command_done", 43, "uint16", "r", "Last command_counter the server executed."),
    Field("command_result", 44, "uint16", "r", "Result of that command (table below)."),
)
APPENDED: tuple[Field, ...] = (
    Field("not_pickable", 45, "uint16", "r", "Objects detected in the last cycle that are not pickable "
          "(seen = pickable + not_pickable)."),
    Field("not_pickable_reason", 46, "uint16", "r", "The most common reason among them (reason codes below; "
          "ties: the lowest code; 0 = none)."),
    Field("target_tilt", 47, "int16", "r", "Target tilt: how steeply the part's axis rises along the direction of "
          "target_yaw (negative: it falls); 0 when target_tilt_low_confidence = 1.", scale=100, unit="0.01°", since=2),
    Field("target_tilt_low_confidence", 48, "uint16", "r", "1 when the depth cannot say how the part leans: "
          "target_tilt is 0 (the part is taken as lying flat).", since=2),
    Field("robot_grasp_rx", 49, "int32", "r", "UR rotation vector x of the grasp along the part: the top-down grasp "
          "turned by the tilt about tool y (tool x along the leaning part, fingers across it; 0 without robot "
          "calibration).", scale=10000, unit="0.0001 rad", since=2),
    Field("robot_grasp_ry", 51, "int32", "r", "UR rotation vector y of the grasp along the part.", scale=10000,
          unit="0.0001 rad", since=2),
    Field("robot_grasp_rz", 53, "int32", "r", "UR rotation vector z of the grasp along the part.", scale=10000,
          unit="0.0001 rad", since=2),
)
"""Registers after the v1 map: every v1 address (0–44) keeps its meaning."""
MAP: tuple[Field, ...] = MAP_V1 + APPENDED
FIELDS: dict[str, Field] = {f.name: f for f in MAP}
MAP_SIZE = max(f.address + f.count for f in MAP)
RECORD_FIRST = FIELDS["target_seq"].address
RECORD_LAST = FIELDS["robot_grasp_rz"].address + 1
"""The target record spans RECORD_FIRST..RECORD_LAST (the v1 record 12–39 and the tilt registers appended to it)."""

COMMANDS: dict[int, tuple[str, str]] = {
    1: ("trigger", "Run a pipeline cycle now (triggered mode)."),
    2: ("next", "Hand out the next target; allowed when the current one is acknowledged or there is none."),
    3: ("pick_done", "The acknowledged target was picked."),
    4: ("pick_failed", "The acknowledged target could not be picked: it goes on the avoid list."),
    5: ("reset", "Drop the current target and the handshake memory; the next target is offered at once."),
    6: ("snapshot", "Save the current frame and results for diagnosis."),
}
RESULTS: dict[int, str] = {
    0: "no command executed since the daemon started",
    1: "ok",
    2: "unknown command code",
    3: "rejected in the current handshake state (e.g. next before ack, pick_done without ack)",
}
STATE_MEANINGS: dict[State, str] = {
    State.STARTING: "daemon starting, no cycle yet",
    State.READY: "targets available",
    State.BIN_EMPTY: "no object detected in the bin",
    State.NONE_PICKABLE: "objects seen, none pickable (why: not_pickable_reason)",
    State.NO_MARKERS: "too few markers agree with the baseline; the ROI cannot be resolved",
    State.DRIFT: "markers moved from the commissioning baseline: camera or board bumped; recommission",
    State.CAMERA_FAULT: "camera disconnected or failing; reconnecting",
    State.ROBOT_DISCONNECTED: "RTDE robot not connected: targets computed (status page), not handed out",
    State.STOPPING: "daemon stopping",
}
DETAILS: dict[int, str] = {
    0: "target offered or acknowledged, nothing pending",
    1: "waiting for the PLC to acknowledge target_seq",
    2: "acknowledged: waiting for command next (2)",
    3: "waiting for a pickable object",
    4: "cell not ready (see state): no new target is handed out",
    5: "waiting for a fresh frame: taken after the last target's and younger than [publish] max_target_age_ms",
}


def _check_order(word_order: str) -> None:
    """Raise on an unknown word order."""
    if word_order not in ("big", "little"):
        raise ValueError(f"word order must be 'big' or 'little', not {word_order!r}")


def encode_value(field: Field, value: float, word_order: str = "big") -> list[int]:
    """Registers for one field's engineering value (fixed-point, saturated to the type's range)."""
    _check_order(word_order)
    lo, hi = _RANGE[field.type]
    raw = min(hi, max(lo, round(value * field.scale)))
    if field.count == 1:
        return [raw & 0xFFFF]
    raw &= 0xFFFFFFFF
    words = [raw >> 16, raw & 0xFFFF]
    return words if word_order == "big" else words[::-1]


def decode_value(field: Field, registers: Sequence[int], word_order: str = "big") -> float:
    """Engineering value of a field from its registers (inverse of :func:`encode_value`)."""
    _check_order(word_order)
    words = list(registers[: field.count])
    if field.count == 1:
        raw = words[0] & 0xFFFF
        if field.type == "int16" and raw >= 0x8000:
            raw -= 0x10000
    else:
        high, low = words if word_order == "big" else words[::-1]
        raw = (high << 16) | low
        if field.type == "int32" and raw >= 0x80000000:
            raw -= 0x100000000
    return raw / field.scale if field.scale != 1 else raw


def encode_block(values: Mapping[str, float], word_order: str = "big") -> list[int]:
    """The whole map as MAP_SIZE registers; fields not given read 0."""
    block = [0] * MAP_SIZE
    for name, value in values.items():
        field = FIELDS[name]
        block[field.address: field.address + field.count] = encode_value(field, value, word_order)
    return block


def decode_block(registers: Sequence[int], word_order: str = "big", first: int = 0) -> dict[str, float]:
    """Every field wholly inside ``registers`` (which start at address ``first``), decoded."""
    out: dict[str, float] = {}
    for f in MAP:
        i = f.address - first
        if i >= 0 and i + f.count <= len(registers):
            out[f.name] = decode_value(f, registers[i: i + f.count], word_order)
    return out


def writable_addresses() -> frozenset[int]:
    """Addresses the PLC may write."""
    return frozenset(a for f in MAP if f.writable for a in range(f.address, f.address + f.count))


_INTRO = """\
# Modbus register map (protocol_version {version})

*Generated from `daemon/publish/registers.py` by `render_markdown()`; a test fails if this file differs.*

The binpick daemon is a Modbus **server** (slave). A PLC polls it over Modbus TCP (default port 5020,
unit id 1) and/or Modbus RTU on a serial line. All data are **holding registers** (FC3 read; FC6/FC16/FC23
write); the same registers can also be read as input registers (FC4). Coils and discrete inputs are not
used (exception 1).

* **Addresses** below are 0-based PDU addresses; in 1-based "register numbers" (4xxxx, mbpoll's
  default) add 1: `protocol_version` is register 40001.
* **32-bit values** (uint32/int32) span two registers. Default word order is **big-endian, high word
  first** (`word_order = "big"`); `word_order = "little"` puts the low word first. Bytes inside a
  register are always big-endian, as Modbus defines.
* **Fixed point**: value = register value / scale (x, y, h in 0.1 mm; yaw and tilt in 0.01°; score × 1000;
  rotation vector in 0.0001 rad).
* **Tilt**: `target_tilt` is how steeply the part's long axis rises above the table along the direction of
  `target_yaw` (positive: the end at +½ length along the yaw is the higher one; a part lying flat reads 0).
  Where the depth cannot say, the tilt reads 0 and `target_tilt_low_confidence = 1`.
* **Robot frame**: with a robot calibration (`binpick calibrate robot`) loaded, `robot_frame = 1` and
  `robot_x` … `robot_rz` hold the pick as a UR TCP pose of the top-down grasp in the robot base (tool z
  pointing down, tool x along the part, the part taken as lying flat): p[x, y, z, rx, ry, rz] after scaling
  to m and rad. `robot_grasp_rx` … `robot_grasp_rz` are the rotation vector of the grasp along the part:
  the top-down grasp turned by the tilt about the tool's y axis, so that tool x follows the leaning part,
  the fingers (closing along tool y) close level across it and tool z is the part's normal. Pick with
  p[robot_x, robot_y, robot_z, robot_grasp_rx, robot_grasp_ry, robot_grasp_rz] and approach along its
  tool z. Without a calibration they all read 0. Read addresses 11–{rec1} in one request to get the flag
  with its record.
* **Consistency**: the target record (addresses {rec0}–39 and {tilt0}–{rec1}) is replaced as a whole under
  one lock; read addresses {rec0}–{rec1} with **one** FC3 request and it is never a mix of two targets.
* **Exceptions**: an address outside 0–{last} (or a read that runs past it) → exception code **2**
  (illegal data address). A write that touches a read-only register is rejected as a whole with
  exception code **2** as well; nothing is written.
* **Appended registers**: addresses {appended0}–{last} follow the v1 map; addresses 0–{v1last} keep their
  meaning, so a PLC program written for them needs no change (`protocol_version` says which map is served:
  check it with `≥` the version the program was written for, never `=`; see [Map versions](#map-versions)).
* **Counters** (heartbeat, target_seq, command_counter) wrap at 65536; compare them with `!=`, never `<`.
* **epoch** is random at each daemon start: if it changes, the daemon restarted, the handshake is
  reset and any target you had not acknowledged is gone. A PLC reconnect changes nothing.

## Handshake

1. The daemon publishes a target with a new `target_seq` (≠ 0) and `target_status = 1`.
2. The PLC reads the record in one FC3 request, checks `state = 1` (ready) and `target_seq ≠ 0`,
   and acknowledges by writing that number to `ack_seq`. `target_status` becomes 2. An unacknowledged
   target is never replaced by a different object (it stays until acknowledged or `reset`, even if the
   cell leaves `ready`: check `state` and `target_age`). An acknowledged target is not handed out again:
   an object within {same:g} mm of it is skipped for the next {memory} cycles.
3. After the pick the PLC reports `pick_done` (3) or `pick_failed` (4), then asks for the next target
   with `next` (2). A pick_failed position goes on the daemon's avoid list.

A command executes **exactly once per change of `command_counter`**: write `command_code` and
`command_counter` together (one FC16 write to addresses 40–41) with a counter different from the last
one; re-writing the same counter value does nothing, however often. The counter starts at 0 at daemon
start, so use 1…65535 (skip 0 on wrap). `command_done` echoes the executed counter and
`command_result` its result.

```
PLC                                         binpick daemon
 |  FC3 read 0..{last}                              |
 |<-------------- state=1, target_seq=N, status=1
 |  FC6 write ack_seq (42) = N                  |
 |--------------------------------------------->|  status=2, target kept
 |        ... robot picks ...                   |
 |  FC16 write 40..41 = [3 pick_done, C+1]      |
 |--------------------------------------------->|  command_done=C+1, result=1
 |  FC16 write 40..41 = [2 next, C+2]           |
 |--------------------------------------------->|  command_done=C+2
 |  FC3 read 0..{last}                              |
 |<-------------- target_seq=N+1, status=1 (when a pickable object is seen)
```
"""


_CONNECTIONS = """
## Connections (Modbus TCP)

* **Idle timeout**: a connection that sends nothing for `idle_timeout_s` (default {idle:g} s) is closed. Poll
  more often than that, or have the client reconnect when its connection is closed.
* **Connection limit**: at most `max_connections` (default {limit}) at once. A new client at the limit takes the
  place of the connection idle longest, provided that one has sent nothing for {in_use:g} s or more: a PLC always
  gets in, however many connections others leave open. When every connection has sent something within the last
  {in_use:g} s (all in use), the newcomer is refused instead (closed at once, no answer): a working client is
  never cut off for another one.
* Clients not in `allow` are closed at once too. Refused and closed connections are logged once a minute per
  kind (not allowed, all in use, dropped for a newcomer, idle timeout), with how many since the last such line.
"""


def _table(rows: Sequence[Sequence[str]], header: Sequence[str]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _versions() -> list[tuple[str, str, str]]:
    """One row per map version: the address range it adds and those registers' names."""
    rows = []
    for version in range(1, PROTOCOL_VERSION + 1):
        added = [f for f in MAP if f.since == version]
        span = f"{added[0].address}–{added[-1].address + added[-1].count - 1}"
        names = [f"`{f.name}`" for f in added]
        rows.append((str(version), span if version == 1 else f"adds {span}",
                     ", ".join(names) if len(names) <= 6 else f"{names[0]} … {names[-1]}"))
    return rows


def render_markdown() -> str:
    """The text of docs/modbus.md, generated from the map table."""
    rows = [(str(f.address), f"4{f.address + 1:04d}", str(f.count), f"`{f.name}`", f.type,
             "1" if f.scale == 1 else str(f.scale), f.unit or "–", f.access, f.description) for f in MAP]
    out = [_INTRO.format(version=PROTOCOL_VERSION, rec0=RECORD_FIRST, rec1=RECORD_LAST, last=MAP_SIZE - 1,
                        same=SAME_OBJECT_MM, memory=MEMORY_CYCLES, appended0=APPENDED[0].address,
                        tilt0=FIELDS["target_tilt"].address, v1last=max(f.address + f.count for f in MAP_V1) - 1)]
    out.append("\n## Registers\n\n")
    out.append(_table(rows, ("address", "register", "count", "name", "type", "scale", "unit", "access",
                             "description")))
    out.append("\n## Map versions\n\n")
    out.append("`protocol_version` is the map served. A version only adds registers after the previous map; every "
               "address it had keeps its meaning.\n\n")
    out.append(_table(_versions(), ("version", "addresses", "registers")))
    out.append("\n## State codes (`state`)\n\n")
    out.append(_table([(str(int(s)), s.name.lower(), STATE_MEANINGS[s]) for s in State],
                      ("code", "state", "meaning")))
    out.append("\n## Reason codes (`not_pickable_reason`)\n\n")
    out.append("Why an object is not pickable: the first `[picking]` rule it fails, checked in this order. The "
               "status page and `/api/targets` show the same reasons by name.\n\n")
    out.append(_table([(str(NO_REASON), "–", "none: nothing left out")]
                      + [(str(int(r)), r.label, m) for r, m in MEANINGS.items()], ("code", "reason", "meaning")))
    out.append("\n## Detail codes (`detail`)\n\n")
    out.append(_table([(str(k), v) for k, v in DETAILS.items()], ("code", "meaning")))
    out.append("\n## Command codes (`command_code`)\n\n")
    out.append(_table([(str(k), n, d) for k, (n, d) in COMMANDS.items()], ("code", "command", "effect")))
    out.append("\n## Command results (`command_result`)\n\n")
    out.append(_table([(str(k), v) for k, v in RESULTS.items()], ("code", "meaning")))
    defaults = ModbusConfig()
    out.append(_CONNECTIONS.format(idle=defaults.idle_timeout_s, limit=defaults.max_connections, in_use=IN_USE_S))
    return "".join(out)
