"""``hil bench``'s winch tick cost (``hil.winch.bench.winch_tick_cost``) and the tick timer it
shares with ``tools/tick_cost.py`` (``hil.bench.tickcost``): the keys are there for a tiny
number of ticks; no speed is asserted."""

from __future__ import annotations

import pytest

from hil.bench.tickcost import TickTimer


def test_the_bench_times_the_winch_tick_with_pid_and_mpc() -> None:
    """``hil bench``'s ``winch_tick_us`` on 0.2 s each: every key there, the MPC's solve ticks
    apart (one in ten of the ticks in RUN); no speed is asserted."""
    from hil.winch.bench import winch_tick_cost

    w = winch_tick_cost(0.2)
    for key in ("median", "p99", "max", "mean", "ticks"):
        assert w["pid"][key] > 0 and w["mpc"][key] > 0
    mpc = w["mpc"]
    for key in ("solve_tick_median", "solve_tick_p99", "solve_tick_max"):
        assert mpc[key] > 0
    assert mpc["solves"] == pytest.approx(mpc["ticks"] / 10, abs=1)


def test_the_tick_timer_buckets_and_puts_the_method_back() -> None:
    class Node:
        def tick(self) -> int:
            return 1

    node = Node()
    kinds = iter(["a", None, "b", "a"])
    with TickTimer(node, "tick", lambda: next(kinds)) as t:
        assert [node.tick() for _ in range(4)] == [1] * 4
    assert {k: len(v) for k, v in t.us.items()} == {"a": 2, "b": 1} and t.count == 3
    assert "tick" not in vars(node) and node.tick() == 1
