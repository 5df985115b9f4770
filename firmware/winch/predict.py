"""Heave prediction in the winch ECU (issue 11 item 3): the MPC's reference beyond the set-point
delay, after Kuchler et al. as the winch paper uses it (seed section III: "the FFT provides the
dominant wave modes while a state estimator is applied to determine the amplitude and phase of
each mode").

Model: the heave as a mean plus ``M`` sinusoids, ``h(t) = b + sum_k a_k cos(phi_k(t)) + c_k
sin(phi_k(t))``, ``phi_k`` advancing at mode ``k``'s frequency. Three parts, all in the 100 ms
task (:func:`predict_update`), integer-only:

1. **Samples.** The newest heave (m Q11) each 100 ms; ``decim`` of them averaged (a box filter
   against aliasing) make one sample of the spectral window (``N`` samples, ``fft_spacing_ms``
   apart: 64 x 0.8 s = 51.2 s by default, a resolution of 0.02 Hz, enough to separate sea
   modes 0.045 Hz apart, like the test case's 0.08 and 0.125 Hz).
2. **Modes** (``firmware.common.blocks.fft``): once ``min_fill`` samples are held, the window
   (oldest first, its mean removed, zeros before the first sample) is transformed one stage
   per activation; the ``M`` strongest peaks of the power spectrum, refined to 1/256 bin,
   above ``k_min`` (no mode slower than the sea's) become the modes' phase increments
   (``inc`` per ms). Each peak goes to the mode whose frequency is nearest, within
   ``match_q8`` (a mode keeps its slot while its estimate sharpens as the window fills); a
   peak matched to no mode takes a free slot (its estimates cleared), and a mode left without
   a peak is dropped. A mode keeps its phase accumulator when its frequency changes, so its
   amplitude and phase estimates stay valid at the switch. Then the next transform starts.
3. **Amplitudes and phases**: one Kalman filter (the RLS block, ``firmware.common.blocks.rls``,
   in its random-walk form: no forgetting, ``predict_walk`` added to ``P``'s diagonal) of
   ``theta = (b, a_1, c_1, .., a_M, c_M)`` on the regressor ``(1, cos phi_1, sin phi_1, ..)``,
   all modes jointly (modes a few hundredths of a hertz apart are far from
   orthogonal over a memory of seconds: estimated one by one they lag; measured, 8 cm against
   0.2 mm on the test case). The cosines and sines (Q14) come from the sine table by linear
   interpolation (1/256 turn steps alone would cost 1.2 % of the amplitude). A mode without a
   peak has a zero regressor and its estimates are cleared. ``b`` starts at the window's mean.

After the update, the model's course ``m(t)`` at ``anchor - 100 ms + k * TABLE_STEP_MS`` (the
anchor being this sample's time) fills ``table_q24``. :func:`predict_heave` continues the
NEWEST measured sample ``h_n`` (at ``t_n``, up to 100 ms newer than the anchor) with its
measured slope ``v`` over the last 100 ms and the model's curvature::

    h(t) = h_n + v (t - t_n) + (m(t) - m(t_n) - m' (t - t_n)),   m' = (m(t_n) - m(t_n - 100)) / 100

so the model's errors in level and slope, its largest, never reach the prediction, and with a
perfect model it is exact. (Measured on the test case, 300 ms ahead: the model alone 6.3 cm
RMS, anchored at the sample 4.7, with the measured slope 0.5 fed directly and 0.63 in a HIL
run; a linear extrapolation 1.4.) It reads the table by linear interpolation for any time in
the next ``buffer_ms`` (the prediction buffer), holding its end beyond. Until the first
transform has run the state is not ``ready``: the caller then uses
:func:`extrapolate_heave`, the same without the curvature.

Formats: heave m Q11 (the bus's), amplitudes Q24 m (the RLS block's ``theta``; ``+-16 m``),
phases in 31-bit turns (one turn = 2^31, so that the per-mode lists hold I32 items),
frequencies as phase increments per ms in the same unit (0.2 Hz: 429,497).
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I32, I64
from firmware.common.blocks.fft import (
    FftParams,
    FftState,
    fft_load,
    fft_peaks,
    fft_stage,
    fft_state,
)
from firmware.common.blocks.rls import RlsParams, RlsState, rls_init, rls_predict, rls_update
from firmware.common.fixedpoint import div_round, rshift_round, sat

TABLE_STEP_MS = 50  # the prediction table's spacing (linear interpolation between: 0.05 %
# of a 0.2 Hz wave's amplitude)
TABLE_BACK_MS = 100  # the table starts this long before the anchor (the model's slope there)
SLOPE_MS = 100  # the measured slope is the newest sample's change over this (the delay line
# holds it: calibration)
TASK_MS = 100  # the task that runs the update
PHASE_BITS = 31
PHASE_MASK = (1 << PHASE_BITS) - 1
QUARTER_TURN = 1 << (PHASE_BITS - 2)
Q11_TO_Q24 = 13
ONE_Q14 = 1 << 14


@dataclass(frozen=True, slots=True)
class PredictParams:
    enable: I32
    modes: I32  # M
    decim: I32  # 100 ms samples per window sample
    min_fill: I32  # window samples before the first transform
    fft: FftParams
    peak_floor_log2: I32  # peaks weaker than 2^-this of the strongest's power are no mode
    k_min: I32  # the lowest bin a mode may have
    match_q8: I32  # a peak this close (bins Q8) to a mode's frequency is that mode's
    bin_den: I64  # N * decim * 100 ms: a peak at bin b (Q8) is (b << 23) / bin_den per ms
    rls: RlsParams  # n = 1 + 2 * modes
    table_len: I32  # (buffer_ms + TABLE_BACK_MS) / TABLE_STEP_MS + 1 points
    sine_q15: tuple[I32, ...]  # 256 entries, one turn (the dither's table)


@dataclass(slots=True)
class PredictState:
    window: list[int]  # window samples, m Q11, a ring: the oldest at ``head`` once full
    head: I32
    count: I32  # samples held (at most N)
    dec_sum: I32  # the 100 ms samples summed towards the next window sample
    dec_n: I32
    fft: FftState
    busy: I32  # a transform is in progress
    inc: list[I32]  # per mode: phase increment per ms (0: no mode)
    bin_q8: list[int]  # per mode: its spectral peak (bins Q8; 0: no mode)
    phase: list[I32]  # per mode: the phase at the anchor (31-bit turns)
    rls: RlsState  # theta = (b, a_1, c_1, ..), Q24 m
    table_q24: list[int]  # the model's course (Q24 m) from TABLE_BACK_MS before the anchor
    age_ms: I32  # ms since the anchor
    ready: I32  # a transform has run and the table holds a prediction
    transforms: I32  # transforms completed (saturating)


def predict_state(p: PredictParams) -> PredictState:
    n: I32 = 1 << p.fft.log2n
    m = p.modes
    return PredictState(window=[0] * n, head=0, count=0, dec_sum=0, dec_n=0, fft=fft_state(p.fft),
                        busy=0, inc=[0] * m, bin_q8=[0] * m, phase=[0] * m,
                        rls=rls_init(p.rls, (0,) * p.rls.n), table_q24=[0] * p.table_len,
                        age_ms=0, ready=0, transforms=0)


def sin_q15(table: tuple[I32, ...], phase: I32) -> I32:
    """``sin`` of a 31-bit phase (one turn = 2^31), the 256-entry table interpolated
    linearly."""
    i: I32 = phase >> (PHASE_BITS - 8)
    frac: I32 = (phase >> (PHASE_BITS - 24)) & 0xFFFF
    y0: I32 = table[i]
    return y0 + rshift_round((table[(i + 1) & 0xFF] - y0) * frac, 16)


def _regressor(p: PredictParams, phase: I32) -> tuple[I32, I32]:
    """``(cos, sin)`` Q14 of a phase."""
    c: I32 = rshift_round(sin_q15(p.sine_q15, (phase + QUARTER_TURN) & PHASE_MASK), 1)
    s: I32 = rshift_round(sin_q15(p.sine_q15, phase), 1)
    return c, s


def _push_sample(p: PredictParams, s: PredictState, heave_q11: I32) -> None:
    s.dec_sum += heave_q11
    s.dec_n += 1
    if s.dec_n < p.decim:
        return
    n: I32 = 1 << p.fft.log2n
    s.window[s.head] = div_round(s.dec_sum, p.decim)
    s.head = s.head + 1 if s.head + 1 < n else 0
    if s.count < n:
        s.count += 1
    s.dec_sum = 0
    s.dec_n = 0


def _start_transform(p: PredictParams, s: PredictState) -> None:
    """The window, oldest first and mean-removed, zeros where no sample is held yet."""
    n: I32 = 1 << p.fft.log2n
    first: I32 = s.head - s.count  # the oldest held sample's index
    if first < 0:
        first += n
    total: I64 = 0
    k: I32 = 0
    while k < s.count:
        i: I32 = first + k
        total += s.window[i - n if i >= n else i]
        k += 1
    mean: I32 = div_round(total, s.count)
    x: list[int] = [0] * n
    k = 0
    while k < s.count:
        i = first + k
        x[n - s.count + k] = s.window[i - n if i >= n else i] - mean
        k += 1
    if not s.ready:
        s.rls.theta_q24[0] = mean << Q11_TO_Q24
    fft_load(p.fft, s.fft, x)
    s.busy = 1


def _set_mode(p: PredictParams, s: PredictState, k: I32, bin_q8: I32, fresh: bool) -> None:
    s.bin_q8[k] = bin_q8
    s.inc[k] = div_round(bin_q8 << (PHASE_BITS - 8), p.bin_den)
    if fresh:  # a new mode, or none: no estimates carried over from another
        s.rls.theta_q24[1 + 2 * k] = 0
        s.rls.theta_q24[2 + 2 * k] = 0


def _finish_transform(p: PredictParams, s: PredictState) -> None:
    """The peaks become the modes' frequencies: each to the nearest mode within ``match_q8``,
    the rest to free slots; a mode without a peak is dropped."""
    peaks: list[int] = fft_peaks(p.fft, s.fft, p.modes, p.peak_floor_log2, p.k_min)
    taken: list[int] = [0] * p.modes  # the mode has its peak from this transform
    free: list[int] = []  # peaks no mode matched
    for b in peaks:
        best: I32 = -1
        best_d: I32 = p.match_q8 + 1
        k: I32 = 0
        while k < p.modes:
            d: I32 = b - s.bin_q8[k] if b >= s.bin_q8[k] else s.bin_q8[k] - b
            if s.bin_q8[k] != 0 and not taken[k] and d < best_d:
                best, best_d = k, d
            k += 1
        if best < 0:
            free.append(b)
        else:
            taken[best] = 1
            _set_mode(p, s, best, b, False)
    k = 0
    while k < p.modes:
        if not taken[k]:
            if free:
                _set_mode(p, s, k, free.pop(0), True)
            else:
                _set_mode(p, s, k, 0, True)
        k += 1
    s.busy = 0
    s.ready = 1
    if s.transforms < 0x7FFFFFFF:
        s.transforms += 1


def _phi(p: PredictParams, s: PredictState, ahead_ms: I32) -> tuple[I32, ...]:
    """The regressor ``ahead_ms`` after the anchor (Q14): 1, then each mode's cos and sin (0, 0
    for a mode without a peak)."""
    phi: list[int] = [ONE_Q14]
    k: I32 = 0
    while k < p.modes:
        inc: I32 = s.inc[k]
        if inc != 0:
            c, sn = _regressor(p, (s.phase[k] + inc * ahead_ms) & PHASE_MASK)
            phi.append(c)
            phi.append(sn)
        else:
            phi.append(0)
            phi.append(0)
        k += 1
    return tuple(phi)


def _fill_table(p: PredictParams, s: PredictState) -> None:
    """The model's course ``m(t)`` (Q24 m) every TABLE_STEP_MS from TABLE_BACK_MS before the
    anchor."""
    k: I32 = 0
    while k < p.table_len:
        s.table_q24[k] = rls_predict(s.rls, _phi(p, s, k * TABLE_STEP_MS - TABLE_BACK_MS))
        k += 1


def predict_update(p: PredictParams, s: PredictState, heave_q11: I32, age_ms: I32) -> None:
    """The 100 ms task's part: ``heave_q11`` the newest sample, received ``age_ms`` ago."""
    if not p.enable:
        return
    # the phases move to this sample's time (the anchor): 100 ms since the last one
    k: I32 = 0
    while k < p.modes:
        s.phase[k] = (s.phase[k] + s.inc[k] * TASK_MS) & PHASE_MASK
        k += 1
    _push_sample(p, s, heave_q11)
    if s.busy:
        if fft_stage(p.fft, s.fft):
            _finish_transform(p, s)
    elif s.count >= p.min_fill:
        _start_transform(p, s)
    if s.ready:
        rls_update(p.rls, s.rls, _phi(p, s, 0), heave_q11 << Q11_TO_Q24)
        _fill_table(p, s)
    s.age_ms = age_ms


