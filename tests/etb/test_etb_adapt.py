"""The online friction estimator (``firmware/etb/adapt.py``) at tick level, width-checked.

A synthetic plate that obeys the calibration's own model exactly (``I = G_th^-1 theta + Fc
sign(v) + Ic s_lh``, with the model's TPS quantization) checks the observer and the RLS without
a plant; hypothesis drives it with non-exciting and adversarial inputs (noise only, a constant,
saturated and random values at the ends of the widths) and checks the covariance protection: no
overflow (the suite runs width-checked), P bounded and positive semidefinite, estimates inside
their bounds and, on data without information, where they were.
"""

from __future__ import annotations

import copy
import functools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware.common.blocks.rls import (
    PHI_ONE_Q14,
    RlsState,
    _rls_update_2,
    _rls_update_n,
    idx,
)
from firmware.etb.adapt import (
    FC,
    GATE_HOLD,
    GATE_SAT,
    GATE_SLOW,
    IC,
    adapt_init,
    adapt_step,
    estimates_q10,
    observe,
)
from firmware.etb.calibration import build_calibration, resolve

V = resolve()
FC_A, IC_A = V["friction_fc_a"], V["ff_preload_a"]


def synthetic(n: int, amp_pct: float = 30.0, f_hz: float = 1.0, mid_pct: float = 50.0,
              fc_a: float = FC_A, ic_a: float = IC_A, noise_a: float = 0.0, seed: int = 0):
    """Positions (% Q8) and currents (A Q10) of a plate moving on a sine and obeying the
    calibration's model: I = (th'' + a1 th' + a0 (th - lh)) / b + Fc sign(th') + Ic."""
    t = np.arange(n) * 1e-3
    w = 2 * math.pi * f_hz
    th = mid_pct + amp_pct * np.sin(w * t)
    v = amp_pct * w * np.cos(w * t)
    a = -amp_pct * w * w * np.sin(w * t)
    i = (a + V["gth_a1"] * v + V["gth_a0"] * (th - V["ff_limp_home_pct"])) / V["gth_b"] \
        + fc_a * np.sign(v) + ic_a
    i += np.random.default_rng(seed).normal(0.0, noise_a, n)
    return np.floor(th * 256 + 0.5).astype(int), np.floor(i * 1024 + 0.5).astype(int)


def run(cal, s, pos, cur, fresh=True, running=True, saturated=False):
    for p, c in zip(pos.tolist(), cur.tolist(), strict=True):
        adapt_step(cal.adapt, s, p, c, fresh, running, saturated)


def p_of(cal, s):
    n = cal.adapt.rls.n
    return np.array([[s.rls.p_q30[idx(n, min(i, j), max(i, j))] for j in range(n)]
                     for i in range(n)], dtype=float) / 2**30


def assert_protected(cal, s):
    """P within its clamps and positive semidefinite (2 x 2 bound), estimates within bounds."""
    r = cal.adapt.rls
    p = p_of(cal, s)
    lo, hi = r.p_min_q30 / 2**30, r.p_max_q30 / 2**30
    assert np.all(np.diag(p) >= lo - 1e-12) and np.all(np.diag(p) <= hi + 1e-12)
    for i in range(r.n):
        for j in range(r.n):
            assert p[i, j] ** 2 <= p[i, i] * p[j, j] + 2.0 ** -29
    for th, tlo, thi in zip(s.rls.theta_q24, r.theta_lo_q24, r.theta_hi_q24, strict=True):
        assert tlo <= th <= thi


def test_observer_recovers_friction_plus_preload_while_moving():
    cal = build_calibration()
    s = adapt_init(cal.adapt)
    pos, cur = synthetic(3000)
    errs = []
    for k, (p, c) in enumerate(zip(pos.tolist(), cur.tolist(), strict=True)):
        i_f = observe(cal.adapt, s, p, c) / 2**24
        t = k * 1e-3
        # away from the reversals (Q's settling time after each), If is Fc sign(v) + Ic
        phase = (t * 1.0) % 1.0
        if k > 200 and min(abs(phase - 0.25), abs(phase - 0.75)) > 0.07:
            errs.append(i_f - (FC_A * np.sign(np.cos(2 * math.pi * t)) + IC_A))
    assert max(abs(e) for e in errs) < 0.03  # A; If itself is about +-0.74 + 1.03 A


