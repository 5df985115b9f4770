"""Per-tick setpoints generated in chunks: what every target's profiles return (``hil/<t>/
profiles.py``), so that a run of any length holds one chunk, never the whole profile."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Evaluator = Callable[[np.ndarray], np.ndarray]  # tick indices -> the values at those ticks
CHUNK_TICKS = 8192


class Setpoints:
    """One setpoint per tick, generated in chunks of ``CHUNK_TICKS`` on demand: a run of any
    length holds one chunk, never the whole profile. ``sp[k]`` is tick ``k``'s setpoint;
    ``len(sp)`` the run's ticks; ``sp.array()`` the whole profile (tests, small runs)."""

    def __init__(self, evaluate: Evaluator, n: int) -> None:
        self.evaluate = evaluate
        self.n = n
        self._k0 = 0
        self._chunk = np.zeros(0)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, k: int) -> float:
        i = k - self._k0
        if not 0 <= i < len(self._chunk):
            if not 0 <= k < self.n:
                raise IndexError(k)
            self._k0 = k
            self._chunk = self.evaluate(np.arange(k, min(k + CHUNK_TICKS, self.n)))
            i = 0
        return float(self._chunk[i])

    def array(self) -> np.ndarray:
        return np.ascontiguousarray(self.evaluate(np.arange(self.n)), dtype=np.float64)
