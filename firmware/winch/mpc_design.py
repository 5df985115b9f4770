"""The winch MPC's QP, built offline from the prediction model (issue 11, item 2): condensing,
step size, momentum, Q formats and the overflow check, in floating point like a code
generator; the tick runs ``firmware.common.blocks.fgm`` on what this builds.

The model is the calibration's (``model_gain_rps_per_v`` K, ``model_tau_s`` tau; ``hil identify
winch`` measures them), discretized at the MPC's step T with a zero-order hold, states position
p (rev) and speed w (rps), input the linear-model voltage u (V)::

    w+ = a w + K (1 - a) u                          a = exp(-T / tau)
    p+ = p + tau (1 - a) w + K (T - tau (1 - a)) u

Cost over the prediction horizon Np and the control horizon Nc (u held after Nc), the paper's
``sum x'Qx + sum u'Pu + sum du'R du``::

    J = sum_{i=1..Np} q (p_i - r_i)^2 + sum_{j=0..Nc-1} (rho u_j^2 + lam (u_j - u_{j-1})^2)

with ``u_{-1}`` the move applied last. It is invariant to a common shift of p and r, so the
position enters only as the errors ``e_i = r_i - p_0``: the parameter vector is ``theta = (w_0,
u_{-1}, e_1 .. e_Np)``, all Q16, and its range is bounded by the speed, the voltage and the
reference's distance from the position (``ThetaRange``), not by where the drum is.

Condensed: ``J = 0.5 z'Hz + z'F theta + const`` over ``z = (u_0 .. u_{Nc-1})``; the box is
``|u_j| <= u_max`` (the rate bound is each solve's: ``fgm.rate_box``).

Not yet in the firmware's 10 ms task: this is the QP and its solver; the application, the
heave prediction and ``winch_controller=mpc`` are the next steps of issue 11.

Offline code: floats and numpy allowed, never called from the tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware.common.blocks.fgm import BETA_FRAC, FgmParams

THETA_FRAC = 16  # theta in Q16 (rev, rps, V)
Z_FRAC = 20  # moves in Q20 V inside the solver (8 more bits than the PID's Q12 output, so
# that the round-off the momentum amplifies stays below the valve's resolution)
M_FRAC = 30  # I - H/L in Q30: its entries are below 1
WORD_BITS = 31  # what an I32 coefficient may use, sign apart
ACC_BITS = 63  # the I64 accumulators


class MpcDesignError(ValueError):
    """A calibration whose QP cannot be built or would overflow the word lengths (one line)."""


@dataclass(frozen=True)
class MpcSpec:
    """What the QP is built from (the calibration's values)."""

    gain_rps_per_v: float
    tau_s: float
    step_s: float = 0.010
    np_steps: int = 50
    nc_steps: int = 10
    # defaults for a design by hand; the firmware's come from its calibration
    # (firmware.winch.calibration.mpc_spec, where each weight's source is written)
    q_per_rev2: float = 1.0
    rho_per_v2: float = 1e-2
    lam_per_v2: float = 1e-2
    u_max_v: float = 4.0
    iters: int = 20


@dataclass(frozen=True)
class ThetaRange:
    """The largest magnitude of each part of theta the solver must take without overflow."""

    w_rps: float = 20.0  # the encoder's plausibility limit
    u_v: float = 4.0
    e_rev: float = 8.0


@dataclass(frozen=True)
class MpcQp:
    """The condensed QP in floats (for the check against a float solver) and its fixed-point
    parameters."""

    h: np.ndarray
    f: np.ndarray
    lipschitz: float
    mu: float
    beta: float
    fgm: FgmParams
    roundoff_lsb: float  # the bound on the fixed-point iterate's distance from the float one


def prediction(spec: MpcSpec) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi_w, Gamma)``: the predicted positions ``p_1..p_Np`` (from ``p_0 = 0``) are
    ``Phi_w w_0 + Gamma u`` with ``u`` the Np held moves."""
    T, tau, k = spec.step_s, spec.tau_s, spec.gain_rps_per_v
    a = math.exp(-T / tau)
    A = np.array([[1.0, tau * (1 - a)], [0.0, a]])
    B = np.array([k * (T - tau * (1 - a)), k * (1 - a)])
    n = spec.np_steps
    phi_w = np.zeros(n)
    gamma = np.zeros((n, n))
    x_w = np.array([0.0, 1.0])
    powers = [np.eye(2)]
    for _ in range(n):
        powers.append(A @ powers[-1])
    for i in range(1, n + 1):
        phi_w[i - 1] = (powers[i] @ x_w)[0]
        for j in range(i):
            gamma[i - 1, j] = (powers[i - 1 - j] @ B)[0]
    return phi_w, gamma


def condense(spec: MpcSpec) -> tuple[np.ndarray, np.ndarray]:
    """``(H, F)`` of ``J = 0.5 z'Hz + z'F theta + const``."""
    if not 1 <= spec.nc_steps <= spec.np_steps:
        raise MpcDesignError(f"the control horizon ({spec.nc_steps}) must be 1 .. the "
                             f"prediction horizon ({spec.np_steps})")
    phi_w, gamma = prediction(spec)
    n, nc = spec.np_steps, spec.nc_steps
    hold = np.zeros((n, nc))  # u_full = hold z: the last move held after Nc
    for i in range(n):
        hold[i, min(i, nc - 1)] = 1.0
    ge = gamma @ hold
    d = np.eye(nc) - np.eye(nc, k=-1)  # du_j = u_j - u_{j-1}
    e1 = np.zeros(nc)
    e1[0] = 1.0
    q, rho, lam = spec.q_per_rev2, spec.rho_per_v2, spec.lam_per_v2
    h = 2.0 * (q * ge.T @ ge + rho * np.eye(nc) + lam * d.T @ d)
    f = np.zeros((nc, 2 + n))
    f[:, 0] = 2.0 * q * ge.T @ phi_w  # w_0
    f[:, 1] = -2.0 * lam * d.T @ e1  # u_{-1}
    f[:, 2:] = -2.0 * q * ge.T  # e_i = r_i - p_0
    return h, f


def _frac_for(max_abs: float, what: str) -> int:
    """The most fractional bits with which ``max_abs`` still fits ``WORD_BITS - 1`` bits."""
    if max_abs == 0:
        return 30
    frac = WORD_BITS - 1 - math.ceil(math.log2(max_abs))
    if frac < 0:
        raise MpcDesignError(f"the MPC's {what} ({max_abs:.3g}) does not fit a 32-bit word")
    return min(frac, 40)


def design(spec: MpcSpec, theta: ThetaRange | None = None) -> MpcQp:
    """The QP and its fixed-point solver parameters; MpcDesignError if a word would overflow."""
    if not (spec.tau_s > 0 and spec.gain_rps_per_v > 0 and spec.step_s > 0):
        raise MpcDesignError("the MPC's model needs a gain, a time constant and a step > 0")
    if spec.iters < 1 or spec.u_max_v <= 0:
        raise MpcDesignError("the MPC needs at least one iteration and a voltage bound > 0")
    h, f = condense(spec)
    eig = np.linalg.eigvalsh(h)
    lip, mu = float(eig[-1]), float(eig[0])
    if not mu > 0:
        raise MpcDesignError("the MPC's Hessian is not positive definite: give rho or lam > 0")
    kappa = lip / mu
    beta = (math.sqrt(kappa) - 1) / (math.sqrt(kappa) + 1)
    n = spec.nc_steps
    m = np.eye(n) - h / lip
    g = -f / lip
    g_frac = _frac_for(float(np.max(np.abs(g))), "gradient matrix F / L")
    m_q = tuple(int(round(x * 2**M_FRAC)) for x in m.ravel())  # row-major
    g_q = tuple(int(round(x * 2**g_frac)) for x in g.ravel())
    u_max_q = int(round(spec.u_max_v * 2**Z_FRAC))
    if u_max_q >= 2**(WORD_BITS - 2):
        raise MpcDesignError(f"the MPC's voltage bound {spec.u_max_v:g} V does not fit "
                             f"Q{Z_FRAC} in 32 bits with the momentum's room")
    fgm = FgmParams(
        n=n, n_theta=f.shape[1], iters=spec.iters, m_q=m_q, g_q=g_q, m_frac=M_FRAC,
        g_shift=g_frac + THETA_FRAC - Z_FRAC, beta_q15=int(round(beta * 2**BETA_FRAC)),
        lo_q=(-u_max_q,) * n, hi_q=(u_max_q,) * n)
    check_words(fgm, theta or ThetaRange(u_v=spec.u_max_v))
    return MpcQp(h, f, lip, mu, beta, fgm, roundoff_bound_lsb(m, beta, spec.iters))


def roundoff_bound_lsb(m: np.ndarray, beta: float, iters: int) -> float:
    """How far (LSB, infinity norm) the fixed-point iterate can be from the float one after
    ``iters`` iterations from the same start: each iteration adds at most 1/2 LSB in ``M y +
    c`` (and the 1/2 LSB of ``c``'s own rounding, the same every time) and 1/2 LSB in ``beta
    (z+ - z)``; the error then propagates through the linear part of the iteration, ``(e_z,
    e_z_prev) -> ((1 + beta) M e_z - beta M e_z_prev, e_z)`` (the clipping is nonexpansive
    per component, so it only shrinks it). The bound sums the propagated worst cases."""
    n = m.shape[0]
    t = np.block([[(1 + beta) * m, -beta * m], [np.eye(n), np.zeros((n, n))]])
    per_iter = 0.5 + 0.5 + 0.5 * (1 + beta)  # M y rounding, c rounding, momentum rounding
    total, power = 0.0, np.eye(2 * n)
    for _ in range(iters):
        total += per_iter * float(np.max(np.sum(np.abs(power[:n]), axis=1)))
        power = t @ power
    return total


def check_words(p: FgmParams, theta: ThetaRange) -> None:
    """Every intermediate of ``fgm_solve`` fits its word for every theta in range and every
    iterate in the box (the bounds the module docstring of ``fgm`` states); else
    MpcDesignError."""
    th_max = [theta.w_rps, theta.u_v] + [theta.e_rev] * (p.n_theta - 2)
    th_q = [math.ceil(x * 2**THETA_FRAC) for x in th_max]
    if max(th_q) >= 2**WORD_BITS:
        raise MpcDesignError("the MPC's parameter range does not fit Q16 in 32 bits")
    span = max(h - lo for lo, h in zip(p.lo_q, p.hi_q, strict=True))
    z_max = max(max(abs(x) for x in p.lo_q), max(abs(x) for x in p.hi_q))
    y_max = z_max + (p.beta_q15 * span >> BETA_FRAC) + 1
    for j in range(p.n):
        g_row = p.g_q[j * p.n_theta:(j + 1) * p.n_theta]
        acc_c = sum(abs(gq) * t for gq, t in zip(g_row, th_q, strict=True))
        c_max = (acc_c >> p.g_shift) + 1
        acc_m = sum(abs(mq) for mq in p.m_q[j * p.n:(j + 1) * p.n]) * y_max
        t_max = (acc_m >> p.m_frac) + 1 + c_max
        for value, bits, what in ((acc_c, ACC_BITS, "G theta accumulator"),
                                  (acc_m, ACC_BITS, "M y accumulator"),
                                  (t_max, WORD_BITS, "gradient step"),
                                  (y_max, WORD_BITS, "momentum iterate")):
            if value >= 2**bits:
                raise MpcDesignError(f"the MPC's {what} (row {j}) would overflow "
                                     f"{bits + 1} bits: {value:.3g}")


# ------------------------------------------------------------------ the float reference
# The QP in float64, for checking the fixed-point solver (tests, and ``hil``'s cost-gap metric
# on a run's recorded solves): one copy of the float iteration and the cost, numpy only.

REF_ITERS = 20_000  # the reference's iteration cap (it stops once converged: ~500 here)
REF_TOL = 1e-13  # ... converged: a projected gradient step moves no move more than this (V)


def qp_cost(qp: MpcQp, z: np.ndarray, theta: np.ndarray) -> float:
    """The condensed cost without its theta-only constant, ``0.5 z'Hz + z'F theta``."""
    return float(0.5 * z @ qp.h @ z + z @ qp.f @ theta)


def theta_cost_matrix(spec: MpcSpec) -> np.ndarray:
    """``C`` with ``theta' C theta`` the cost's part that depends on theta alone (the cost of
    the moves ``z = 0``): ``q |Phi_w w_0 - e|^2 + lam u_{-1}^2``. With it the condensed cost
    is the horizon's ``J`` of the module docstring, a sum of squares (>= 0)."""
    phi_w, _ = prediction(spec)
    n = spec.np_steps
    a = np.zeros((n, 2 + n))
    a[:, 0] = phi_w
    a[:, 2:] = -np.eye(n)
    c = spec.q_per_rev2 * a.T @ a
    c[1, 1] += spec.lam_per_v2
    return c


def fgm_float(qp: MpcQp, theta: np.ndarray, lo: np.ndarray, hi: np.ndarray, z0: np.ndarray,
              iters: int, tol: float = 0.0) -> tuple[np.ndarray, int]:
    """``fgm.fgm_solve``'s iteration in floats (the same ``M``, ``c``, ``beta``, clipping and
    momentum, no rounding) from ``z0``: ``(z, iterations run)``. With ``tol > 0`` it stops
    early once ``z`` is optimal to ``tol``: the projected gradient step from ``z``,
    ``clip(M z + c) - z``, moves no component by more than ``tol`` (``tol = 0``: exactly
    ``iters``)."""
    m = np.eye(qp.h.shape[0]) - qp.h / qp.lipschitz
    c = -(qp.f @ theta) / qp.lipschitz
    z = np.asarray(z0, dtype=np.float64).copy()
    y = z.copy()
    for it in range(1, iters + 1):
        z_new = np.clip(m @ y + c, lo, hi)
        y = z_new + qp.beta * (z_new - z)
        z = z_new
        if tol > 0 and float(np.max(np.abs(np.clip(m @ z + c, lo, hi) - z))) <= tol:
            return z, it
    return z, iters


def solve_float(qp: MpcQp, theta: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The box-constrained QP ``min 0.5 z'Hz + z'F theta, lo <= z <= hi`` solved to float64
    precision: the fast gradient iteration from the box's centre until it is optimal
    (``REF_TOL``; its rate is ``1 - 1/sqrt(kappa)`` an iteration: about 500 iterations
    for kappa 377), at most ``REF_ITERS``. ``tests/winch/test_mpc_solver.py`` checks it
    against OSQP."""
    z, _ = fgm_float(qp, theta, lo, hi, 0.5 * (lo + hi), REF_ITERS, REF_TOL)
    return z
