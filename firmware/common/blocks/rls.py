"""Recursive least squares with forgetting, in fixed point, with covariance protection.

Model ``y = phi' theta + e`` with ``n`` parameters (2 or 3 for the throttle's friction, 7 for
the winch's heave modes). One update::

    P phi, den = lambda + phi' P phi, K = P phi / den
    theta += K (y - phi' theta)                 then clamped to [theta_lo, theta_hi]
    P = (P - K (P phi)') / lambda               forgetting frozen while trace(P) > trace_max
    P_ii clamped to [p_min, p_max], |P_ij| <= sqrt(P_ii P_jj)

or, in the Kalman form (``walk_q30 > 0``, with ``lambda = 1``: a random walk of ``theta``),
``walk`` added to each ``P_ii`` before its clamp instead of the forgetting.

Formats: ``theta`` and ``y`` Q24 (of the estimate's unit, A for the throttle), ``phi`` Q14
(so +-1 is exact), ``P`` Q30 (dimensionless: ``theta`` and ``y`` share a unit), ``lambda``
and ``K`` Q30.

Covariance protection, the fixed-point RLS practice (REFERENCE section 6):

* **Symmetric by construction**: only the upper triangle is stored (``p_q30[idx(i, j)]``,
  ``i <= j``), so rounding cannot make ``P`` unsymmetric.
* **Bounded**: the diagonal stays in ``[p_min, p_max]`` and every off-diagonal element within
  ``sqrt(P_ii P_jj)`` (a 2 x 2 positive semidefinite bound), so ``P`` neither winds up on data
  that does not excite every direction nor collapses to a gain of zero.
* **No windup from forgetting**: forgetting is what lets ``P`` grow on non-exciting data, so it
  is frozen while ``trace(P) > trace_max``; and the caller's excitation gate keeps updates out
  of stretches that carry no information (bounded ``P`` alone still lets estimates drift).

Widths: ``|P_ij| <= p_max <= 2^30`` and ``|phi| <= 2^14``, so ``P phi`` (n <= 3 terms, shifted
by 14) is under 2^32 and ``P phi << 30`` under 2^62; ``K <= 2^31`` (``|K_i| <= |P phi_i| / den``
with ``den >= lambda``); ``e`` is clamped to ``+-E_MAX_Q24`` (16 units) so ``K e < 2^59``. For
``n`` up to 7 the same holds when ``p_max <= 2^28`` (the winch's 0.25): ``P phi <= n p_max``
stays under 2^31, and the P update's ``K_i (P phi)_j <= (n p_max)^2 2^60 / lambda`` under 2^62
(``firmware/winch/calibration.py``, ``PREDICT_P_MAX``).
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I32, I64, U8
from firmware.common.fixedpoint import div_round, isqrt, rshift_round, sat

PHI_ONE_Q14 = 1 << 14
P_FRAC = 30
E_MAX_Q24 = 16 << 24  # largest prediction error used in one update (16 A for the throttle)


@dataclass(frozen=True, slots=True)
class RlsParams:
    n: U8
    lambda_q30: I32  # forgetting factor per update
    inv_lambda_q30: I64  # 1 / lambda (just above 2^30)
    p0_q30: I32  # initial diagonal of P
    p_min_q30: I32
    p_max_q30: I32
    trace_max_q30: I64  # forgetting frozen above this
    theta_lo_q24: tuple[I32, ...]
    theta_hi_q24: tuple[I32, ...]
    # the Kalman form: a random walk of theta, this variance (relative to the measurement
    # noise's) added to P's diagonal after each update (with lambda = 1: P stays bounded where
    # forgetting lets it grow on regressors that are collinear over the memory); 0: none
    walk_q30: I32 = 0


@dataclass(slots=True)
class RlsState:
    theta_q24: list[I32]
    p_q30: list[I32]  # upper triangle, row by row: P00, P01, .., P0n-1, P11, ...
    updates: I32 = 0  # updates done (saturating)
    frozen: bool = False  # the last update had forgetting frozen (trace above trace_max)


def idx(n: int, i: int, j: int) -> int:
    """Index of ``P_ij`` (``i <= j``) in the stored upper triangle."""
    return i * n - (i * (i - 1) >> 1) + (j - i)


def rls_init(p: RlsParams, theta0_q24: tuple[I32, ...]) -> RlsState:
    n = p.n
    tri = [0] * ((n * (n + 1)) >> 1)
    for i in range(n):
        tri[idx(n, i, i)] = p.p0_q30
    return RlsState([sat(t, lo, hi) for t, lo, hi in
                     zip(theta0_q24, p.theta_lo_q24, p.theta_hi_q24, strict=True)], tri)


def rls_trace(p: RlsParams, s: RlsState) -> I64:
    tr: I64 = 0
    for i in range(p.n):
        tr += s.p_q30[idx(p.n, i, i)]
    return tr


def rls_predict(s: RlsState, phi_q14: tuple[I32, ...]) -> I64:
    """``phi' theta`` in Q24."""
    acc: I64 = 0
    for f, t in zip(phi_q14, s.theta_q24, strict=True):
        acc += f * t
    return rshift_round(acc, 14)


