"""The winch MPC's QP and its fixed-point fast-gradient solver (issue 11, items 2 and 4): the
solver against the same algorithm in floats (round-off only) and against OSQP (the QP's
optimum), the float reference the run's cost-gap metric uses (``mpc_design.solve_float``)
against OSQP, the word-length check, and the refusals.

What is not here yet: the MPC in the 10 ms task (``winch_controller=mpc``), the heave
prediction, the tracking results.
"""

from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import osqp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import sparse

from firmware.common.blocks.fgm import fgm_solve, fgm_state, fgm_warm_start, rate_box
from firmware.winch.calibration import mpc_spec, resolve
from firmware.winch.mpc_design import (
    THETA_FRAC,
    Z_FRAC,
    MpcDesignError,
    MpcSpec,
    ThetaRange,
    condense,
    design,
    fgm_float,
    prediction,
    qp_cost,
    solve_float,
    theta_cost_matrix,
)

# the shipped calibration's QP on hil identify winch's model
SPEC = mpc_spec(resolve({"model_gain_rps_per_v": 1.86, "model_tau_s": 0.056}))
SPEC_LONG = dataclasses.replace(SPEC, iters=3000)
QP = design(SPEC)
RANGE = ThetaRange()


def random_theta(rng: random.Random, scale: float = 1.0) -> np.ndarray:
    """A state and reference in range: a speed, the last move, and a reference preview that
    moves smoothly from an error ``e0`` (a heave-like ramp and sine over the horizon)."""
    n = SPEC.np_steps
    e0 = rng.uniform(-1, 1) * 0.5 * scale
    slope = rng.uniform(-1, 1) * 0.02 * scale
    amp, ph = rng.uniform(0, 0.3) * scale, rng.uniform(0, 2 * math.pi)
    i = np.arange(1, n + 1)
    e = e0 + slope * i + amp * np.sin(ph + 0.05 * i)
    return np.concatenate([[rng.uniform(-1, 1) * 3 * scale, rng.uniform(-1, 1) * 2 * scale], e])


def to_q(theta: np.ndarray) -> list[int]:
    return [int(round(x * 2**THETA_FRAC)) for x in theta]


