"""Whole HIL scenarios: ECU + plant on a real python-can bus, checked against the issue's
"Done means". Most run on the virtual transport (one process; lockstep in one thread); the ones
marked with the unix transport start real OS processes talking over Unix-domain sockets."""

from __future__ import annotations

import can
import numpy as np
import pytest
from goldens import GOLDEN_DIR, GOLDENS
from hilrun import payloads, run_scenario

import hil.run.nodes
from firmware.etb.calibration import build_calibration, design
from firmware.node import make_ecu
from plant_emulator.etb.params import DEFAULT_ETB


# ---------------------------------------------------------------- determinism
def test_lockstep_is_bit_identical_across_runs_and_transports(tmp_path):
    kw = dict(profile="staircase", duration_s=1.2, seed=7)
    run_scenario(tmp_path / "a", **kw)
    run_scenario(tmp_path / "b", **kw)
    run_scenario(tmp_path / "u", transport="unix", channel="det", **kw)
    a = payloads(tmp_path / "a" / "frames.log")
    assert len(a) > 4 * 1200
    assert a == payloads(tmp_path / "b" / "frames.log")
    assert a == payloads(tmp_path / "u" / "frames.log")
    # timestamps are the modelled bus timeline in lockstep, so whole lines repeat too
    def stamped(run: str) -> list[tuple[str, str]]:  # channel names differ by design
        lines = (tmp_path / run / "frames.log").read_text().splitlines()
        return [(ln.split()[0], ln.split()[2]) for ln in lines]

    assert stamped("a") == stamped("b") == stamped("u")
    # the virtual run's one thread and the unix run's two processes compute the same loop
    with np.load(tmp_path / "a" / "trace.npz") as va, np.load(tmp_path / "u" / "trace.npz") as un:
        assert va.files == un.files
        for col in va.files:
            assert np.array_equal(va[col], un[col]), col


def test_a_python_can_member_on_the_virtual_channel_sees_every_frame(tmp_path):
    """A virtual lockstep run's nodes share one thread, but their frames still go over
    python-can's virtual channel: another python-can client of the process that joins it
    receives the run's frames, those of frames.log in the same order."""
    member = can.Bus(interface="virtual", channel="test-member-run")
    try:
        run_scenario(tmp_path / "member-run", profile="step", duration_s=0.3, seed=2)
        seen = []
        while (msg := member.recv(timeout=0.0)) is not None:
            seen.append((f"{msg.arbitration_id:03X}", msg.data.hex().upper()))
    finally:
        member.shutdown()
    assert seen == payloads(tmp_path / "member-run" / "frames.log")
    assert len(seen) > 4 * 300


@pytest.mark.parametrize("name", sorted(n for n, (_, kw) in GOLDENS.items()
                                         if kw.get("target", "etb") == "etb"))
def test_golden_trace(tmp_path, name):
    """Regenerate on purpose only: python tools/regen_golden.py NAME (and say why in the
    commit). ``adaptive``: the online estimator from zero knowledge driving the compensator."""
    file, kw = GOLDENS[name]
    kw = dict(kw)
    compensation = kw.pop("options", {}).get("compensation")
    if compensation:
        kw["compensation"] = compensation
    run_scenario(tmp_path / "g", **kw)
    assert payloads(tmp_path / "g" / "frames.log") == payloads(GOLDEN_DIR / file)


def test_other_seed_changes_the_trace(tmp_path):
    run_scenario(tmp_path / "a", profile="step", duration_s=0.5, seed=1)
    run_scenario(tmp_path / "b", profile="step", duration_s=0.5, seed=2)
    assert payloads(tmp_path / "a" / "frames.log") != payloads(tmp_path / "b" / "frames.log")


