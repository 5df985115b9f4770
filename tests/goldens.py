"""The golden lockstep traces: each a scenario and the ``frames.log`` it must give, byte for
byte, timestamps included (regenerated only on purpose: ``python tools/regen_golden.py NAME``,
with the reason in the commit)."""

from __future__ import annotations

from pathlib import Path

GOLDEN_DIR = Path(__file__).resolve().parent / "golden"

# name -> (file, RunConfig keywords); tests/etb/test_etb_runs.py runs the same scenarios
GOLDENS: dict[str, tuple[str, dict]] = {
    "staircase": ("etb_staircase_seed7.log",
                  dict(profile="staircase", duration_s=1.2, seed=7)),
    # the online estimator from zero knowledge feeding the compensator and the preload
    "adaptive": ("etb_sine_adaptive_seed3.log",
                 dict(profile="sine", duration_s=2.0, seed=3,
                      options={"compensation": "adaptive"}, sets={"adapt_init": "zero"})),
    # the winch PID with dither, dead-band and gain correction on the test case
    # (tests/winch/test_winch_runs.py)
    "winch": ("winch_testcase_seed0.log",
              dict(target="winch", profile="testcase", duration_s=2.0, seed=0)),
    # the winch MPC with the heave prediction in its preview, the predictor's window shrunk
    # (16 samples 100 ms apart) so that its FFT, estimator and table all run within 2 s
    "winch_mpc": ("winch_mpc_testcase_seed0.log",
                  dict(target="winch", profile="testcase", duration_s=2.0, seed=0,
                       sets={"winch_controller": "mpc", "mpc_preview": "predict",
                             "predict_fft_points": "16", "predict_fft_spacing_ms": "100",
                             "predict_min_window_s": "0.4"})),
}

# name -> (file, SystemConfig keywords): both ECUs and their plants on one CAN FD bus
# (tests/platform/test_system.py); the whole log is compared, timestamps included
SYSTEM_GOLDENS: dict[str, tuple[str, dict]] = {
    "etb+winch": ("etb_winch_seed5.log",
                  dict(members=["etb", "winch"], profiles={"etb": "staircase", "winch": "testcase"},
                       duration_s=1.5, seed=5)),
}