def predict_tick(s: PredictState) -> None:
    """Every 1 ms: the anchor ages."""
    if s.age_ms < 0x7FFFFFFF:
        s.age_ms += 1


def _model(p: PredictParams, s: PredictState, t_ms: I32) -> I64:
    """``m`` (Q24 m) ``t_ms`` from now, the table interpolated (its ends held)."""
    d: I32 = s.age_ms + t_ms + TABLE_BACK_MS  # ms after the table's first point
    if d <= 0:
        return s.table_q24[0]
    i: I32 = d // TABLE_STEP_MS
    if i >= p.table_len - 1:
        return s.table_q24[p.table_len - 1]
    y0: I64 = s.table_q24[i]
    return y0 + div_round((s.table_q24[i + 1] - y0) * (d - i * TABLE_STEP_MS), TABLE_STEP_MS,
                          64)


def extrapolate_heave(t_ms: I32, newest_ms: I32, newest_q11: I32, slope_q11: I32) -> I32:
    """The newest sample continued with its measured slope (m Q11), ``t_ms`` from now: the
    prediction without a model (``mpc_preview=linear``, and ``predict`` before its first
    transform)."""
    course: I64 = div_round((slope_q11 << Q11_TO_Q24) * (t_ms - newest_ms), SLOPE_MS, 64)
    return sat(newest_q11 + rshift_round(course, Q11_TO_Q24), -(1 << 15), (1 << 15) - 1)


def predict_heave(p: PredictParams, s: PredictState, t_ms: I32, newest_ms: I32,
                  newest_q11: I32, slope_q11: I32) -> I32:
    """The predicted heave (m Q11) ``t_ms`` from now: the newest sample ``newest_q11``, taken
    ``newest_ms`` from now (``<= 0``, not before the anchor), its measured change over the
    ``SLOPE_MS`` before it ``slope_q11`` and the model's curvature (the module docstring).
    Changes nothing."""
    dt: I32 = t_ms - newest_ms
    m_n: I64 = _model(p, s, newest_ms)
    model_slope: I64 = m_n - _model(p, s, newest_ms - SLOPE_MS)  # Q24 per SLOPE_MS
    bend: I64 = _model(p, s, t_ms) - m_n - div_round(model_slope * dt, SLOPE_MS, 64)
    course: I64 = div_round((slope_q11 << Q11_TO_Q24) * dt, SLOPE_MS, 64) + bend
    return sat(newest_q11 + rshift_round(course, Q11_TO_Q24), -(1 << 15), (1 << 15) - 1)
