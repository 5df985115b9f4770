"""Latched diagnostic trouble codes (DTCs) with their reasons.

A DTC is one bit of a 16-bit mask (the ``DtcMask`` signal of the status frame). Setting it
latches it until the ECU is reset (or a tester clears it: UDS 0x14), and the first occurrence
is recorded with the tick it happened on, a reason code and one freeze value (the measurement
that tripped it, in its own format), so the report can say *why* without a float in the tick.
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass, field

from canlayer.intwidth import I32, U8, U16


@dataclass(slots=True)
class DtcRecord:
    bit: U8
    first_tick: I32
    freeze_value: I32


@dataclass(slots=True)
class DtcMemory:
    mask: U16 = 0
    records: dict[int, DtcRecord] = field(default_factory=dict)
    frozen: bool = False  # UDS 0x85 02 (DTC setting off): nothing new is latched

    def set(self, bit: int, tick: int, freeze_value: int = 0) -> bool:
        """Latch ``bit``; returns True when it was newly set."""
        m = 1 << bit
        if self.mask & m or self.frozen:
            return False
        self.mask |= m
        self.records[bit] = DtcRecord(bit, tick, freeze_value)
        return True

    def is_set(self, bit: int) -> bool:
        return bool(self.mask & (1 << bit))

    def clear(self) -> None:
        """UDS 0x14: forget every DTC (a fault still present sets its DTC again)."""
        self.mask = 0
        self.records.clear()
