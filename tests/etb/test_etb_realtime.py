"""Realtime mode, start and stop: both processes are ready before the clock starts, they stop
together, a clean run ends in RUN, and every time the ECU reports is plant (simulated) time.

These tests tolerate a loaded host: they check states and the start/stop mechanics, never
timing. A host stall longer than the sensor timeout is a real reason for LIMP (a real ECU
whose frames stop for that long must go there); such a run is recognised by its own miss
statistics and repeated once, then skipped as "host too loaded", never passed on a wrong
state.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from clihelp import env, hil

from canlayer.timebase import TICK_US
from firmware.etb import ECU
from hil.run.results import ecu_states
from hil.targets import get_target

TIMEOUT_TICKS = int(ECU.params["rx_timeout_periods"].default)  # sensor frames come every tick
ETB = get_target("etb")
STATES = ecu_states(ETB, ETB.bus_spec())  # names from the DBC's value table


def _realtime(tmp: Path, name: str, *extra: str) -> dict:
    out = tmp / name
    r = hil("run", "etb", "--mode", "realtime", "--transport", "unix", "--no-plot",
            "--out", str(out), *extra, env=env(tmp), timeout=180)
    assert "Traceback" not in r.stderr, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    m["_rc"], m["_stderr"], m["_out"] = r.returncode, r.stderr, out
    return m


def _stalled(m: dict) -> bool:
    """The host held a process for longer than the sensor timeout."""
    ecu = json.loads((m["_out"] / "ecu_report.json").read_text())["loop"]
    plant = json.loads((m["_out"] / "plant_report.json").read_text())["loop"]
    worst_us = max(ecu.get("period_max_us", 0), plant.get("period_max_us", 0))
    return worst_us > TIMEOUT_TICKS * TICK_US


def test_a_clean_10_s_realtime_run_ends_in_run(tmp_path: Path) -> None:
    for attempt in range(2):
        m = _realtime(tmp_path, f"clean{attempt}", "--duration", "10", "--profile", "step")
        if m["final_state"] == "RUN" or not _stalled(m):
            break
    else:
        pytest.skip(f"host too loaded: stalls beyond the {TIMEOUT_TICKS} ms sensor timeout")
    assert m["_rc"] == 0, m["_stderr"]
    assert m["final_state"] == "RUN" and m["dtcs"] == [] and m["limp_entered_ms"] is None
    assert m["rx_timeouts"] == 0 and m["frames_rejected"] == 0
    ecu = json.loads((m["_out"] / "ecu_report.json").read_text())
    plant = json.loads((m["_out"] / "plant_report.json").read_text())
    # stopped together: the ECU ran or skipped (host) every one of the plant's 10 000 ticks
    assert plant["loop"]["ticks"] == 10_000
    assert ecu["loop"]["ticks"] + ecu["loop"]["missed_periods"] == 10_000
    assert not ecu["interrupted"] and not plant["interrupted"]
    # the ECU's first tick saw the plant's frames: it left INIT and never timed out
    tr = np.load(m["_out"] / "trace.npz")
    assert tr["ecu_state"][-1] == STATES["RUN"]


def test_limp_entered_ms_is_plant_time(tmp_path: Path) -> None:
    """The plant stops sending at 1.000 s of plant time: the ECU's LIMP is at 1 s plus the
    sensor timeout (later only by periods the host took from it), whatever the wall clock."""
    m = _realtime(tmp_path, "stop", "--duration", "2", "--profile", "step",
                  "--fault", "plant-stop@1.0")
    assert m["_rc"] == 0, m["_stderr"]
    assert m["final_state"] == "LIMP"
    ecu = json.loads((m["_out"] / "ecu_report.json").read_text())["loop"]
    lag_ms = ecu["max_miss_run"] + 1
    # the plant's last frames are those of tick 999: received by the ECU's tick 999 when they
    # arrive before it reads (both wake at the same deadline), else by its tick 1000
    assert (1000 + TIMEOUT_TICKS - 1 <= m["limp_entered_ms"]
            <= 1000 + TIMEOUT_TICKS + 1 + lag_ms + 10)
    # the plant saw it in its own timeline too: its trace has the LIMP state (from the ECU's
    # checked status frame) at or after the ECU's own entry
    tr = np.load(m["_out"] / "trace.npz")
    limp = STATES["LIMP"]
    first = int(np.argmax(tr["ecu_state"] == limp))
    assert tr["ecu_state"][first] == limp and first >= m["limp_entered_ms"]
