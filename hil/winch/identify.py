"""``hil identify winch``: the prediction model of the linearized winch (issue 11, item 1).

What the MPC will predict with is the winch as the controller sees it after the dead-band and
gain correction: the motor speed following the linear-model voltage ``u`` as a first-order lag,
``tau dw/dt = K u - w``, and the position its integral. Identified from the emulated plant
through the real HIL (``hil.run.experiment.run_experiment``), not read from the plant's parameters:

* the ECU runs its actuator test routine (``control_mode=ramp_test``): a triangle of ``u``
  through the same corrections and dither as the PID's output, fast enough that the lag shows
  (``PERIOD_S``, 24 speed time constants), inside the linear range (``AMP_V`` < the 1.68 V
  knee);
* what is measured is what the ECU has: its own command ``u`` (``PidVoltage`` of
  ``WINCH_CONTROL``, every 10 ms) and the encoder count (``WINCH_ENCODER``, every 1 ms);
* the mean speed over each step of ``T`` (``STEP_S``, 10 ms, the MPC's step, the paper's) from
  the count, the first two periods left out (the start from rest);
* an output-error fit (``fit_first_order``): the lag whose step-mean speeds, computed the same
  way from the ECU's command, come closest to the measured ones (an ARX fit on the step means
  was tried first: on noise-free data of an exact first-order lag it gave tau 17 % short,
  from the sampling alone);
* beside the plant's true values: its flow gain and the sum of its lags (solenoid, spool,
  motor), which a first-order model of the chain has as its time constant. The MPC's
  discrete model at ``T`` is then ``a = exp(-T/tau)``, ``b = K (1 - a)`` (zero-order hold).

Outputs in ``OUT``: ``identified.json``, ``calibration.toml`` (``model_gain_rps_per_v``,
``model_tau_s`` over the starting calibration), ``runs/speed/`` (re-run by hand like any
experiment).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from canlayer.timebase import TICK_S
from hil.run.experiment import (
    IdentifyConfig,
    IdentifyFailed,
    Progress,
    entry,
    run_experiment,
    write_json,
)

CHOICES = ("winch",)
STEP_S = 0.010  # the MPC's step (the paper's 10 ms)
PERIOD_S = 1.0  # the triangle's period: its quarter is 6 speed time constants (1/24 s)
AMP_V = 1.2  # inside the linear range (the knee is at 1.68 V)
N_PERIODS = 8
SKIP_PERIODS = 2  # the start from rest, left out of the fit
COLUMNS = ("t_ms", "ecu_state", "pid_v", "enc_count")
MIN_SAMPLES = 200
TAU_RANGE_S = (0.002, 1.0)  # the search range of the time constant (the calibration's)


def step_means(w_ms: np.ndarray, idx: np.ndarray, n: int) -> np.ndarray:
    """The mean of a 1 ms speed over each step ``[idx, idx + n)``."""
    cum = np.concatenate([[0.0], np.cumsum(w_ms)])
    return (cum[idx + n] - cum[idx]) / n


def lag_response(u_ms: np.ndarray, tau_s: float) -> np.ndarray:
    """The unit-gain first-order lag's speed to ``u_ms`` (1 ms samples, held over each ms:
    the exact discretization)."""
    a = math.exp(-TICK_S / tau_s)
    w = np.empty_like(u_ms)
    x = 0.0
    for i, u in enumerate(u_ms.tolist()):
        x = a * x + (1.0 - a) * u
        w[i] = x
    return w


def fit_first_order(u_ms: np.ndarray, w_meas: np.ndarray, idx: np.ndarray, n: int
                    ) -> tuple[float, float, float]:
    """``(K, tau, rms residual)``: the lag ``tau dw/dt = K u - w`` whose step-mean speeds come
    closest (least squares) to the measured ones; ``K`` in closed form for each ``tau``, ``tau``
    by a golden-section search on its logarithm (an output-error fit: it is measured the way the
    data are, so it has no bias from the sampling)."""
    def k_and_cost(log_tau: float) -> tuple[float, float]:
        m = step_means(lag_response(u_ms, math.exp(log_tau)), idx, n)
        mm = float(m @ m)
        k = float(m @ w_meas) / mm if mm > 0 else 0.0
        return k, float(np.sum((k * m - w_meas) ** 2))

    log_min, log_max = math.log(TAU_RANGE_S[0]), math.log(TAU_RANGE_S[1])
    lo, hi = log_min, log_max
    g = (math.sqrt(5) - 1) / 2
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = k_and_cost(x1)[1], k_and_cost(x2)[1]
    while hi - lo > 1e-5:
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - g * (hi - lo)
            f1 = k_and_cost(x1)[1]
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + g * (hi - lo)
            f2 = k_and_cost(x2)[1]
    log_tau = (lo + hi) / 2
    k, cost = k_and_cost(log_tau)
    if k <= 0 or not log_min + 1e-3 < log_tau < log_max - 1e-3:  # at a bound: no lag found
        raise IdentifyFailed(f"identify winch: the speed does not follow the voltage as a lag "
                             f"(fit K={k:.4g} rps/V, tau={math.exp(log_tau):.4g} s)")
    return k, math.exp(log_tau), math.sqrt(cost / len(w_meas))


def speed_experiment(icfg: IdentifyConfig) -> dict:
    """The triangle through the HIL; the model fitted on the ECU's own signals."""
    from firmware.winch.calibration import PARAMS

    duration = N_PERIODS * PERIOD_S
    ov = {"control_mode": "ramp_test", "ramp_period_s": PERIOD_S, "ramp_amp_v": AMP_V}
    tr = run_experiment(icfg, "speed", np.array([0.0, duration]), np.zeros(2), ov, COLUMNS)
    cpr = int(PARAMS.resolve({**icfg.cal, **icfg.sets})["encoder_cpr"])
    run = np.flatnonzero(tr["ecu_state"] == 1)
    if run.size == 0:
        raise IdentifyFailed("identify winch: the ECU never reached RUN")
    n = round(STEP_S / TICK_S)  # ticks per step
    # the ECU's command each ms: WINCH_CONTROL carries it every 10 ms (the trace holds it in
    # between); the test routine's triangle is linear between those samples
    ticks = np.arange(run[0], run[-1] + 1)
    sent = ticks[(ticks - run[0]) % n == 0]
    u_ms = np.interp(ticks, sent, tr["pid_v"][sent])
    count = tr["enc_count"][ticks].astype(np.float64)
    first = round(SKIP_PERIODS * PERIOD_S / TICK_S)  # the start from rest, left out
    idx = np.arange(first, len(ticks) - n, n)
    if idx.size < MIN_SAMPLES:
        raise IdentifyFailed(f"identify winch: only {idx.size} steps of RUN to fit")
    w = (count[idx + n] - count[idx]) / cpr / STEP_S  # mean speed over each step, rps
    k, tau, rms = fit_first_order(u_ms, w, idx, n)
    return {"gain_rps_per_v": k, "tau_s": tau, "rms_rps": rms, "steps": int(idx.size),
            "period_s": PERIOD_S, "amp_v": AMP_V}


