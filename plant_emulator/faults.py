"""Fault injection: the specs a user gives (``--fault KIND[:VALUE]@T``) and their per-tick plan.

Generic faults, offered by every target (``T`` in seconds of run time; "the sensor frame" is the
target's ``fault_message``, ``ETB_SENSORS`` for the throttle):

* ``sensor-drop:MS@T``    the plant sends no sensor frame for MS ms from T
* ``crc-corrupt:N@T``     the next N sensor frames from T carry a bit error (CRC fails): the most
  significant bit of the frame's first payload signal flips, so a frame used by mistake would
  jump visibly (62 % of travel for ``Tps1Raw``)
* ``counter-repeat:N@T``  the next N sensor frames from T repeat the previous alive counter
* ``counter-repeat-every:N@T``  from T on, every N-th sensor frame repeats the previous alive
  counter, for good (N = 2: every second frame is rejected, a 50 % error rate that never lets
  the receive timeout fire; the receiver's error bucket must catch it)
* ``plant-stop@T``        the plant stops transmitting for good (the bench's sync goes on)
* ``ecu-stop@T``          the ECU stops at tick T (no more frames: a crashed or unpowered ECU)
* ``ecu-hang@T``          the ECU's firmware task never returns from tick T (a stuck loop): the
  ECU's task watchdog must catch it

A target adds its own kinds, applied by its bench (the throttle's, ``plant_emulator/etb/bench.py``:
``tps2-offset:PCT@T``, and the wear faults ``friction-scale:F@T``, ``preload-scale:F@T``,
``friction-drift:F/S@T``). Value forms a target may use besides ``MS``/``N`` (whole numbers
>= 1) and plain numbers (``PCT``): ``F``, a factor in ``(0, FACTOR_MAX]``, and ``F/S``, a factor
and a period in seconds > 0 (``F`` alone means S = 1), kept in ``Fault.value`` and
``Fault.period_s``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from canlayer.timebase import TICK_US

GENERIC_FAULTS: dict[str, str | None] = {
    "sensor-drop": "MS",
    "crc-corrupt": "N",
    "counter-repeat": "N",
    "counter-repeat-every": "N",
    "plant-stop": None,
    "ecu-stop": None,
    "ecu-hang": None,
}
ECU_SIDE_FAULTS = ("ecu-stop", "ecu-hang")
FRAME_FAULTS = ("sensor-drop", "crc-corrupt", "counter-repeat", "counter-repeat-every",
                "plant-stop")  # the ones that change the plant's frames (a target's act on physics)
WHOLE_NUMBER_UNITS = ("N", "MS")
FACTOR_UNITS = ("F", "F/S")  # a factor F > 0; "F/S": and a period S > 0 s (default 1)
FACTOR_MAX = 1000.0  # a larger factor is no wear any more (and overflows a drift)

_SPEC = re.compile(r"^(?P<kind>[a-z0-9-]+)(?::(?P<value>[^@]+))?@(?P<at>.+)$")


class FaultError(ValueError):
    """A fault spec that cannot be applied (one line for the user)."""


@dataclass(frozen=True)
class Fault:
    kind: str
    value: float | None
    at_ms: int
    period_s: float | None = None  # the S of an ``F/S`` value (None for other forms)

    @property
    def at_tick(self) -> int:
        return self.at_ms * 1000 // TICK_US

    @property
    def count(self) -> int:
        return int(self.value or 0)


def usage(kinds: Mapping[str, str | None]) -> str:
    forms = [f"{k}:{v}@T" if v else f"{k}@T" for k, v in kinds.items()]
    return "expected one of " + ", ".join(forms) + " (T in seconds)"


def parse_fault(spec: str, kinds: Mapping[str, str | None] = GENERIC_FAULTS) -> Fault:
    """Parse one ``--fault`` spec against the fault kinds of a target."""
    m = _SPEC.match(spec.strip())
    if not m:
        raise FaultError(f"bad --fault {spec!r}: {usage(kinds)}")
    kind, value_s, at_s = m["kind"], m["value"], m["at"]
    if kind not in kinds:
        raise FaultError(f"unknown fault {kind!r} in {spec!r}: {usage(kinds)}")
    try:
        at = float(at_s)
    except ValueError:
        raise FaultError(f"bad time {at_s!r} in --fault {spec!r} (seconds expected)") from None
    if not math.isfinite(at * 1000) or at < 0:
        raise FaultError(f"bad time {at_s!r} in --fault {spec!r} (seconds >= 0 expected)")
    unit = kinds[kind]
    value: float | None = None
    if unit is None:
        if value_s is not None:
            raise FaultError(f"fault {kind!r} takes no value: use {kind}@T")
    else:
        if value_s is None:
            raise FaultError(f"fault {kind!r} needs a value: use {kind}:{unit}@T")
        factor_s, slash, period_text = (value_s.partition("/") if unit == "F/S"
                                        else (value_s, "", ""))
        value = _number(factor_s, spec)
        if unit in WHOLE_NUMBER_UNITS and (value < 1 or value != int(value)):
            raise FaultError(f"{kind} needs a whole number >= 1, got {value_s!r}")
        if unit in FACTOR_UNITS and not 0 < value <= FACTOR_MAX:
            raise FaultError(f"{kind} needs a factor F > 0 and at most {FACTOR_MAX:g}, "
                             f"got {factor_s!r}")
        if unit == "F/S":
            period = _number(period_text, spec) if slash else 1.0
            if period <= 0:
                raise FaultError(f"{kind} needs a period S > 0 seconds, got {period_text!r}")
            return Fault(kind, value, int(round(at * 1000)), period)
    return Fault(kind, value, int(round(at * 1000)))


def _number(text: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultError(f"bad value {text!r} in --fault {spec!r}") from None
    if not math.isfinite(value):
        raise FaultError(f"bad value {text!r} in --fault {spec!r}")
    return value


def ecu_stop_tick(faults: Iterable[Fault], kind: str = "ecu-stop") -> int | None:
    """The first tick of an ECU-side fault (``ecu-stop`` or ``ecu-hang``), or None."""
    ticks = [f.at_tick for f in faults if f.kind == kind]
    return min(ticks) if ticks else None


def frame_faults(faults: Iterable[Fault]) -> list[Fault]:
    """The faults that change the plant's frames (drop, corrupt, repeat a counter, silence)."""
    return [f for f in faults if f.kind in FRAME_FAULTS]


