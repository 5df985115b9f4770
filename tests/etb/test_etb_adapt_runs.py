"""The online friction estimation in whole HIL runs (issue 8's "Done means"), lockstep on the
virtual transport: convergence from zero knowledge, adaptive compensation against the
compensator given the true parameters, metrics and the live ETB_ADAPT frame."""

from __future__ import annotations

import numpy as np
import pytest
from hilrun import run_scenario

from plant_emulator.etb.params import DEFAULT_ETB

FC_TRUE = DEFAULT_ETB.coulomb / DEFAULT_ETB.km
IC_TRUE = DEFAULT_ETB.spring_preload / DEFAULT_ETB.km
FROM_S = 4.0  # RMS compared after the estimates have converged (about 2 s on every profile)


def rms_window(trace, a_s: float, b_s: float = float("inf")) -> float:
    """RMS tracking error [%] of the ticks in [a_s, b_s)."""
    t = trace["t_ms"]
    sel = (t >= a_s * 1000) & (t < b_s * 1000)
    e = trace["setpoint_pct"][sel] - trace["pos_pct"][sel]
    return float(np.sqrt(np.mean(e * e)))


# (profile, duration s, the convergence bound s)
CASES = [("sine", 8.0, 20.0), ("staircase", 10.0, None), ("track", 12.0, 30.0)]


@pytest.mark.parametrize(("profile", "duration", "bound_s"), CASES)
def test_adaptive_from_zero_converges_and_tracks_like_the_true_parameters(
        tmp_path, profile, duration, bound_s):
    ma, ta = run_scenario(tmp_path / "a", profile=profile, duration_s=duration, seed=3,
                          compensation="adaptive", sets={"adapt_init": "zero"})
    _, tt = run_scenario(tmp_path / "t", profile=profile, duration_s=duration, seed=3,
                         compensation="stribeck")
    # the trace's true values are the plant's, in the ECU's current units
    assert ma["adapt_fc_true_a"] == pytest.approx(FC_TRUE)
    assert ma["adapt_ic_true_a"] == pytest.approx(IC_TRUE)
    for name in ("fc", "ic"):
        conv = ma[f"adapt_{name}_converged_s"]
        assert conv is not None and conv <= (bound_s or FROM_S), (name, conv)
        assert abs(ma[f"adapt_{name}_error_pct"]) < 10.0
    assert rms_window(ta, FROM_S) <= 1.1 * rms_window(tt, FROM_S)
    assert ma["final_state"] == "RUN"


def test_estimates_start_from_the_calibration_and_the_metrics_say_so(tmp_path):
    m, tr = run_scenario(tmp_path / "c", profile="sine", duration_s=1.0, seed=1)
    # ETB_ADAPT every 100 ms: the first frame carries the calibration's starting values
    assert tr["fc_est_a"][1] == pytest.approx(0.7415, abs=1 / 1024)
    assert tr["ic_est_a"][1] == pytest.approx(1.034, abs=1 / 1024)
    assert m["adapt_fc_converged_s"] == 0.0 and m["adapt_ic_converged_s"] == 0.0
    assert 0.0 < m["adapt_trace_p"] < 2.0


def test_no_estimation_metrics_with_the_estimator_off(tmp_path):
    m, tr = run_scenario(tmp_path / "o", profile="sine", duration_s=0.5, seed=1,
                         sets={"adapt_enable": "0"})
    assert not any(k.startswith("adapt_") for k in m)
    assert np.all(tr["trace_p"][200:] == tr["trace_p"][200])  # P never moves


def test_more_friction_is_relearned_and_the_fixed_compensator_is_left_behind(tmp_path):
    """friction-scale:1.5 at 8 s on the sine: the estimate re-converges, the adaptive RMS comes
    back within 20 % of its value before the change, the compensator calibrated for the old
    friction stays clearly worse (tools/adapt_table.py has the long runs and the other faults)."""
    kw = dict(profile="sine", duration_s=26.0, seed=3, faults=["friction-scale:1.5@8"])
    ma, ta = run_scenario(tmp_path / "a", compensation="adaptive", **kw)
    _, tf = run_scenario(tmp_path / "f", compensation="stribeck", **kw)
    assert ma["adapt_fc_true_a"] == pytest.approx(1.5 * FC_TRUE)
    assert ma["adapt_fc_converged_s"] is not None and 8.0 < ma["adapt_fc_converged_s"] <= 38.0
    assert ma["adapt_ic_converged_s"] == 0.0  # the preload estimate never left its band

    def ratio(tr) -> float:
        return rms_window(tr, 20.0, 26.0) / rms_window(tr, 4.0, 8.0)

    assert ratio(ta) <= 1.2
    assert ratio(tf) >= 2.0