def osqp_solve(theta: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    n = QP.h.shape[0]
    prob = osqp.OSQP()
    prob.setup(sparse.triu(sparse.csc_matrix(QP.h), format="csc"), QP.f @ theta,
               sparse.eye(n, format="csc"), lo, hi, verbose=False, eps_abs=1e-10,
               eps_rel=1e-10, max_iter=200_000, polishing=True)
    res = prob.solve(raise_error=True)
    assert res.info.status == "solved", res.info.status
    return np.asarray(res.x)


def cost(z: np.ndarray, theta: np.ndarray) -> float:
    return qp_cost(QP, z, theta)


def fixed_solve(theta: np.ndarray, z0_q: list[int], du_max_v: float, iters: int | None = None
                ) -> tuple[list[int], list[int], list[int]]:
    p = QP.fgm if iters is None else _with_iters(iters)
    s = fgm_state(p)
    s.z_q = list(z0_q)
    u_prev_q = int(round(theta[1] * 2**Z_FRAC))
    lo, hi = rate_box(p, u_prev_q, int(round(du_max_v * 2**Z_FRAC)))
    fgm_warm_start(p, s, lo, hi)
    return fgm_solve(p, s, to_q(theta), lo, hi), lo, hi


def _with_iters(iters: int):  # type: ignore[no-untyped-def]
    from dataclasses import replace

    return replace(QP.fgm, iters=iters)


# ------------------------------------------------------------------------------ the QP
def test_the_condensed_cost_is_the_simulated_one() -> None:
    """``0.5 z'Hz + z'F theta + const`` equals the cost of simulating the model with the moves
    held after Nc (the constant found from z = 0)."""
    rng = random.Random(1)
    phi_w, gamma = prediction(SPEC)
    for _ in range(20):
        th = random_theta(rng)
        z = np.array([rng.uniform(-2, 2) for _ in range(SPEC.nc_steps)])

        def sim(z: np.ndarray, th: np.ndarray = th) -> float:
            u = np.array([z[min(i, SPEC.nc_steps - 1)] for i in range(SPEC.np_steps)])
            p = phi_w * th[0] + gamma @ u
            du = np.diff(np.concatenate([[th[1]], z]))
            return float(SPEC.q_per_rev2 * np.sum((p - th[2:]) ** 2)
                         + SPEC.rho_per_v2 * np.sum(z**2) + SPEC.lam_per_v2 * np.sum(du**2))

        const = sim(np.zeros_like(z))
        assert th @ theta_cost_matrix(SPEC) @ th == pytest.approx(const, rel=1e-12)
        assert cost(z, th) + const == pytest.approx(sim(z), rel=1e-9, abs=1e-12)


def test_the_model_is_the_zero_order_hold_lag() -> None:
    """A held unit move: the speed approaches K with the time constant, the position is its
    integral (the model the QP predicts with, against the continuous solution)."""
    phi_w, gamma = prediction(SPEC)
    n = SPEC.np_steps
    t = SPEC.step_s * np.arange(1, n + 1)
    k, tau = SPEC.gain_rps_per_v, SPEC.tau_s
    p_exact = k * (t - tau * (1 - np.exp(-t / tau)))
    assert np.allclose(gamma @ np.ones(n), p_exact, rtol=1e-12, atol=1e-12)
    assert np.allclose(phi_w, tau * (1 - np.exp(-t / tau)), rtol=1e-12)


# ------------------------------------------------------------------------------ the solver
def test_fixed_point_solver_is_the_float_iteration_within_round_off() -> None:
    """1,000 random states and references in range, warm starts and rate bounds included: the
    fixed-point solution is the float iteration's within the round-off bound the word lengths
    give (``mpc_design.roundoff_bound_lsb``), itself far below the valve's Q12 output."""
    rng = random.Random(2)
    lsb = 2.0**-Z_FRAC
    tol = lsb * QP.roundoff_lsb
    assert QP.roundoff_lsb < 4 * 2.0 ** (Z_FRAC - 12)  # a few LSB of the Q12 output
    worst = 0.0
    for _ in range(1000):
        th = random_theta(rng)
        z0 = [int(round(rng.uniform(-2, 2) * 2**Z_FRAC)) for _ in range(SPEC.nc_steps)]
        z_q, lo, hi = fixed_solve(th, z0, du_max_v=0.5)
        z0_f = np.clip(np.array(z0[1:] + z0[-1:], dtype=float) * lsb,
                       np.array(lo) * lsb, np.array(hi) * lsb)
        z_f, _ = fgm_float(QP, th, np.array(lo) * lsb, np.array(hi) * lsb, z0_f, QP.fgm.iters)
        worst = max(worst, float(np.max(np.abs(np.array(z_q) * lsb - z_f))))
    print(f"fixed vs float iteration: worst {worst / lsb:.1f} LSB (bound {tol / lsb:.0f})")
    assert worst <= tol


def test_enough_iterations_reach_the_osqp_optimum() -> None:
    """The fixed-point solver run long enough (3,000 iterations) reaches the QP's optimum
    (OSQP, polished) within the round-off bound of that many iterations, and the cost gap is a
    small fraction of the cost: round-off costs accuracy, not convergence (Jerez et al.)."""
    rng = random.Random(3)
    lsb = 2.0**-Z_FRAC
    long_run = design(SPEC_LONG)
    for _ in range(100):
        th = random_theta(rng)
        z_q, lo, hi = fixed_solve(th, [0] * SPEC.nc_steps, du_max_v=10.0, iters=3000)
        z = np.array(z_q) * lsb
        z_star = osqp_solve(th, np.array(lo) * lsb, np.array(hi) * lsb)
        assert abs(z[0] - z_star[0]) <= long_run.roundoff_lsb * lsb, (z[0], z_star[0])
        gap = cost(z, th) - cost(z_star, th)
        assert -1e-9 <= gap <= 1e-6 * max(1.0, abs(cost(z_star, th)))


def test_the_float_reference_is_the_osqp_optimum() -> None:
    """``mpc_design.solve_float`` (numpy only: the reference of ``metrics.json``'s
    ``mpc_cost_gap_*``) reaches OSQP's optimum, rate box included, to OSQP's own precision."""
    rng = random.Random(4)
    for _ in range(50):
        th = random_theta(rng)
        lo, hi = np.full(SPEC.nc_steps, -SPEC.u_max_v), np.full(SPEC.nc_steps, SPEC.u_max_v)
        du = rng.uniform(0.05, 1.0)
        lo[0], hi[0] = max(lo[0], th[1] - du), min(hi[0], th[1] + du)
        z, z_star = solve_float(QP, th, lo, hi), osqp_solve(th, lo, hi)
        assert np.max(np.abs(z - z_star)) < 1e-6
        assert cost(z, th) <= cost(z_star, th) + 1e-12


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=2 + SPEC.np_steps, max_size=2 + SPEC.np_steps),
       st.lists(st.integers(-(2**31) + 1, 2**31 - 1), min_size=SPEC.nc_steps,
                max_size=SPEC.nc_steps))
def test_no_overflow_anywhere_in_the_declared_range(xs: list[float], z0: list[int]) -> None:
    """theta anywhere in its declared range (each part up to its limit) and any warm start:
    the solver's words hold (the width-checked mode of the suite raises on any that does not)
    and the result lies in the box."""
    lim = [RANGE.w_rps, RANGE.u_v] + [RANGE.e_rev] * SPEC.np_steps
    th = np.array([x * m for x, m in zip(xs, lim, strict=True)])
    z_q, lo, hi = fixed_solve(th, z0, du_max_v=1.0)
    assert all(a <= z <= b for a, z, b in zip(lo, z_q, hi, strict=True))


# ------------------------------------------------------------------------------ refusals
@pytest.mark.parametrize("spec,match", [
    (MpcSpec(1.8, 0.04, nc_steps=60), "control horizon"),
    (MpcSpec(1.8, 0.04, q_per_rev2=0, rho_per_v2=0, lam_per_v2=0), "positive definite"),
    (MpcSpec(1.8, 0.0), "time constant"),
    (MpcSpec(1.8, 0.04, u_max_v=1e4), "does not fit"),
])
def test_a_qp_that_cannot_be_built_is_refused_with_one_line(spec: MpcSpec, match: str) -> None:
    with pytest.raises(MpcDesignError, match=match) as e:
        design(spec)
    assert "\n" not in str(e.value)


def test_a_parameter_range_the_words_cannot_take_is_refused() -> None:
    with pytest.raises(MpcDesignError, match="overflow|does not fit"):
        design(SPEC, ThetaRange(e_rev=30000.0))


def test_condense_refuses_a_control_horizon_of_zero() -> None:
    with pytest.raises(MpcDesignError, match="control horizon"):
        condense(MpcSpec(1.8, 0.04, nc_steps=0))