@dataclass
class FaultPlan:
    """Per-tick state of the generic plant-side faults; target kinds go to ``target_faults``."""

    faults: list[Fault]
    crc_left: int = 0
    repeat_left: int = 0
    repeat_every: int = 0  # counter-repeat-every: period N (0: off)
    repeat_from: int = 0  # ... and the tick it started at
    drop_until: int = -1
    stopped_from: int | None = None
    starting: list[Fault] = field(default_factory=list)  # target faults starting this tick

    def start_tick(self, k: int) -> None:
        self.starting.clear()
        for f in self.faults:
            if f.at_tick != k:
                continue
            if f.kind == "crc-corrupt":
                self.crc_left += f.count
            elif f.kind == "counter-repeat":
                self.repeat_left += f.count
            elif f.kind == "counter-repeat-every":
                self.repeat_every, self.repeat_from = f.count, k
            elif f.kind == "sensor-drop":
                self.drop_until = max(self.drop_until, k + f.count * 1000 // TICK_US)
            elif f.kind == "plant-stop":
                self.stopped_from = k
            elif f.kind not in GENERIC_FAULTS:
                self.starting.append(f)

    def repeats_at(self, k: int) -> bool:
        """Whether ``counter-repeat-every`` makes the sensor frame of tick ``k`` a repeat
        (ticks ``T + N - 1``, ``T + 2N - 1``, ...; N = 1 repeats every frame)."""
        n = self.repeat_every
        return n > 0 and k >= self.repeat_from and (k - self.repeat_from) % n == n - 1

    @property
    def silent(self) -> bool:
        return self.stopped_from is not None
