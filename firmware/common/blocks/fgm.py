"""Box-constrained QP by a fixed number of fast-gradient iterations, in fixed point: the online
part of an embedded linear MPC (issue 11, item 2; REFERENCE section 9).

The QP is ``min 0.5 z'Hz + z'F theta  s.t.  lo <= z <= hi``: ``z`` the control moves, ``theta``
the parameter vector (state, previous move, reference preview). Condensing, the step size and
the Q formats are offline (``firmware/winch/mpc_design.py``, like a code generator); what runs
in the tick is, per solve (Nesterov's constant-step scheme for a strongly convex QP, as in
Jerez, Goulart, Richter, Constantinides, Kerrigan, Morari, IEEE TAC 2014)::

    c = G theta                                  G = -F / L, once per solve
    y = z = warm start (the previous solution shifted by one move)
    repeat ITERS times:
        z+ = clip(M y + c, lo, hi)                M = I - H / L
        y  = z+ + beta (z+ - z);  z = z+          beta = (sqrt(kappa) - 1) / (sqrt(kappa) + 1)

with ``L`` and ``mu`` the largest and smallest eigenvalues of ``H`` and ``kappa = L / mu``.

Word lengths (the bounds are checked offline, ``mpc_design.check_words``, for every ``theta``
in its declared range; a calibration that would break one is refused when it is built):

* ``z``, ``y``, ``c`` and the bounds: I32 in the moves' Q format (``z_frac``: Q20 V for the
  winch); ``y`` lies within ``[lo - beta (hi - lo), hi + beta (hi - lo)]``;
* ``M``: I32 in Q(``m_frac``) (|M_ij| <= ||M||_2 < 1); ``M y`` is accumulated exactly in I64
  (the design checks the sum of a row's ``n`` products against 2^63) and rounded once, half
  up;
* ``G``: I32 in Q(``g_frac``) per parameter; ``G theta`` accumulated exactly in I64 and
  rounded once;
* ``beta``: Q15; ``beta (z+ - z)`` in I64, rounded.

Round-off: each iteration rounds ``M y + c`` and ``beta (z+ - z)`` to 1/2 LSB; the clipping is
exact. The fast gradient method's error recursion is stable under such bounded errors (it only
costs accuracy, never stability: Jerez et al., section IV); ``mpc_design.roundoff_bound_lsb``
sums the propagated worst case, and ``tests/winch/test_mpc_solver.py`` checks the solver
against it and against a float QP solver.

Integer-only: this module runs inside the ECU tick.
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I32, I64
from firmware.common.fixedpoint import rshift_round, sat

BETA_FRAC = 15


@dataclass(frozen=True, slots=True)
class FgmParams:
    """One QP's offline data (``mpc_design`` builds it): sizes, iterations, matrices.

    ``m_q``: ``n`` x ``n``, row-major, Q(``m_frac``); ``g_q``: ``n`` x ``n_theta``, row-major,
    Q(``g_frac``) against ``theta`` in Q(``theta_frac``), giving ``c`` in Q(``z_frac``);
    ``lo_q``/``hi_q``: the box per move, Q(``z_frac``).
    """

    n: I32
    n_theta: I32
    iters: I32
    m_q: tuple[I32, ...]
    g_q: tuple[I32, ...]
    m_frac: I32
    g_shift: I32  # g_frac + theta_frac - z_frac: the shift from G theta to Q(z_frac)
    beta_q15: I32
    lo_q: tuple[I32, ...]
    hi_q: tuple[I32, ...]


@dataclass(slots=True)
class FgmState:
    """The last solution (the next solve's warm start) and the iterations run in total."""

    z_q: list[int]
    solves: I32 = 0


def fgm_state(p: FgmParams) -> FgmState:
    return FgmState([0] * p.n)


def rate_box(p: FgmParams, u_prev_q: I32, du_max_q: I32) -> tuple[list[int], list[int]]:
    """The box of one solve: the static bounds, and a rate bound ``|u_j - u_{j-1}| <= du_max``
    as the widest box it allows, ``|u_j - u_{-1}| <= (j + 1) du_max`` (exact for the first
    move, the one applied; the later moves' rates are held only by the cost's rate weight)."""
    lo: list[int] = [0] * p.n
    hi: list[int] = [0] * p.n
    j: I32 = 0
    while j < p.n:
        reach: I64 = (j + 1) * du_max_q
        lo[j] = sat(u_prev_q - reach, p.lo_q[j], p.hi_q[j])
        hi[j] = sat(u_prev_q + reach, p.lo_q[j], p.hi_q[j])
        j += 1
    return lo, hi


def fgm_warm_start(p: FgmParams, s: FgmState, lo: list[int], hi: list[int]) -> None:
    """Shift the last solution by one move (the last move repeated), as the receding horizon
    does, and clip it to this solve's box."""
    z = s.z_q
    n: I32 = p.n
    i: I32 = 0
    while i < n - 1:
        z[i] = sat(z[i + 1], lo[i], hi[i])
        i += 1
    z[n - 1] = sat(z[n - 1], lo[n - 1], hi[n - 1])


def fgm_solve(p: FgmParams, s: FgmState, theta_q: list[int], lo: list[int],
              hi: list[int]) -> list[int]:
    """``ITERS`` fast-gradient iterations from the warm start in ``s`` inside the box ``lo ..
    hi`` (within the static one); the solution is kept in ``s`` and returned
    (Q(``z_frac``))."""
    n: I32 = p.n
    nt: I32 = p.n_theta
    g = p.g_q
    c: list[int] = [0] * n
    j: I32 = 0
    while j < n:
        base: I32 = j * nt
        acc: I64 = 0
        m: I32 = 0
        while m < nt:
            acc += g[base + m] * theta_q[m]
            m += 1
        c[j] = rshift_round(acc, p.g_shift)
        j += 1
    mq = p.m_q
    z = s.z_q
    y = list(z)
    it: I32 = 0
    while it < p.iters:
        z_new: list[int] = [0] * n
        j = 0
        while j < n:
            base = j * n
            acc = 0
            k: I32 = 0
            while k < n:
                acc += mq[base + k] * y[k]
                k += 1
            t: I64 = rshift_round(acc, p.m_frac) + c[j]
            z_new[j] = sat(t, lo[j], hi[j])
            j += 1
        j = 0
        while j < n:
            d: I64 = z_new[j] - z[j]
            y[j] = z_new[j] + rshift_round(p.beta_q15 * d, BETA_FRAC)
            j += 1
        z = z_new
        it += 1
    s.z_q = z
    s.solves += 1
    return z
