"""Configuration of the Modbus publisher (the ``[modbus]`` table of the daemon's configuration)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ModbusConfig:
    """Modbus TCP and/or RTU server settings; ``allow`` empty means any client address."""

    enabled: bool = False
    tcp_enabled: bool = True
    bind: str = "127.0.0.1"
    port: int = 5020
    unit_id: int = 1
    allow: tuple[str, ...] = ()
    rtu_enabled: bool = False
    rtu_device: str = ""
    baud: int = 19200
    parity: str = "N"
    stop_bits: int = 1
    word_order: str = "big"

    def __post_init__(self) -> None:
        """Reject settings the server cannot honour."""
        if self.parity not in ("N", "E", "O"):
            raise ValueError(f"modbus parity must be N, E or O, not {self.parity!r}")
        if self.stop_bits not in (1, 2):
            raise ValueError(f"modbus stop_bits must be 1 or 2, not {self.stop_bits!r}")
        if self.word_order not in ("big", "little"):
            raise ValueError(f"modbus word_order must be 'big' or 'little', not {self.word_order!r}")
        if not 0 < self.unit_id < 248:
            raise ValueError(f"modbus unit_id must be 1..247, not {self.unit_id}")
        if not 0 <= self.port < 65536:
            raise ValueError(f"modbus port out of range: {self.port}")
        if self.rtu_enabled and not self.rtu_device:
            raise ValueError("modbus rtu_enabled needs rtu_device")
