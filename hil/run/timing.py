"""Wall-clock statistics of a node's loop in constant memory: histograms of durations.

A 1-hour run at 1 kHz has 3.6 million periods; keeping each one (the old per-tick lists) made
memory grow with the run. :class:`Histogram` keeps counts in fixed bins instead, fine where it
matters (1 us up to 2 ms, then 10 us up to 20 ms, then 1 ms up to 1 s, and one overflow bin),
plus the exact count, sum and maximum. Percentiles are read from the bins with the bin's upper
edge (conservative by at most one bin width: 1 us below 2 ms).
"""

from __future__ import annotations

from bisect import bisect_right

# Bin upper edges in ns: 1 us bins to 2 ms, 10 us bins to 20 ms, 1 ms bins to 1 s.
_EDGES_NS: tuple[int, ...] = tuple(
    [i * 1_000 for i in range(1, 2_001)]
    + [2_000_000 + i * 10_000 for i in range(1, 1_801)]
    + [20_000_000 + i * 1_000_000 for i in range(1, 981)]
)


class Histogram:
    """Counts of non-negative durations (ns) in fixed bins; percentiles, max and mean."""

    __slots__ = ("counts", "n", "total_ns", "max_ns")

    def __init__(self) -> None:
        self.counts = [0] * (len(_EDGES_NS) + 1)  # + overflow
        self.n = 0
        self.total_ns = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        if ns < 0:
            ns = -ns
        self.counts[bisect_right(_EDGES_NS, ns - 1)] += 1  # bin i holds (edge[i-1], edge[i]]
        self.n += 1
        self.total_ns += ns
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile_us(self, q: float) -> float | None:
        """The ``q``-th percentile (0..100) in us (upper bin edge); None when empty."""
        if self.n == 0:
            return None
        rank = q / 100.0 * self.n
        acc = 0
        for i, c in enumerate(self.counts):
            acc += c
            if acc >= rank and c:
                return (_EDGES_NS[i] if i < len(_EDGES_NS) else self.max_ns) / 1e3
        return self.max_ns / 1e3

    def summary(self, name: str) -> dict[str, float | int | None]:
        if self.n == 0:
            return {f"{name}_n": 0}
        return {
            f"{name}_n": self.n,
            f"{name}_p50_us": self.percentile_us(50),
            f"{name}_p99_us": self.percentile_us(99),
            f"{name}_p999_us": self.percentile_us(99.9),
            f"{name}_max_us": self.max_ns / 1e3,
            f"{name}_mean_us": self.total_ns / self.n / 1e3,
        }

    def bins_us(self) -> tuple[list[float], list[int]]:
        """Non-empty bins as (upper edge us, count): for the report's histogram plot."""
        edges, counts = [], []
        for i, c in enumerate(self.counts):
            if c:
                edges.append((_EDGES_NS[i] if i < len(_EDGES_NS) else self.max_ns) / 1e3)
                counts.append(c)
        return edges, counts