@pytest.mark.parametrize("model", ["simplified", "stribeck"])
def test_rls_converges_from_zero_knowledge_on_the_model(model):
    cal = build_calibration({"adapt_init": "zero", "adapt_model": model})
    s = adapt_init(cal.adapt)
    pos, cur = synthetic(8000, noise_a=0.01)
    run(cal, s, pos, cur)
    fc, ic, _ = estimates_q10(s)
    assert fc / 1024 == pytest.approx(FC_A, rel=0.03)
    assert ic / 1024 == pytest.approx(IC_A, rel=0.03)
    assert s.rls.updates > 4000
    assert_protected(cal, s)


def test_gate_blocks_slow_saturated_and_unsettled_samples():
    cal = build_calibration()
    s = adapt_init(cal.adapt)
    pos, cur = synthetic(400)
    run(cal, s, pos[:300], cur[:300], saturated=True)
    assert s.gate & GATE_SAT and s.rls.updates == 0
    run(cal, s, pos[300:301], cur[300:301])
    assert s.gate == GATE_HOLD  # the saturation just ended: the hold starts again
    still = np.full(500, pos[0]), np.full(500, cur[0])
    run(cal, s, *still)
    assert s.gate & GATE_SLOW and s.rls.updates == 0


def test_stale_samples_restart_the_hold():
    cal = build_calibration()
    s = adapt_init(cal.adapt)
    pos, cur = synthetic(400)
    run(cal, s, pos[:200], cur[:200])
    n0 = s.rls.updates
    assert n0 > 0
    run(cal, s, pos[200:201], cur[200:201], fresh=False)
    run(cal, s, pos[201:201 + cal.adapt.hold_ticks - 1], cur[201:201 + cal.adapt.hold_ticks - 1])
    assert s.rls.updates == n0  # no update until hold_ticks fresh samples again


I16 = st.integers(-(1 << 15), (1 << 15) - 1)


@st.composite
def non_exciting(draw):
    """A plate standing still (anywhere, including the stops) with sensor noise, or a
    constant, or the current held at a rail: nothing the estimator may learn from."""
    n = draw(st.integers(200, 1500))
    pos0 = draw(st.integers(0, 100 * 256))
    cur0 = draw(st.integers(-8 * 1024, 8 * 1024))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(["noise", "constant", "rail"]))
    if kind == "noise":  # 2 TPS counts and 20 mA of noise: well inside the dead band
        pos = pos0 + np.round(rng.normal(0.0, 2 * 6.25, n)).astype(int)
        cur = cur0 + np.round(rng.normal(0.0, 20.0, n)).astype(int)
    elif kind == "constant":
        pos, cur = np.full(n, pos0), np.full(n, cur0)
    else:
        pos = np.full(n, draw(st.sampled_from([0, 100 * 256, -(1 << 15), (1 << 15) - 1])))
        cur = np.full(n, draw(st.sampled_from([-(1 << 15), (1 << 15) - 1])))
    return np.clip(pos, -(1 << 15), (1 << 15) - 1), np.clip(cur, -(1 << 15), (1 << 15) - 1)


@functools.cache
def converged(model: str):
    """A calibration and the estimator state after 3 s of the synthetic sine (copied per use)."""
    cal = build_calibration({"adapt_model": model})  # starts at the calibration's values
    s = adapt_init(cal.adapt)
    run(cal, s, *synthetic(3000))
    return cal, s


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=non_exciting(), model=st.sampled_from(["simplified", "stribeck"]))
def test_non_exciting_data_leaves_the_estimates_and_p_alone(data, model):
    cal, s0 = converged(model)
    s = copy.deepcopy(s0)
    # The plate has stood there for a while: the observer starts settled on the stretch's first
    # sample. (Jumping to it from the converging stretch's last position with the current
    # unchanged would be a motion of the filter's states, 34 % of travel in one tick, which the
    # observer reads as a fast move against an inconsistent current.)
    s.primed = False
    before = list(s.rls.theta_q24)
    run(cal, s, *data)
    after = s.rls.theta_q24
    for i in (FC, IC):
        assert abs(after[i] - before[i]) <= 0.1 * before[i]
    assert_protected(cal, s)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pos=st.lists(I16, min_size=50, max_size=400), cur=st.lists(I16, min_size=50, max_size=400),
       fresh=st.booleans(), model=st.sampled_from(["simplified", "stribeck"]),
       memory=st.sampled_from([0.05, 3.0, 600.0]))
def test_adversarial_inputs_never_overflow_or_unbound_p(pos, cur, fresh, model, memory):
    """Random values at the ends of the widths (hostile frames that passed E2E): the width-
    checked mode raises on any overflow; P and the estimates stay inside their bounds."""
    cal = build_calibration({"adapt_model": model, "adapt_memory_s": memory,
                             "adapt_init": "zero"})
    s = adapt_init(cal.adapt)
    n = min(len(pos), len(cur))
    run(cal, s, np.array(pos[:n]), np.array(cur[:n]), fresh=fresh)
    # and then an exciting stretch with wild currents: still bounded
    p2, c2 = synthetic(800, noise_a=2.0)
    run(cal, s, p2, c2)
    assert_protected(cal, s)


