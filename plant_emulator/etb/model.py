"""Electronic throttle body plant: DC motor + H-bridge, return spring, Stribeck friction, stops.

State (SI floats): plate angle ``th`` (rad, 0 = closed), speed ``w`` (rad/s), motor current
``i`` (A). Equations, integrated in ``substeps`` fixed substeps of h = tick/substeps per tick
with the bridge duty held over the tick:

Electrical (exact for w held over a substep)::

    L di/dt = V - R i - Kb w
    i(t+h) = i_inf + (i - i_inf) e^(-hR/L),  i_inf = (V - Kb w)/R
    mean current over the substep: i_inf + (i - i_inf) (1 - e^(-hR/L)) / (hR/L)

    V = duty * Vbat                (bridge enabled, duty clamped to [-1, 1])
    V = -sign(i) (Vbat + 2 Vd)     (bridge disabled, i != 0: freewheel diodes return the
                                    current to the battery; once i reaches 0 it stays 0; the
                                    diodes would only conduct again for |Kb w| > Vbat + 2 Vd =
                                    14.9 V, i.e. w > 39 rad/s, faster than the plate ever runs)

Mechanical::

    J w' = Km i - B w - tau_spring(th) - tau_fric
    tau_spring = k (th - th_lh) + T_pre sign(th - th_lh)       (restoring, towards limp-home)
    tau_fric   = [Tc + (Ts - Tc) exp(-(w/vs)^2)] sign(w)       (sliding, Stribeck)
    |tau_fric| <= Ts at rest (stiction);  |T_pre term| <= T_pre at th = th_lh (notch)

Stiction and the preload notch are set-valued and are integrated the semi-implicit way
(REFERENCE section 5) instead of with an explicit sign(): per substep

    w* = w + h (Km i - B w - tau_spring_smooth) / J
    if |w*| <= h F / J: w = 0 (the set-valued force can stop it within the substep)
    else:               w = w* - sign(w*) h F / J

with F = Tf(|w|) (Stribeck magnitude at the old speed, = Ts at rest) plus T_pre when the plate
sits exactly at limp-home. A plate that would cross limp-home within a substep is caught at
limp-home (keeping its speed), so the notch then acts on it like a dry-friction step of T_pre and
it can never chatter across limp-home. Position is updated semi-implicitly (th += h w_new); the
hard stops at 0 and 100 % are inelastic (th clamped, speed into the stop zeroed).

Wear: ``friction_scale`` multiplies Tc and Ts, ``preload_scale`` T_pre (both 1.0 unless a fault
sets them; the bench's ``friction-scale``, ``friction-drift`` and ``preload-scale``). They are
read once per ``step_substeps`` call, so a scale that changes every tick costs four
multiplications per tick, and ``SubstepConstants`` stays the nominal plant; a scale of 1.0 is
exact in floating point, so an unworn run is bit for bit what it was before wear existed.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from plant_emulator.etb.params import DEFAULT_ETB, EtbParams
from plant_emulator.quantize import round_half_up

_NOISE_BLOCK = 4096


class SubstepConstants(NamedTuple):
    """What one substep of ``EtbPlant.step_substeps`` needs, computed once from the params
    (the nominal plant: the friction and preload fields are scaled per call, see the module
    docstring)."""

    h: float  # substep, s
    decay: float  # e^(-h R/L): current transient decay over a substep
    mean_factor: float  # (1 - e^(-hR/L)) / (hR/L): mean of the transient over a substep
    inv_r: float  # 1/R, 1/ohm
    kb: float  # back-EMF constant, V s/rad
    km: float  # torque constant, N m/A
    h_over_j: float  # h/J, s/(kg m^2)
    viscous: float  # B, N m s/rad
    spring_k: float  # N m/rad
    preload: float  # N m
    th_limp_home: float  # rad
    th_max: float  # rad (hard stop)
    coulomb: float  # Tc, N m
    static_minus_coulomb: float  # Ts - Tc, N m
    inv_stribeck_vel: float  # 1/vs, s/rad
    static: float  # Ts, N m
    v_bat: float  # V
    v_freewheel: float  # Vbat + 2 Vd: clamp of the open bridge, V
_INT16_MIN = -32768
_INT16_MAX = 32767


def spring_torque(params: EtbParams, pos_rad: float) -> float:
    """Restoring spring torque k (th - th_lh) + T_pre sign(th - th_lh), N m (0 at limp-home)."""
    d = pos_rad - params.limp_home_rad
    if d > 0.0:
        return params.spring_k * d + params.spring_preload
    if d < 0.0:
        return params.spring_k * d - params.spring_preload
    return 0.0


def holding_current(params: EtbParams, pos_pct: float) -> float:
    """Current whose torque balances the spring at ``pos_pct`` (friction-free), A.

    i_hold = tau_spring(th) / Km; at rest the plate is held by any current within Ts/Km of it.
    """
    return spring_torque(params, pos_pct / 100.0 * params.travel_rad) / params.km


def tps_counts_to_pct(raw: int | float, sensor: int, params: EtbParams = DEFAULT_ETB) -> float:
    """Position (% of travel) from TPS counts through the nominal sensor line (for plots)."""
    volts = raw * params.adc_vref / params.adc_max
    if sensor == 1:
        v0, v100 = params.tps1_v_closed, params.tps1_v_open
    elif sensor == 2:
        v0, v100 = params.tps2_v_closed, params.tps2_v_open
    else:
        raise ValueError(f"sensor must be 1 or 2, not {sensor!r}")
    return (volts - v0) / (v100 - v0) * 100.0


class EtbPlant:
    """Throttle-body plant stepped once per 1 ms bench tick (see module docstring)."""

    def __init__(
        self, params: EtbParams = DEFAULT_ETB, seed: int = 0, pos0_pct: float | None = None
    ) -> None:
        """Start at rest at ``pos0_pct`` (default: limp-home) with zero current."""
        self.params = params
        pct = params.limp_home_pct if pos0_pct is None else float(pos0_pct)
        self.pos_rad: float = pct / 100.0 * params.travel_rad
        self.vel_rad_s: float = 0.0
        self.i_a: float = 0.0
        self.tick: int = 0
        self.n_substeps_done: int = 0
        self.tps2_offset_pct: float = 0.0
        self.friction_scale: float = 1.0  # Tc and Ts times this (wear faults)
        self.preload_scale: float = 1.0  # T_pre times this
        self._rng = np.random.default_rng(seed)
        self._noise: list[float] = []
        self._noise_idx = 0
        self._consts = self._precompute(params)

    # ----------------------------------------------------------------- constants
    @staticmethod
    def _precompute(p: EtbParams) -> SubstepConstants:
        """Per-substep constants (floats only, so the inner loop touches no numpy scalar)."""
        h = p.substep_s
        x = h * p.resistance / p.inductance
        e = math.exp(-x)
        return SubstepConstants(
            h=h,
            decay=e,
            mean_factor=(1.0 - e) / x,
            inv_r=1.0 / p.resistance,
            kb=p.kb,
            km=p.km,
            h_over_j=h / p.inertia,
            viscous=p.viscous,
            spring_k=p.spring_k,
            preload=p.spring_preload,
            th_limp_home=p.limp_home_rad,
            th_max=p.travel_rad,
            coulomb=p.coulomb,
            static_minus_coulomb=p.static - p.coulomb,
            inv_stribeck_vel=1.0 / p.stribeck_vel,
            static=p.static,
            v_bat=p.v_bat,
            v_freewheel=p.v_bat + 2.0 * p.v_diode,
        )

    # ----------------------------------------------------------------- stepping
    def step_tick(self, duty: float, enable: bool) -> None:
        """Advance one bench tick (``params.substeps`` substeps) holding ``duty``/``enable``."""
        self.step_substeps(duty, enable, self.params.substeps)
        self.tick += 1

    def step_substeps(self, duty: float, enable: bool, n: int) -> None:
        """Advance ``n`` substeps of h holding duty (the physics; ``step_tick`` calls this).

        ``bound.time_optimal_step`` calls it with n = 1 to place a switch inside a tick.
        """
        c = self._consts
        fs, ps = self.friction_scale, self.preload_scale
        # locals: the loop below runs 10 000 times per simulated second
        h, e, g, inv_r, kb, km = c.h, c.decay, c.mean_factor, c.inv_r, c.kb, c.km
        hj, b, k, tpre, th_lh, th_max = (c.h_over_j, c.viscous, c.spring_k, c.preload * ps,
                                         c.th_limp_home, c.th_max)
        tc, dts, inv_vs, ts, vbat, vfree = (c.coulomb * fs, c.static_minus_coulomb * fs,
                                            c.inv_stribeck_vel, c.static * fs, c.v_bat,
                                            c.v_freewheel)
        exp = math.exp
        th = self.pos_rad
        w = self.vel_rad_s
        i = self.i_a
        duty = float(duty)
        v_drive = (1.0 if duty > 1.0 else -1.0 if duty < -1.0 else duty) * vbat
        for _ in range(n):
            # ---- electrical: exact exponential step with w held
            if enable:
                i_inf = (v_drive - kb * w) * inv_r
                tr = i - i_inf
                i_mean = i_inf + tr * g
                i = i_inf + tr * e
            elif i != 0.0:
                i_inf = ((-vfree if i > 0.0 else vfree) - kb * w) * inv_r
                tr = i - i_inf
                i_new = i_inf + tr * e
                if (i_new > 0.0) == (i > 0.0) and i_new != 0.0:
                    i_mean = i_inf + tr * g
                    i = i_new
                else:  # reaches zero inside the substep: linear estimate of the mean
                    i_mean = 0.5 * i * (i / (i - i_new))
                    i = 0.0
            else:
                i_mean = 0.0
            # ---- mechanical: smooth torques, then the set-valued ones semi-implicitly
            d = th - th_lh
            if d > 0.0:
                tau = km * i_mean - k * d - tpre
                notch = 0.0
            elif d < 0.0:
                tau = km * i_mean - k * d + tpre
                notch = 0.0
            else:
                tau = km * i_mean
                notch = tpre
            if w == 0.0:
                cap = ts + notch
                if -cap <= tau <= cap:
                    continue  # stuck: stays at rest, position unchanged
                w = (tau - cap) * hj if tau > 0.0 else (tau + cap) * hj
            else:
                x = w * inv_vs
                x2 = x * x
                fric = (tc + dts * exp(-x2) if x2 < 40.0 else tc) + notch
                ws = w + (tau - b * w) * hj
                fh = fric * hj
                if -fh <= ws <= fh:
                    w = 0.0
                    continue
                w = ws - fh if ws > 0.0 else ws + fh
            # ---- position, limp-home catch, inelastic hard stops
            th_new = th + h * w
            if (d > 0.0 and th_new < th_lh) or (d < 0.0 and th_new > th_lh):
                th_new = th_lh
            if th_new >= th_max:
                th_new = th_max
                if w > 0.0:
                    w = 0.0
            elif th_new <= 0.0:
                th_new = 0.0
                if w < 0.0:
                    w = 0.0
            th = th_new
        self.pos_rad = th
        self.vel_rad_s = w
        self.i_a = i
        self.n_substeps_done += n

    # ----------------------------------------------------------------- state views
    @property
    def time_s(self) -> float:
        """Simulated time since start, s."""
        return self.n_substeps_done * self.params.substep_s

    @property
    def pos_pct(self) -> float:
        """Plate position, % of travel."""
        return self.pos_rad / self.params.travel_rad * 100.0

    @property
    def vel_pct_s(self) -> float:
        """Plate speed, % of travel per second."""
        return self.vel_rad_s / self.params.travel_rad * 100.0

    @property
    def coulomb_now(self) -> float:
        """Tc as it acts now (wear included), N m."""
        return self.params.coulomb * self.friction_scale

    @property
    def static_now(self) -> float:
        """Ts as it acts now (wear included), N m."""
        return self.params.static * self.friction_scale

    @property
    def preload_now(self) -> float:
        """T_pre as it acts now (wear included), N m."""
        return self.params.spring_preload * self.preload_scale

    @property
    def stuck(self) -> bool:
        """True while the plate is at rest (held by stiction, the limp-home notch or a stop)."""
        return self.vel_rad_s == 0.0

    # ----------------------------------------------------------------- sensors
    def _gauss(self) -> float:
        """Next standard-normal sample from the pre-generated block (refilled 4096 at a time)."""
        if self._noise_idx >= len(self._noise):
            self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            self._noise_idx = 0
        z = self._noise[self._noise_idx]
        self._noise_idx += 1
        return z

    def _tps_counts(self, pct: float, v0: float, v100: float) -> int:
        """ADC counts of a pot at ``pct``: (v0 + (v100 - v0) pct/100)/Vref * 4095 + noise."""
        p = self.params
        x = (v0 + (v100 - v0) * pct / 100.0) / p.adc_vref * p.adc_max
        x += p.tps_noise_counts * self._gauss()
        raw = round_half_up(x)
        return 0 if raw < 0 else p.adc_max if raw > p.adc_max else raw

    def sample_sensors(self) -> tuple[int, int, int]:
        """(tps1_raw, tps2_raw, i_motor_q10_raw) at the current instant.

        TPS counts round half up and clamp to 0..4095; TPS2 reports pos + ``tps2_offset_pct``.
        Current: round_half_up((i + N(0, sigma)) * 2^10), clamped to int16.
        """
        p = self.params
        pct = self.pos_pct
        tps1 = self._tps_counts(pct, p.tps1_v_closed, p.tps1_v_open)
        tps2 = self._tps_counts(pct + self.tps2_offset_pct, p.tps2_v_closed, p.tps2_v_open)
        i_meas = self.i_a + p.current_noise_a * self._gauss()
        q = round_half_up(i_meas * (1 << p.current_q_bits))
        q = _INT16_MIN if q < _INT16_MIN else _INT16_MAX if q > _INT16_MAX else q
        return tps1, tps2, q

    def vbat_q8_raw(self) -> int:
        """Battery voltage in Q8 volts: round_half_up(Vbat * 256)."""
        return round_half_up(self.params.v_bat * 256.0)