def plant_truth(icfg: IdentifyConfig) -> dict[str, float]:
    """The plant's values the model stands for: the flow gain in the linear range, and the sum
    of the lags of the chain (what a first-order model of it has as its time constant)."""
    from hil.targets import get_target

    p = get_target("winch").plant.resolve_plant(icfg.run_fields.get("plant"))
    assert p is not None  # the winch plant declares its parameters
    return {"gain_rps_per_v": float(p["gain_rps_per_v"]), "tau_s": float(p["speed_tau_s"])}


def run_identify(which: str, icfg: IdentifyConfig, progress: Progress) -> dict:
    """``hil identify winch``: the experiment, ``identified.json`` and ``calibration.toml``."""
    from firmware.winch.calibration import PARAMS
    from hil.calfile import to_toml

    if which not in CHOICES:
        raise IdentifyFailed(f"unknown winch identification {which!r}")
    progress(f"identify winch: a {AMP_V:g} V triangle of corrected voltage, period "
             f"{PERIOD_S:g} s, through the HIL")
    r = speed_experiment(icfg)
    truth = plant_truth(icfg)
    cal = {"model_gain_rps_per_v": r["gain_rps_per_v"], "model_tau_s": r["tau_s"]}
    try:
        values = PARAMS.resolve({**icfg.cal, **cal})
    except ValueError as exc:
        raise IdentifyFailed(f"identify winch: the identified model is refused: {exc}") from None
    out = Path(icfg.out)
    (out / "calibration.toml").write_text(
        "# Identified by `hil identify winch` (identified.json has each value beside the "
        "plant's).\n" + to_toml(PARAMS, "winch", values))
    how = (f"output-error fit of a first-order lag to {r['steps']} mean speeds over "
           f"{STEP_S * 1000:g} ms from the encoder, input the ECU's command")
    result = {
        "experiment": which,
        "target": "winch",
        "seed": icfg.seed,
        "transport": icfg.transport,
        "cal_file": icfg.cal_file,
        "plant_file": icfg.run_fields.get("plant_file"),
        "identified": {
            "model_gain_rps_per_v": entry(r["gain_rps_per_v"], truth["gain_rps_per_v"],
                                          "rps/V", how),
            "model_tau_s": entry(r["tau_s"], truth["tau_s"], "s", how),
        },
        "fit_rms_rps": r["rms_rps"],
        "discrete_model": {"step_s": STEP_S, "a": math.exp(-STEP_S / r["tau_s"]),
                           "b_rps_per_v": r["gain_rps_per_v"]
                           * (1 - math.exp(-STEP_S / r["tau_s"]))},
        "calibration": "calibration.toml",
        "calibration_keys": cal,
        "runs": {"speed": "runs/speed"},
    }
    write_json(out / "identified.json", result)
    return result