def rls_update(p: RlsParams, s: RlsState, phi_q14: tuple[I32, ...], y_q24: I64) -> None:
    """One update (see the module docstring); ``n == 2`` without a walk takes the same
    integers by a path written out for two parameters."""
    if p.n == 2 and p.walk_q30 == 0:
        _rls_update_2(p, s, phi_q14, y_q24)
    else:
        _rls_update_n(p, s, phi_q14, y_q24)


def _rls_update_n(p: RlsParams, s: RlsState, phi_q14: tuple[I32, ...], y_q24: I64) -> None:
    """:func:`rls_update` for any ``n``."""
    n = p.n
    pm = s.p_q30
    pphi: list[I64] = [0] * n  # P phi, Q30
    for i in range(n):
        acc: I64 = 0
        for j in range(n):
            acc += pm[idx(n, i, j) if i <= j else idx(n, j, i)] * phi_q14[j]
        pphi[i] = rshift_round(acc, 14)
    quad: I64 = 0  # phi' P phi, Q30
    for i in range(n):
        quad += pphi[i] * phi_q14[i]
    den: I64 = p.lambda_q30 + rshift_round(quad, 14)
    k: list[I64] = [div_round(pphi[i] << P_FRAC, den) for i in range(n)]  # Q30
    e: I64 = sat(y_q24 - rls_predict(s, phi_q14), -E_MAX_Q24, E_MAX_Q24)
    th = s.theta_q24
    for i in range(n):
        th[i] = sat(th[i] + rshift_round(k[i] * e, P_FRAC), p.theta_lo_q24[i], p.theta_hi_q24[i])
    s.frozen = rls_trace(p, s) > p.trace_max_q30
    for i in range(n):
        for j in range(i, n):
            x: I64 = pm[idx(n, i, j)] - rshift_round(k[i] * pphi[j], P_FRAC)
            if not s.frozen:
                x = rshift_round(x * p.inv_lambda_q30, P_FRAC)
            pm[idx(n, i, j)] = x if i != j else sat(x + p.walk_q30, p.p_min_q30, p.p_max_q30)
    for i in range(n):  # off-diagonals within sqrt(P_ii P_jj), after the diagonal's clamp
        for j in range(i + 1, n):
            b: I64 = isqrt(pm[idx(n, i, i)] * pm[idx(n, j, j)])
            pm[idx(n, i, j)] = sat(pm[idx(n, i, j)], -b, b)
    if s.updates < 0x7FFFFFFF:
        s.updates += 1


def _rls_update_2(p: RlsParams, s: RlsState, phi_q14: tuple[I32, ...], y_q24: I64) -> None:
    """:func:`rls_update` for ``n == 2`` (the throttle's simplified friction model), the same
    integers without the index arithmetic and the loops: ``P`` is ``[P00, P01, P11]``."""
    pm = s.p_q30
    f0: I32 = phi_q14[0]
    f1: I32 = phi_q14[1]
    p00: I32 = pm[0]
    p01: I32 = pm[1]
    p11: I32 = pm[2]
    g0: I64 = rshift_round(p00 * f0 + p01 * f1, 14)  # P phi, Q30
    g1: I64 = rshift_round(p01 * f0 + p11 * f1, 14)
    den: I64 = p.lambda_q30 + rshift_round(g0 * f0 + g1 * f1, 14)
    k0: I64 = div_round(g0 << P_FRAC, den)  # Q30
    k1: I64 = div_round(g1 << P_FRAC, den)
    th = s.theta_q24
    e: I64 = sat(y_q24 - rshift_round(f0 * th[0] + f1 * th[1], 14), -E_MAX_Q24, E_MAX_Q24)
    lo, hi = p.theta_lo_q24, p.theta_hi_q24
    th[0] = sat(th[0] + rshift_round(k0 * e, P_FRAC), lo[0], hi[0])
    th[1] = sat(th[1] + rshift_round(k1 * e, P_FRAC), lo[1], hi[1])
    frozen = p00 + p11 > p.trace_max_q30
    s.frozen = frozen
    x00: I64 = p00 - rshift_round(k0 * g0, P_FRAC)
    x01: I64 = p01 - rshift_round(k0 * g1, P_FRAC)
    x11: I64 = p11 - rshift_round(k1 * g1, P_FRAC)
    if not frozen:
        x00 = rshift_round(x00 * p.inv_lambda_q30, P_FRAC)
        x01 = rshift_round(x01 * p.inv_lambda_q30, P_FRAC)
        x11 = rshift_round(x11 * p.inv_lambda_q30, P_FRAC)
    x00 = sat(x00, p.p_min_q30, p.p_max_q30)
    x11 = sat(x11, p.p_min_q30, p.p_max_q30)
    b: I64 = isqrt(x00 * x11)  # the off-diagonal within sqrt(P00 P11), after the clamp
    pm[0] = x00
    pm[1] = sat(x01, -b, b)
    pm[2] = x11
    if s.updates < 0x7FFFFFFF:
        s.updates += 1
