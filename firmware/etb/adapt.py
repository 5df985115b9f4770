"""Online friction and preload estimation: the seed's friction observer and RLS (section 4).

**Observer** (seed eq. 6-7). In current units the plate obeys
``I = (th'' + a1 th' + a0 (th - th_lh)) / b + If`` with ``If = Ff(th') + Ic sign(th - th_lh)``
(friction plus spring preload; ``G_th = b / (s^2 + a1 s + a0)`` is the calibration's linear
model, the spring measured from limp-home as the spring feed-forward does). So
``If = Q(s) (I - G_th(s)^-1 th)``: the measured current and the measured position both go
through the same second-order low-pass ``Q`` (``firmware.common.blocks.svf``), whose states
give the filtered position's first and second derivatives; no raw derivative is ever taken.
In per-tick units (``d``, ``acc`` of the position filter, ``x`` its output)::

    If = Q I - (g2 acc + g1 d + g0 (x - th_lh)),   g2 = 1/(b T^2), g1 = a1/(b T), g0 = a0/b

**Estimator**: RLS with forgetting (``firmware.common.blocks.rls``) on the simplified model
``If = Fc sign(v) + Ic s_lh`` (seed eq. 10; ``s_lh`` = +1 above limp-home, -1 below, where the
preload's sign flips; the seed's throttle never goes below limp-home, so its regressor is 1),
or, as a calibration option, the Stribeck regressor
``If = Fc (1 - w) sign(v) + Fs w sign(v) + Ic s_lh``, ``w = exp(-(v/vs)^2)`` with the assumed
``vs`` (seed eq. 8; the seed shows it biased when ``vs`` is wrong).

**Gate** (no update without information, and only where the model holds): the ECU in RUN, a
fresh sensor sample, the filtered speed beyond the velocity dead band (the seed's cure for the
sign(v) chattering bias), the plate away from the end stops and from limp-home, the current
demand not saturated, and all of it, with the same directions, for ``hold_ticks`` ticks in a
row. The hold is the low-pass's settling time: after it, ``Q`` applied to the (then constant)
regressors is the regressors themselves, so the filtered ``If`` and the unfiltered ``phi``
match.

**Output**: the estimates through a first-order low-pass (``out_alpha_q15``) before they feed
the compensator and the spring feed-forward, so the adaptation stays far below the position
loop's bandwidth (seed section 4.4).

Formats: the observer in Q24 (position %, current A, per tick), ``If`` and the estimates A Q24
inside, A Q10 outside; regressors Q14. Widths in the comments of each product.
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I16, I32, I64, U8
from firmware.common.blocks.filters import lowpass_init, lowpass_out, lowpass_step
from firmware.common.blocks.rls import (
    PHI_ONE_Q14,
    RlsParams,
    RlsState,
    rls_init,
    rls_trace,
    rls_update,
)
from firmware.common.blocks.svf import SvfParams, SvfState, svf_reset, svf_step
from firmware.common.fixedpoint import lerp_table, mul_q, rshift_round, sat

I_F_MAX_Q24 = 16 << 24  # |If| beyond 16 A is no friction of this body: not used
SIG_MAX_Q24 = 1 << 31  # clamp of the position filter's outputs before a product (128 units)
# theta indices (both models)
FC = 0
IC = 1
FS = 2  # the Stribeck regressor's third parameter

GATE_OFF = 0  # no update this tick: reason bits of ``FrictionAdaptState.gate``
GATE_SLOW = 1  # filtered speed inside the dead band
GATE_EDGE = 2  # near an end stop or at limp-home
GATE_SAT = 4  # current demand saturated
GATE_HOLD = 8  # directions changed, or a stale sample, less than hold_ticks ago
GATE_STATE = 16  # not in RUN


@dataclass(frozen=True, slots=True)
class FrictionAdaptParams:
    """Observer, gate, RLS and output filter (built by ``firmware.etb.calibration``)."""

    enable: bool
    svf: SvfParams
    g2_q16: I32  # A per (%/tick^2), Q16
    g1_q24: I32  # A per (%/tick), Q24
    g0_q32: I32  # A per %, Q32
    lh_q8: I16  # limp-home, % Q8
    lh_band_q8: I32  # |pos - lh| below it: the preload's direction is ambiguous
    pos_lo_q8: I32  # end-stop margins
    pos_hi_q8: I32
    v_db_q24: I32  # velocity dead band on the filtered speed, %/tick Q24
    hold_ticks: I32
    stribeck: bool  # the 3-parameter Stribeck regressor
    table_dx_log2: U8  # exp(-(v/vs)^2) table over |v| in %/s Q8 (the compensator's)
    stribeck_q15: tuple[I32, ...]
    rls: RlsParams
    init_q24: tuple[I32, ...]  # initial Fc, Ic, Fs (zero, or the calibration's values)
    out_alpha_q15: I32
    fs_ratio_q12: I32  # simplified model: Fs = ratio * Fc for the compensator


@dataclass(slots=True)
class FrictionAdaptState:
    pos: SvfState
    cur: SvfState
    rls: RlsState
    fc_f: I64  # output filter states (lowpass, A Q24 signal)
    ic_f: I64
    fs_f: I64
    primed: bool = False
    good_ticks: I32 = 0
    dir_v: I32 = 0
    dir_lh: I32 = 0
    i_f_q24: I64 = 0  # the observer's last If
    gate: U8 = GATE_STATE


def adapt_init(p: FrictionAdaptParams) -> FrictionAdaptState:
    init = p.init_q24
    fs0 = init[FS] if p.stribeck else rshift_round(init[FC] * p.fs_ratio_q12, 12)
    return FrictionAdaptState(SvfState(), SvfState(), rls_init(p.rls, init[:p.rls.n]),
                              lowpass_init(init[FC]), lowpass_init(init[IC]), lowpass_init(fs0))


def observe(p: FrictionAdaptParams, s: FrictionAdaptState, pos_q8: I16, i_q10: I16) -> I64:
    """One observer step; returns ``If`` (A Q24)."""
    u_pos: I64 = pos_q8 << 16
    u_cur: I64 = i_q10 << 14
    if not s.primed:
        svf_reset(s.pos, u_pos)
        svf_reset(s.cur, u_cur)
        s.primed = True
    svf_step(p.svf, s.pos, u_pos)
    svf_step(p.svf, s.cur, u_cur)
    pf = s.pos
    # Each factor clamped to 2^31 (far beyond a plate's motion: 128 %, 128 %/tick) times an I32
    # gain: every product under 2^62.
    lin: I64 = rshift_round(sat(pf.acc_q24, -SIG_MAX_Q24, SIG_MAX_Q24) * p.g2_q16, 16) \
        + rshift_round(sat(pf.d_q24, -SIG_MAX_Q24, SIG_MAX_Q24) * p.g1_q24, 24) \
        + rshift_round(sat(pf.x_q24 - (p.lh_q8 << 16), -SIG_MAX_Q24, SIG_MAX_Q24) * p.g0_q32, 32)
    return sat(s.cur.x_q24 - lin, -I_F_MAX_Q24, I_F_MAX_Q24)


def adapt_step(p: FrictionAdaptParams, s: FrictionAdaptState, pos_q8: I16, i_q10: I16,
               fresh: bool, running: bool, saturated: bool) -> None:
    """Observer every tick with a sensor sample; gate; RLS update; output filters."""
    if not p.enable:
        return
    i_f: I64 = observe(p, s, pos_q8, i_q10)
    s.i_f_q24 = i_f
    d: I64 = s.pos.d_q24
    gate: I32 = GATE_OFF
    dv: I32 = 0
    if d > p.v_db_q24:
        dv = 1
    elif d < -p.v_db_q24:
        dv = -1
    else:
        gate |= GATE_SLOW
    off_lh: I32 = pos_q8 - p.lh_q8
    dl: I32 = 0
    if off_lh > p.lh_band_q8:
        dl = 1
    elif off_lh < -p.lh_band_q8:
        dl = -1
    if dl == 0 or pos_q8 < p.pos_lo_q8 or pos_q8 > p.pos_hi_q8:
        gate |= GATE_EDGE
    if saturated:
        gate |= GATE_SAT
    if not running:
        gate |= GATE_STATE
    if gate or not fresh or dv != s.dir_v or dl != s.dir_lh:
        s.good_ticks = 0
    elif s.good_ticks < p.hold_ticks:
        s.good_ticks += 1
    s.dir_v = dv
    s.dir_lh = dl
    if not gate and s.good_ticks < p.hold_ticks:
        gate = GATE_HOLD
    s.gate = gate
    if not gate:
        sv: I32 = dv * PHI_ONE_Q14
        if p.stribeck:
            # |d| in %/s Q8: d (%/tick Q24) * 1000 / 2^16; the table's axis is %/s Q8
            speed: I64 = rshift_round((d if d > 0 else -d) * 1000, 16)
            w: I32 = lerp_table(speed, 0, p.table_dx_log2, p.stribeck_q15) >> 1  # Q15 -> Q14
            phi: tuple[I32, ...] = (rshift_round(sv * (PHI_ONE_Q14 - w), 14),
                                    dl * PHI_ONE_Q14, rshift_round(sv * w, 14))
        else:
            phi = (sv, dl * PHI_ONE_Q14)
        rls_update(p.rls, s.rls, phi, i_f)
    th = s.rls.theta_q24
    fs: I32 = th[FS] if p.stribeck else mul_q(th[FC], p.fs_ratio_q12, 12)
    s.fc_f = lowpass_step(s.fc_f, th[FC], p.out_alpha_q15)
    s.ic_f = lowpass_step(s.ic_f, th[IC], p.out_alpha_q15)
    s.fs_f = lowpass_step(s.fs_f, fs, p.out_alpha_q15)


def estimates_q10(s: FrictionAdaptState) -> tuple[I32, I32, I32]:
    """The filtered ``(Fc, Ic, Fs)`` in A Q10, as the compensator and feed-forward take them."""
    return (rshift_round(lowpass_out(s.fc_f), 14), rshift_round(lowpass_out(s.ic_f), 14),
            rshift_round(lowpass_out(s.fs_f), 14))


def trace_p_q14(p: FrictionAdaptParams, s: FrictionAdaptState) -> I32:
    """trace(P) in Q14 (the DBC's ``AdaptTraceP``)."""
    return rshift_round(rls_trace(p.rls, s.rls), 16)
