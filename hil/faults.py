"""Fault injection specs from the command line.

Grammar (T in seconds of run time):

* ``tps2-offset:PCT@T``   the plant adds PCT % of travel to TPS2 from T on
* ``sensor-drop:MS@T``    the plant sends no ETB_SENSORS frame for MS ms from T
* ``crc-corrupt:N@T``     the next N ETB_SENSORS frames from T carry a bit error (CRC fails)
* ``counter-repeat:N@T``  the next N ETB_SENSORS frames from T repeat the previous counter
* ``plant-stop@T``        the plant stops transmitting (sensors, aux, demand) for good
* ``ecu-stop@T``          the ECU stops at tick T (no more frames: a crashed or unpowered ECU)
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

FAULT_KINDS = {
    "tps2-offset": "PCT",
    "sensor-drop": "MS",
    "crc-corrupt": "N",
    "counter-repeat": "N",
    "plant-stop": None,
    "ecu-stop": None,
}

_SPEC = re.compile(r"^(?P<kind>[a-z0-9-]+)(?::(?P<value>[^@]+))?@(?P<at>.+)$")


class FaultError(ValueError):
    pass


@dataclass(frozen=True)
class Fault:
    kind: str
    value: float | None
    at_ms: int

    @property
    def count(self) -> int:
        return int(self.value or 0)


def _usage() -> str:
    forms = [f"{k}:{v}@T" if v else f"{k}@T" for k, v in FAULT_KINDS.items()]
    return "expected one of " + ", ".join(forms) + " (T in seconds)"


def parse_fault(spec: str) -> Fault:
    m = _SPEC.match(spec.strip())
    if not m:
        raise FaultError(f"bad --fault {spec!r}: {_usage()}")
    kind, value_s, at_s = m["kind"], m["value"], m["at"]
    if kind not in FAULT_KINDS:
        raise FaultError(f"unknown fault {kind!r} in {spec!r}: {_usage()}")
    try:
        at = float(at_s)
    except ValueError:
        raise FaultError(f"bad time {at_s!r} in --fault {spec!r} (seconds expected)") from None
    if not math.isfinite(at) or at < 0:
        raise FaultError(f"bad time {at_s!r} in --fault {spec!r} (seconds >= 0 expected)")
    unit = FAULT_KINDS[kind]
    value: float | None = None
    if unit is None:
        if value_s is not None:
            raise FaultError(f"fault {kind!r} takes no value: use {kind}@T")
    else:
        if value_s is None:
            raise FaultError(f"fault {kind!r} needs a value: use {kind}:{unit}@T")
        try:
            value = float(value_s)
        except ValueError:
            raise FaultError(f"bad value {value_s!r} in --fault {spec!r}") from None
        if not math.isfinite(value):
            raise FaultError(f"bad value {value_s!r} in --fault {spec!r}")
        if unit in ("N", "MS") and (value < 1 or value != int(value)):
            raise FaultError(f"{kind} needs a whole number >= 1, got {value_s!r}")
    return Fault(kind, value, int(round(at * 1000)))


def ecu_stop_tick(faults: list[Fault]) -> int | None:
    ticks = [f.at_ms for f in faults if f.kind == "ecu-stop"]
    return min(ticks) if ticks else None