def test_a_minute_at_a_constant_setpoint_tick_level():
    """60,000 ticks of a plate held still with sensor noise: no overflow, P bounded and
    symmetric (by construction), estimates within 10 % of where they started. (The ten-minute
    HIL run of the README's "Online friction estimation" does the same through the bus.)"""
    cal = build_calibration()
    s = adapt_init(cal.adapt)
    rng = np.random.default_rng(1)
    n = 60_000
    pos = 40 * 256 + np.round(rng.normal(0.0, 6.25, n)).astype(int)
    cur = 1200 + np.round(rng.normal(0.0, 10.0, n)).astype(int)
    before = list(s.rls.theta_q24)
    run(cal, s, pos, cur)
    assert s.rls.updates == 0
    assert_protected(cal, s)
    for i in (FC, IC):
        assert abs(s.rls.theta_q24[i] - before[i]) <= 0.1 * before[i]


def ramp(n: int, v_pct_s: float, start_pct: float):
    """A plate moving at constant speed one way (one regressor direction only) on the model."""
    t = np.arange(n) * 1e-3
    th = start_pct + v_pct_s * t
    i = (V["gth_a1"] * v_pct_s + V["gth_a0"] * (th - V["ff_limp_home_pct"])) / V["gth_b"] \
        + FC_A * np.sign(v_pct_s) + IC_A
    return np.floor(th * 256 + 0.5).astype(int), np.floor(i * 1024 + 0.5).astype(int)


@pytest.mark.parametrize("memory", [0.05, 3.0])
def test_one_direction_only_does_not_wind_p_up(memory):
    """Always opening above limp-home: phi = [1, 1] on every update, so only Fc + Ic is
    identifiable. Forgetting would blow P up along [1, -1] (by e^50 with a 50 ms memory); the
    clamps and the frozen forgetting keep it bounded, and the identifiable sum is right."""
    cal = build_calibration({"adapt_memory_s": memory, "adapt_init": "zero"})
    s = adapt_init(cal.adapt)
    run(cal, s, *ramp(2600, 30.0, 11.0))
    assert s.rls.updates > 2000
    assert_protected(cal, s)
    th = s.rls.theta_q24
    assert (th[FC] + th[IC]) / 2**24 == pytest.approx(FC_A + IC_A, rel=0.02)
    if memory < 1.0:
        assert s.rls.frozen  # trace(P) reached trace_max, forgetting stopped


P_Q30 = st.integers(-(1 << 30), 1 << 30)


@settings(max_examples=300, deadline=None)
@given(p_diag=st.tuples(st.integers(0, 1 << 30), st.integers(0, 1 << 30)), p01=P_Q30,
       theta=st.tuples(st.integers(-(1 << 28), 1 << 28), st.integers(-(1 << 28), 1 << 28)),
       phi=st.tuples(st.integers(-PHI_ONE_Q14, PHI_ONE_Q14), st.integers(-PHI_ONE_Q14,
                                                                          PHI_ONE_Q14)),
       y=st.integers(-(1 << 40), 1 << 40), memory=st.sampled_from([0.05, 3.0, 600.0]),
       steps=st.integers(1, 20))
def test_two_parameter_rls_path_is_the_generic_update(p_diag, p01, theta, phi, y, memory,
                                                      steps):
    """``rls_update``'s path for n == 2 gives the same integers as the generic n-parameter
    loops, from any state in the bounds (a clamped P, any theta, phi in +-1, any y)."""
    rp = build_calibration({"adapt_memory_s": memory, "adapt_init": "zero"}).adapt.rls
    assert rp.n == 2
    p00 = min(max(p_diag[0], rp.p_min_q30), rp.p_max_q30)
    p11 = min(max(p_diag[1], rp.p_min_q30), rp.p_max_q30)
    b = math.isqrt(p00 * p11)
    a = RlsState(list(theta), [p00, min(max(p01, -b), b), p11])
    g = copy.deepcopy(a)
    for _ in range(steps):
        _rls_update_2(rp, a, phi, y)
        _rls_update_n(rp, g, phi, y)
        assert (a.theta_q24, a.p_q30, a.frozen, a.updates) == \
            (g.theta_q24, g.p_q30, g.frozen, g.updates)
