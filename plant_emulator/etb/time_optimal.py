"""Time-optimal (single-switch bang-bang) step bound of the ETB plant.

A controller limited to |duty| <= duty_limit cannot make the plate step faster than the
bang-bang trajectory: +duty_limit (full drive) until a switch time t_s, then -duty_limit (full
braking, back-EMF helping) until the plate comes to rest. Choosing t_s so that the rest point is
exactly the target gives the fastest step of that family; its 10-90 % rise time is the bound the
bench compares a position controller against.

The run is a noiseless ``EtbPlant`` stepped substep by substep through the very same
``step_substeps`` code the bench uses (no second implementation of the physics). The substep that
contains the switch uses the PWM-average duty (fraction before the switch * (+d) + fraction after
* (-d)), so the rest point is a continuous, increasing function of t_s and bisection converges.

Caveat: the plate arrives with the braking current still flowing (several amperes negative);
holding it exactly there needs the current brought back to the holding value during the last
millisecond, which is the extra switch of the true third-order optimum (duty -> V, L/R = 1 ms).
That tail does not change the 10-90 % rise time.
"""

from __future__ import annotations

from dataclasses import dataclass

from plant_emulator.etb.model import EtbPlant, holding_current
from plant_emulator.etb.params import DEFAULT_ETB, EtbParams


@dataclass
class SwitchRun:
    """One single-switch run, sampled every substep (t = k h, k = 0 .. len - 1)."""

    t_s: list[float]
    pos_pct: list[float]
    i_a: list[float]
    rest_pos_pct: float  # position where the speed first returns to zero after the switch
    arrival_s: float  # instant of that zero speed (interpolated within the substep)
    hit_stop: bool  # the plate reached the 100 % stop before stopping on its own


def _duty_at(k: int, h: float, t_switch: float, d: float) -> float:
    """PWM-average duty over substep [k h, (k+1) h] for +d before t_switch and -d after."""
    t0 = k * h
    t1 = t0 + h
    if t1 <= t_switch:
        return d
    if t0 >= t_switch:
        return -d
    f = (t_switch - t0) / h
    return d * f - d * (1.0 - f)


def simulate_single_switch(
    params: EtbParams,
    from_pct: float,
    to_pct: float,
    duty_limit: float,
    t_switch_s: float,
    t_max_s: float = 0.5,
) -> SwitchRun:
    """Run +duty_limit, switch to -duty_limit at ``t_switch_s``, stop when the plate rests.

    Starts at rest at ``from_pct`` with the current at the friction-free holding value
    i = tau_spring(th0)/Km (the plate is then held with the full stiction margin both ways).
    ``to_pct`` only sets the direction of the step.
    """
    plant = EtbPlant(params, seed=0, pos0_pct=from_pct)
    plant.i_a = holding_current(params, from_pct)
    h = params.substep_s
    d = duty_limit if to_pct >= from_pct else -duty_limit
    up = d > 0.0
    t, pos, cur = [0.0], [plant.pos_pct], [plant.i_a]
    n_max = int(round(t_max_s / h))
    rest, arrival, hit = pos[-1], t_max_s, False
    moved = False
    for k in range(n_max):
        v_prev = plant.vel_rad_s
        plant.step_substeps(_duty_at(k, h, t_switch_s, d), True, 1)
        t.append((k + 1) * h)
        pos.append(plant.pos_pct)
        cur.append(plant.i_a)
        v = plant.vel_rad_s
        moving_fwd = v > 0.0 if up else v < 0.0
        moved = moved or moving_fwd
        if (k + 1) * h > t_switch_s and (moved or k * h >= t_switch_s) and not moving_fwd:
            stop_pct = 100.0 if up else 0.0
            hit = moved and pos[-1] == stop_pct
            frac = v_prev / (v_prev - v) if v_prev != v else 1.0
            arrival = (k + frac) * h
            rest = max(pos[-2:]) if up else min(pos[-2:])
            break
    return SwitchRun(t, pos, cur, rest, arrival, hit)


def _crossing_time(t: list[float], y: list[float], level: float, up: bool) -> float:
    """First time y crosses ``level`` (linear interpolation between samples)."""
    for k in range(1, len(y)):
        if (y[k] >= level) if up else (y[k] <= level):
            y0, y1 = y[k - 1], y[k]
            f = 1.0 if y1 == y0 else (level - y0) / (y1 - y0)
            return t[k - 1] + f * (t[k] - t[k - 1])
    return float("nan")


def time_optimal_step(
    params: EtbParams = DEFAULT_ETB,
    from_pct: float = 10.0,
    to_pct: float = 80.0,
    duty_limit: float = 0.9,
    tol_pct: float = 1e-4,
) -> dict:
    """Fastest single-switch step from rest at ``from_pct`` to rest at ``to_pct``.

    Bisects the switch time t_s in [0, 0.3 s] on rest_pos(t_s) - to_pct (monotone increasing
    for an upward step) until within ``tol_pct`` or the interval is below 1 ns. Returns
    ``rise_time_ms`` (10 %..90 % of the step, interpolated), ``switch_time_ms``,
    ``arrival_time_ms`` (speed back to zero), ``rest_pos_pct``, ``peak_current_a``,
    ``arrival_current_a`` and ``run`` (the ``SwitchRun``).
    """
    up = to_pct >= from_pct
    sign = 1.0 if up else -1.0
    lo, hi = 0.0, 0.3
    best = simulate_single_switch(params, from_pct, to_pct, duty_limit, hi)
    if sign * (best.rest_pos_pct - to_pct) < 0.0:
        raise ValueError("target not reachable within 0.3 s of full drive")
    t_best = hi
    while hi - lo > 1e-9:
        mid = 0.5 * (lo + hi)
        run = simulate_single_switch(params, from_pct, to_pct, duty_limit, mid)
        err = sign * (run.rest_pos_pct - to_pct)
        if abs(err) < abs(sign * (best.rest_pos_pct - to_pct)):
            best, t_best = run, mid
        if abs(err) <= tol_pct:
            break
        if err < 0.0:
            lo = mid
        else:
            hi = mid
    span = to_pct - from_pct
    t10 = _crossing_time(best.t_s, best.pos_pct, from_pct + 0.1 * span, up)
    t90 = _crossing_time(best.t_s, best.pos_pct, from_pct + 0.9 * span, up)
    k_arr = min(len(best.i_a) - 1, int(best.arrival_s / params.substep_s))
    return {
        "rise_time_ms": (t90 - t10) * 1e3,
        "switch_time_ms": t_best * 1e3,
        "arrival_time_ms": best.arrival_s * 1e3,
        "rest_pos_pct": best.rest_pos_pct,
        "peak_current_a": max(best.i_a, key=abs),
        "arrival_current_a": best.i_a[k_arr],
        "run": best,
    }