# ---------------------------------------------------------------- friction compensation
@pytest.mark.parametrize("profile", ["sine", "staircase"])
def test_compensation_cuts_rms_error_and_stick(tmp_path, profile):
    m = {c: run_scenario(tmp_path / c, profile=profile, duration_s=5.0, seed=3,
                         compensation=c)[0] for c in ("off", "coulomb", "stribeck")}
    for c in ("coulomb", "stribeck"):
        assert m[c]["rms_error_pct"] <= 0.5 * m["off"]["rms_error_pct"], (c, m)
        assert m[c]["max_stick_ms"] <= 20.0, (c, m[c]["max_stick_ms"])
    if profile == "sine":  # stick-slip without compensation (per reversal: test below)
        assert m["off"]["max_stick_ms"] > 100.0


def _reversals_with_a_stick(tr: dict, min_ms: int = 20) -> list[bool]:
    """For each reversal of the 1 Hz sine (0.55, 1.05, ... s): did the plate stand still for
    >= ``min_ms`` in a stick that overlaps the 400 ms after it? (The uncompensated plate lags;
    a stick may also span several reversals, the plate skipping a half cycle.)"""
    still = np.abs(np.diff(tr["pos_pct"])) < 1e-9
    edges = np.diff(np.concatenate(([0], still.astype(int), [0])))
    runs = [(a, b) for a, b in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0],
                                   strict=True) if b - a >= min_ms]
    n = len(tr["pos_pct"])
    revs = range(550, n - 400, 500)
    return [any(a < r + 400 and b > r for a, b in runs) for r in revs]


def test_sine_without_compensation_sticks_at_every_reversal(tmp_path):
    _, off = run_scenario(tmp_path / "off", profile="sine", duration_s=3.5, seed=0,
                          compensation="off")
    _, on = run_scenario(tmp_path / "on", profile="sine", duration_s=3.5, seed=0)
    per_rev_off = _reversals_with_a_stick(off)
    assert len(per_rev_off) == 6 and all(per_rev_off)
    assert not any(_reversals_with_a_stick(on))


def _run_probing_friction(tmp_path, monkeypatch, comp: str, **kw) -> tuple[dict, list[int]]:
    """A virtual-transport HIL run that also reads the ECU's friction current every tick.

    ETB_CONTROL carries CurrentFriction (the trace's ``i_fric_a``) only every 10 ms, on ticks
    0, 10, 20, ...; the probe reads the firmware variable after each 1 ms task, as an XCP
    measurement of the base task would."""
    probe: list[int] = []
    real = make_ecu

    def make_probed(*args, **kwargs):  # type: ignore[no-untyped-def]
        node = real(*args, **kwargs)
        tick = node.tick

        def tick_and_read():  # type: ignore[no-untyped-def]
            out = tick()
            probe.append(node.app.i_fric_a_q10)
            return out

        node.tick = tick_and_read
        return node

    monkeypatch.setattr(hil.run.nodes, "make_ecu", make_probed)
    m, tr = run_scenario(tmp_path / comp, profile="sine", compensation=comp, **kw)
    return tr, probe


def test_stribeck_curve_acts_at_the_sine_reversals(tmp_path, monkeypatch):
    """With ``stribeck`` the compensator takes values strictly between Fc and Fs at every
    reversal of the sine (the curve read at the planned plate velocity as it passes through
    zero); with ``coulomb`` it never does. Away from the reversals it is 0 or +-Fc.

    The curve acts for about 3 ticks per reversal (|v| < 3 vs = 2.1 %/s lasts 3.5 ms at the
    sine's 1184 %/s^2), 15-17 ms after each setpoint extremum: between two 10 ms samples of
    the ``i_fric_a`` trace column, hence the per-tick probe."""
    fr = build_calibration().friction
    fc, fs = fr.fc_q10, fr.fs_q10
    kw = dict(duration_s=3.5, seed=0)
    runs = {c: _run_probing_friction(tmp_path, monkeypatch, c, **kw)
            for c in ("coulomb", "stribeck")}
    for c, (tr, probe) in runs.items():
        assert len(probe) == len(tr["t_ms"])
        # the 10 ms status frame carries the probed value of its own tick
        status = np.round(tr["i_fric_a"][21::10] * 1024).astype(int)
        assert status.tolist() == probe[20:-1:10], c
    between = {c: [fc < abs(v) < fs for v in probe] for c, (_, probe) in runs.items()}
    assert not any(between["coulomb"])
    tr_c = np.abs(np.round(runs["coulomb"][0]["i_fric_a"] * 1024))
    assert set(tr_c.tolist()) <= {0, fc}  # the trace column too
    reversals = range(550, 3500 - 100, 500)  # setpoint extrema at 0.55, 1.05, ... s
    per_rev = [sum(between["stribeck"][r:r + 100]) for r in reversals]
    assert len(per_rev) == 6 and all(n >= 2 for n in per_rev), per_rev
    # away from the reversals (and after the start-up move) the two modes give the same +-Fc
    _, p_s = runs["stribeck"]
    quiet = [k for k in range(300, 3500) if all(not r - 50 <= k < r + 100 for r in reversals)]
    assert all(abs(p_s[k]) in (0, fc) for k in quiet)


