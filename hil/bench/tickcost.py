"""What an ECU's tick costs, measured in this process: ``time.perf_counter_ns`` around each call
of a node's tick method. ``hil bench``'s winch tick cost and ``tools/tick_cost.py`` both use it.

:class:`TickTimer` replaces the method on the instance for the duration of a ``with`` block.
An ``EcuNode``'s ``tick`` covers the executive, COM transmit and the UDS server;
``node.executive``'s ``tick`` covers the firmware's tasks and COM transmit. After each call,
outside the timing, ``classify()`` names the bucket the call's time goes to (None: dropped,
e.g. a tick before RUN). :func:`quantiles` summarises a bucket.

A measurement, not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

ALL = "all"


class TickTimer:
    """``with TickTimer(obj, "tick", classify) as t:`` times every ``obj.tick()`` into
    ``t.us[bucket]`` (microseconds); ``t.clear()`` drops what was timed so far (a warm-up)."""

    def __init__(self, obj: Any, name: str = "tick",
                 classify: Callable[[], str | None] | None = None) -> None:
        self.obj, self.name = obj, name
        self.classify = classify or (lambda: ALL)
        self.us: dict[str, list[float]] = {}
        self.count = 0
        self._own: dict[str, Any] = {}  # the instance's own attribute, if it had one

    def clear(self) -> None:
        self.us.clear()
        self.count = 0

    def __enter__(self) -> TickTimer:
        self._own = {k: v for k, v in vars(self.obj).items() if k == self.name}
        real = getattr(self.obj, self.name)
        clock = time.perf_counter_ns
        classify = self.classify

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = clock()
            result = real(*args, **kwargs)
            dt = clock() - t0
            bucket = classify()
            if bucket is not None:
                self.us.setdefault(bucket, []).append(dt / 1000)
                self.count += 1
            return result

        setattr(self.obj, self.name, timed)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.name in self._own:
            setattr(self.obj, self.name, self._own[self.name])
        else:
            delattr(self.obj, self.name)  # the class's method again


def p99(sorted_us: Sequence[float]) -> float:
    """The 99th percentile of a sorted sample, the nearest rank below: ``us[int(0.99 (n -
    1))]``."""
    return sorted_us[int(0.99 * (len(sorted_us) - 1))]


def quantiles(us: Sequence[float]) -> dict:
    """``{median, p99, max, mean, n}`` in us, rounded to 0.1 us (all None for no sample)."""
    if not us:
        return {"median": None, "p99": None, "max": None, "mean": None, "n": 0}
    s = sorted(us)
    return {"median": round(statistics.median(s), 1), "p99": round(p99(s), 1),
            "max": round(s[-1], 1), "mean": round(statistics.fmean(s), 1), "n": len(s)}
