"""Signal maps: the firmware variable behind each DBC signal (one table per ECU target).

A target's map is ``{(message, signal): FwSignal(var, q)}``. ``firmware.node`` builds the ECU's
COM from it: received signals are read by variable name, transmitted ones are read from the
application's variable of that name and saturated to the DBC's ``[min|max]``. ``q`` is the
variable's format, which the DBC's power-of-two scale must match (``scale == 2**-q``), so a raw
bus integer *is* the firmware value. Bit width, sign and range come from the DBC only.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class FwSignal:
    """Firmware side of one bus signal: variable name (its suffix names the format) and Q."""

    var: str
    q: int = 0