def test_friction_boundary_without_integrator(tmp_path):
    """P+D loop, no compensation: the plate stops short by Fc / (Kp + k_spring).

    Seed air-bearing, "failure of the proportional term": the stiffness of the loop is the
    proportional gain plus the part of the spring that the setpoint feed-forward does not
    cancel (the spring acts on the true position, the feed-forward on the setpoint). The shaper
    is switched off so the plate creeps quasi-statically into the boundary instead of coasting
    into it on momentum from the planned-velocity term.
    """
    sets = {"pos_i_enable": 0.0, "shaper_enable": 0.0}
    m, _ = run_scenario(tmp_path / "b", profile="step", duration_s=3.0, seed=0,
                        compensation="off", sets=sets)
    d = design(sets)
    fc_a = DEFAULT_ETB.coulomb / DEFAULT_ETB.km  # plant truth, in current units
    predicted = fc_a / (d.pid.kp_a_pct + d.values["ff_spring_k_a_pct"])
    assert m["steady_state_error_pct"] == pytest.approx(predicted, rel=0.2)
    # and the integrator removes it
    m_i, _ = run_scenario(tmp_path / "i", profile="step", duration_s=3.0, seed=0,
                          compensation="off", sets={"shaper_enable": 0.0})
    assert m_i["steady_state_error_pct"] < 0.5 * predicted


# ---------------------------------------------------------------- step response
@pytest.mark.parametrize("seed", [0, 5])
def test_step_10_to_80_near_time_optimal(tmp_path, seed):
    m, _ = run_scenario(tmp_path / "s", profile="step", duration_s=1.5, seed=seed)
    assert m["step_from_pct"] == 10.0 and m["step_to_pct"] == 80.0
    assert 30.0 < m["rise_time_bound_ms"] < 70.0
    assert m["rise_time_ms"] <= 1.5 * m["rise_time_bound_ms"]
    assert m["overshoot_pct"] <= 5.0
    assert m["steady_state_error_pct"] <= 0.2
    assert m["final_state"] == "RUN" and m["dtcs"] == []
    assert m["bus_load_pct"] <= 50.0


# ---------------------------------------------------------------- faults
def _limp_checks(m, tr, t_last_good_ms):
    assert m["final_state"] == "LIMP"
    assert m["limp_entered_ms"] is not None
    assert m["limp_entered_ms"] - t_last_good_ms <= 10
    k = int(m["limp_entered_ms"])
    assert np.all(tr["duty"][k:] == 0.0) and np.all(tr["hbridge"][k:] == 0.0)


def test_plant_stop_leads_to_limp(tmp_path):
    m, tr = run_scenario(tmp_path / "p", profile="sine", duration_s=1.5, seed=1,
                         faults=["plant-stop@1.0"])
    _limp_checks(m, tr, 999)
    assert {d["dtc"] for d in m["dtcs"]} >= {"SENSOR_TIMEOUT"}


