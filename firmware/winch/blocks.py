"""The winch ECU's blocks: set-point delay line, the paper's PID, gain and dead-band correction,
dither, encoder position and plausibility (seed: proportional-valve-winch-heave-mpc, sec. II-III).

Formats: motor angle and set point in rev Q16 (I32: +-32768 rev), voltages in V Q16 inside the
controller and Q12 on the bus (``ValveVoltage``), heave in m Q11 (``HeavePosition``). The
signal chain of the paper's Fig. 3, one block each::

    heave -> delay line -> SP --(+)-> PID -> u (linear-model V) -> gain correction -> u'
                            PV --(-)                                 -> dead-band correction
    encoder -> PV                                                    -> + dither -> limits -> valve
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I16, I32, I64, U32
from firmware.common.fixedpoint import div_round, lerp_table, mul_q, rshift_round, sat, sub_sat


# ---------------------------------------------------------------------------- set point
@dataclass(frozen=True, slots=True)
class DelayParams:
    """The heave set point, delayed by ``delay_ticks`` (the paper acts on the prescribed signal
    0.2 s late; the MPC's preview is that delay). ``period_ticks``: the heave frame's cycle;
    ``rev_per_m_q16``: 1 / (pi * drum diameter)."""

    delay_ticks: I32
    period_ticks: I32
    rev_per_m_q16: I32
    length: I32  # samples kept: delay / period + 2


@dataclass(slots=True)
class DelayState:
    """A ring buffer of the last ``length`` heave samples (m Q11)."""

    ring: list[int]
    head: I32 = -1  # index of the newest sample (-1: none yet)
    count: I32 = 0  # samples held (at most ``length``)
    ticks_since: I32 = 0  # ticks since the newest sample arrived


def delay_init(p: DelayParams) -> DelayState:
    return DelayState([0] * p.length)


def delay_push(p: DelayParams, s: DelayState, heave_q11: I32) -> None:
    """A fresh heave sample arrived this tick."""
    head: I32 = s.head + 1
    if head >= p.length:
        head = 0
    s.ring[head] = heave_q11
    s.head = head
    if s.count < p.length:
        s.count += 1
    s.ticks_since = 0


def _sample(p: DelayParams, s: DelayState, back: I32) -> I32:
    """The sample ``back`` places before the newest (``back < count``)."""
    i: I32 = s.head - back
    if i < 0:
        i += p.length
    return s.ring[i]


def delay_recent(p: DelayParams, s: DelayState, back_ms: I32) -> I32:
    """The heave (m Q11) ``back_ms`` before the newest sample (a whole number of periods; the
    oldest held if the line is shorter), 0 before any. Changes nothing."""
    if s.count == 0:
        return 0
    i: I32 = back_ms // p.period_ticks
    return _sample(p, s, i if i < s.count else s.count - 1)


def delay_sp(p: DelayParams, s: DelayState) -> I32:
    """The set point (rev Q16) for this tick: the heave ``delay_ticks`` ago, linearly
    interpolated between the two samples around that time (until enough samples have
    arrived, the oldest one holds). Call once per tick, after any :func:`delay_push`."""
    sp: I32 = delay_ahead(p, s, 0)
    if s.ticks_since < p.delay_ticks + p.period_ticks:
        s.ticks_since += 1
    return sp


def delay_ahead(p: DelayParams, s: DelayState, ahead: I32) -> I32:
    """The set point (rev Q16) ``ahead`` ticks from this one, as far as the delay line knows it:
    within the delay it is a heave sample already received (the MPC's preview, the paper's
    reason for the delay); beyond it, the newest sample held. Changes nothing."""
    if s.count == 0:
        return 0
    back: I32 = p.delay_ticks - s.ticks_since - ahead  # ticks before the newest sample
    if back <= 0:
        h: I32 = _sample(p, s, 0)
    else:
        i: I32 = back // p.period_ticks  # whole periods back from the newest sample
        frac: I32 = back - i * p.period_ticks
        if i + 1 >= s.count:
            h = _sample(p, s, s.count - 1)
        else:
            h1: I32 = _sample(p, s, i)
            h0: I32 = _sample(p, s, i + 1)
            h = h1 + div_round((h0 - h1) * frac, p.period_ticks)
    return mul_q(h, p.rev_per_m_q16, 11)


# ---------------------------------------------------------------------------- PID, eq. (2)
@dataclass(frozen=True, slots=True)
class WinchPidParams:
    """The paper's PID (eq. 2) in V Q16 per rev Q16:

    ``up = Kp e``, ``ui(k) = ui(k-1) + Kp T/Ti (e(k) + e(k-1))/2``,
    ``ud = -Kp Td/T (PV(k) - PV(k-1))``. ``ki_half_q32`` is ``Kp T / Ti / 2`` (V/rev, Q32;
    0 disables the integral), ``kd_q16`` is ``Kp Td / T``; ``u_max_q16`` bounds the output and
    the integral (anti-windup, with conditional integration)."""

    kp_q16: I32
    ki_half_q32: I32
    kd_q16: I32
    u_max_q16: I32


@dataclass(slots=True)
class WinchPidState:
    ui_q24: I32 = 0  # V Q24, within +-u_max
    e_prev_q16: I32 = 0
    pv_prev_q16: I32 = 0


def winch_pid_reset(s: WinchPidState, e_q16: I32, pv_q16: I32) -> None:
    """Bumpless start: empty integral, the previous error and PV as they are now (no
    derivative or trapezoid kick on the first tick)."""
    s.ui_q24 = 0
    s.e_prev_q16 = e_q16
    s.pv_prev_q16 = pv_q16


def winch_pid_step(p: WinchPidParams, s: WinchPidState, sp_q16: I32, pv_q16: I32,
                   sat_dir: int) -> I32:
    """One step of eq. (2); returns u (V Q16) within ``+-u_max``. Anti-windup: the integral
    does not move further in the direction ``sat_dir`` (+1/-1) in which the output saturated
    on the previous tick, and it stays within the output bound."""
    e: I32 = sub_sat(sp_q16, pv_q16)
    lim: I32 = p.u_max_q16
    inc: I64 = mul_q(p.ki_half_q32, e + s.e_prev_q16, 24, 64)  # (e(k) + e(k-1)) fits I33
    if not ((sat_dir > 0 and inc > 0) or (sat_dir < 0 and inc < 0)):
        s.ui_q24 = sat(s.ui_q24 + inc, -(lim << 8), lim << 8)
    up: I64 = mul_q(p.kp_q16, e, 16)
    ud: I64 = -mul_q(p.kd_q16, sub_sat(pv_q16, s.pv_prev_q16), 16)
    s.e_prev_q16 = e
    s.pv_prev_q16 = pv_q16
    return sat(up + rshift_round(s.ui_q24, 8) + ud, -lim, lim)


# ---------------------------------------------------------------------------- linearization
@dataclass(frozen=True, slots=True)
class GainCorrParams:
    """Nonlinear-gain correction: the inverse of the measured speed/voltage curve (paper Fig. 2,
    points A-D) as a table of corrected voltages (V Q12) on an equally spaced axis of
    linear-model voltages ``x0_q12 + i * 2**dx_log2``; ``enable`` 0 passes u through."""

    enable: bool
    x0_q12: I32
    dx_log2: I32
    table_q12: tuple[I32, ...]


def gain_correct(p: GainCorrParams, u_q16: I32) -> I32:
    """u' (V Q16) whose measured speed is the linear model's speed for ``u``."""
    if not p.enable:
        return u_q16
    return lerp_table(rshift_round(u_q16, 4), p.x0_q12, p.dx_log2, p.table_q12) << 4


@dataclass(frozen=True, slots=True)
class DeadBandParams:
    """Dead-band correction (valve volts, Q16): ``u' > 0`` starts at the band's upper edge
    ``hi``, ``u' < 0`` at its lower edge ``lo``; within ``+-blend`` of zero the voltage moves
    linearly from the neutral ``mid`` to the edges, so zero demand is the neutral and there is
    no jump (slope ``(half width + blend) / blend``, Q8). ``enable`` 0: ``mid + u'``."""

    enable: bool
    lo_q16: I32
    hi_q16: I32
    mid_q16: I32
    blend_q16: I32
    blend_slope_q8: I32


def deadband_correct(p: DeadBandParams, u_q16: I32) -> I32:
    """Valve voltage (V Q16) for the corrected linear-model voltage ``u'``."""
    if not p.enable:
        return p.mid_q16 + u_q16
    if u_q16 > p.blend_q16:
        return p.hi_q16 + u_q16
    if u_q16 < -p.blend_q16:
        return p.lo_q16 + u_q16
    return p.mid_q16 + mul_q(u_q16, p.blend_slope_q8, 8)


# ---------------------------------------------------------------------------- dither
@dataclass(frozen=True, slots=True)
class DitherParams:
    """Sinusoidal dither from a 32-bit phase accumulator and a 256-entry sine table (Q15):
    ``inc_u32 = f / 1 kHz * 2**32`` per tick, amplitude in V Q16; ``enable`` 0: none."""

    enable: bool
    inc_u32: U32
    amp_q16: I32
    sine_q15: tuple[I16, ...]


@dataclass(slots=True)
class DitherState:
    phase_u32: U32 = 0


def dither_step(p: DitherParams, s: DitherState) -> I32:
    """This tick's dither voltage (V Q16); the phase advances every tick it is called."""
    if not p.enable:
        return 0
    v: I32 = mul_q(p.amp_q16, p.sine_q15[s.phase_u32 >> 24], 15)
    s.phase_u32 = (s.phase_u32 + p.inc_u32) & 0xFFFFFFFF
    return v


# ---------------------------------------------------------------------------- encoder
@dataclass(frozen=True, slots=True)
class EncoderParams:
    """Counts to rev Q16 (``rev_per_count_q32`` = 2**32 / counts per rev) and the plausibility
    limit: a change of more than ``max_step_counts`` between two consecutive samples is a
    jump no motor makes (a miscount, a glitch)."""

    rev_per_count_q32: I32
    max_step_counts: I32


@dataclass(slots=True)
class EncoderState:
    last_count: I32 = 0
    have_last: bool = False


def encoder_rev_q16(p: EncoderParams, count: I32) -> I32:
    return sat(mul_q(count, p.rev_per_count_q32, 16, 64), -(1 << 31), (1 << 31) - 1)


def encoder_plausible(p: EncoderParams, s: EncoderState, count: I32, fresh: bool) -> bool:
    """False when a fresh sample jumped by more than the limit since the last fresh one."""
    if not fresh:
        return True
    ok = not s.have_last or -p.max_step_counts <= count - s.last_count <= p.max_step_counts
    s.last_count = count
    s.have_last = True
    return ok