def test_plant_stop_over_real_processes(tmp_path):
    m, tr = run_scenario(tmp_path / "p", profile="sine", duration_s=1.5, seed=1,
                         transport="unix", channel="pstop", faults=["plant-stop@1.0"])
    _limp_checks(m, tr, 999)


def test_sensor_drop_leads_to_limp(tmp_path):
    m, tr = run_scenario(tmp_path / "d", profile="sine", duration_s=1.5, seed=1,
                         faults=["sensor-drop:40@0.8"])
    _limp_checks(m, tr, 799)
    assert [d["dtc"] for d in m["dtcs"]] == ["SENSOR_TIMEOUT"]


@pytest.mark.parametrize("kind,field", [("crc-corrupt", "frames_rejected_crc"),
                                        ("counter-repeat", "frames_rejected_counter")])
def test_bad_frames_are_rejected_and_never_used(tmp_path, kind, field):
    kw = dict(profile="sine", duration_s=1.2, seed=2)
    ref, tr_ref = run_scenario(tmp_path / "ref", **kw)
    m, tr = run_scenario(tmp_path / "f", faults=[f"{kind}:6@0.7"], **kw)
    assert m[field] == 6 and m["frames_rejected"] == 6
    assert m["final_state"] == "RUN" and m["dtcs"] == []
    assert m["rx_invalidations"] == 0  # a burst of 6 is within the E2E error bucket
    # A used corrupt frame would be a 62 % position jump; a rejected one costs a few stale
    # ticks at most.
    assert np.max(np.abs(tr["pos_pct"] - tr_ref["pos_pct"])) < 0.5
    assert np.max(np.abs(tr["duty"] - tr_ref["duty"])) < 0.2
    assert ref["frames_rejected"] == 0


def test_every_second_sensor_frame_repeated_gives_sensor_e2e_limp(tmp_path):
    """counter-repeat-every:2: every second ETB_SENSORS frame repeats its counter, for good. Half
    the frames are good, so the sensor never times out; COM's error bucket makes the message
    invalid at the 15th rejection (the first at 701 ms), and the ECU goes to LIMP at 729 ms."""
    m, tr = run_scenario(tmp_path / "r", profile="sine", duration_s=1.2, seed=2,
                         faults=["counter-repeat-every:2@0.7"])
    assert [d["dtc"] for d in m["dtcs"]] == ["SENSOR_E2E"]
    assert m["dtcs"][0]["freeze_value"] == 15
    assert m["limp_entered_ms"] == 729
    _limp_checks(m, tr, 729 - 10)
    assert m["rx_invalidations"] == 1 and m["rx_timeouts"] == 0
    assert m["frames_rejected"] == m["frames_rejected_counter"] == 250  # 701, 703, ... 1199
    assert m["sync_rejected"] == 0 and m["frames_rejected_by_plant"] == 0


def test_tps2_offset_gives_plausibility_limp(tmp_path):
    m, tr = run_scenario(tmp_path / "t", profile="step", duration_s=1.5, seed=1,
                         faults=["tps2-offset:10@1.0"])
    assert m["final_state"] == "LIMP"
    assert [d["dtc"] for d in m["dtcs"]] == ["TPS_PLAUSIBILITY"]
    assert 1020 <= m["limp_entered_ms"] <= 1025  # 20 ms debounce
    assert tr["pos_pct"][-1] == pytest.approx(DEFAULT_ETB.limp_home_pct, abs=0.5)


def test_ecu_stop_plant_switches_off_and_plate_returns_to_limp_home(tmp_path):
    m, tr = run_scenario(tmp_path / "e", profile="step", duration_s=1.6, seed=1,
                         faults=["ecu-stop@1.0"])
    off = np.nonzero(tr["hbridge"][1000:] == 0.0)[0]
    assert off.size and off[0] <= 10  # the plant's own 10 ms command timeout
    assert np.all(tr["duty"][1010:] == 0.0)
    assert tr["pos_pct"][-1] == pytest.approx(DEFAULT_ETB.limp_home_pct, abs=0.5)
