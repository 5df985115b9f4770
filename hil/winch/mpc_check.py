"""The winch MPC's solves checked against a float64 reference (issue 11, item 5): what a run's
fixed-point QP solutions cost beyond the QP's optimum.

**Recorded** (:class:`MpcRecorder`, the winch's ECU probe, ``hil.targets.EcuProbe``): after each
ECU tick, outside the tick and its timing, the probe reads the ECU's RAM as a debugger would.
It counts the solves (``app.s_mpc.solves``), and every ``SAMPLE_EVERY``-th solve of the run it
writes the solve's parameter vector (``app.mpc_theta``, Q16) and the solution it applied
(``app.s_mpc.z_q`` after the solve, Q20 V) to ``mpc_samples.jsonl`` in the run folder. Each
line is one JSON object, flushed at once, so a run that crashes keeps what it recorded:

* ``{"kind": "qp", "qp": DIGEST, "n": .., "n_theta": .., "iters": .., "du_max_q20": ..}`` first,
  and again after a reboot into another calibration. ``DIGEST`` is :func:`qp_digest` of the
  ECU's solver data (``cal.mpc``, ``cal.mpc_du_max_q20``);
* ``{"kind": "solve", "solve": K, "tick": T, "theta": [...], "z": [...]}``: ``K`` counts the
  run's solves from 1; ``T`` is the ECU's tick count after the solve's tick;
* ``{"kind": "cost", "solve": {...}, "predict": {...}, "solve_predict": {...}}`` when the
  ECU's loop ends: the cost of the timed ticks (the drivers' ``executive``-plus-COM tick, as
  ``task_1ms_*``) that ran a solve, the heave prediction's 100 ms task, or both
  (``hil.run.timing.Histogram`` summaries, us); a crash loses these, not the samples;
* ``{"kind": "end", "solves": N}`` when the ECU's loop ends.

**Metrics** (:func:`mpc_metrics`; every key is None for a PID run, like ``hysteresis_width_v``
off a ramp):

* ``mpc_iters``: iterations a solve, the calibration's ``mpc_iters``;
* ``mpc_solves``: the run's solves (from the end line; after a crash, the last sample's number);
* ``mpc_cost_samples``: the samples compared. ``mpc_cost_skipped`` counts those left out
  because their QP (digest) is not the one the run's calibration gives;
* ``mpc_cost_gap_rel_max`` and ``mpc_cost_gap_rel_median``: the relative cost gap over the
  samples (below);
* ``mpc_u0_err_max_v``: the largest ``|u_0 - u_0*|`` (V), the applied move's error;
* ``mpc_solve_tick_p50_us``, ``_p99_us``, ``_max_us``: the ticks that solved (the 10 ms
  rate's work), ``predict_tick_*`` those whose 100 ms task ran the heave prediction,
  ``solve_predict_tick_*`` those that did both; None where the run was not timed.

**The gap.** For a sample, ``theta = theta_q / 2^16`` and the ECU's own box ``lo .. hi``
(``fgm.rate_box`` from the previous move, ``theta_q[1]`` in Q16, and the calibration's
``mpc_du_max_v``; Q20 / 2^20). The float QP is the design's ``H``, ``F`` rebuilt from the
calibration (``firmware.winch.calibration.mpc_spec``, checked equal to the ECU's fixed-point
data). ``J(z)`` is the horizon's whole cost, ``0.5 z'Hz + z'F theta + theta'C theta``
(``mpc_design.theta_cost_matrix``): a sum of squares, ``J >= 0``, which is 0 only at rest on
the reference. ``z*`` is ``mpc_design.solve_float``'s optimum in the same box (float64,
converged). The gap is

    ``gap_rel = (J(z_fixed) - J(z*)) / max(J(z*), J_FLOOR)``,  ``J_FLOOR = 1e-9``.

It is >= 0 up to the reference's round-off (about 1e-12) for any ``z_fixed`` inside the box.
It is 0 only for the optimum. It measures both the solver's word lengths and its fixed number
of iterations. ``J_FLOOR`` keeps a solve at rest (``J* = 0``) finite. It is far below a real
solve's cost: one Q16 LSB of error over the 50-step horizon costs about 1e-8.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import statistics
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from firmware.common.blocks.fgm import FgmParams, rate_box
from firmware.common.executive import TASK_100MS_DIV
from firmware.node import EcuNode
from firmware.winch.calibration import CONTROLLER_MPC, build_calibration, mpc_spec
from firmware.winch.mpc_design import (
    THETA_FRAC,
    Z_FRAC,
    MpcQp,
    design,
    qp_cost,
    solve_float,
    theta_cost_matrix,
)
from hil.run.timing import Histogram
from hil.targets import EcuProbe

SAMPLES_FILE = "mpc_samples.jsonl"
SAMPLE_EVERY = 100  # every 100th solve: one a second (a solve every 10 ms)
J_FLOOR = 1e-9

COST_BUCKETS = {"solve": "mpc_solve_tick", "predict": "predict_tick",
                "solve_predict": "solve_predict_tick"}
KEYS = ("mpc_iters", "mpc_solves", "mpc_cost_samples", "mpc_cost_skipped",
        "mpc_cost_gap_rel_max", "mpc_cost_gap_rel_median", "mpc_u0_err_max_v",
        *(f"{key}_{q}_us" for key in COST_BUCKETS.values() for q in ("p50", "p99", "max")))


def ran_prediction(app: Any, tick_count: int) -> bool:
    """Whether the tick just run (``tick_count - 1``) ran the heave prediction in its 100 ms
    task (from the ECU's RAM: the predictor on and past its first transform)."""
    return bool(app.cal.predict.enable and app.s_pred.ready
                and (tick_count - 1) % TASK_100MS_DIV == 0)


def qp_digest(p: FgmParams, du_max_q20: int) -> str:
    """A digest of the solver's integer data (matrices, shifts, bounds, iterations) and the
    rate bound: the recorded solves and the reference are of one QP when theirs agree."""
    text = repr((dataclasses.astuple(p), int(du_max_q20)))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class SolveWatch:
    """Whether the winch app's last tick ran an MPC solve, from its RAM: the solver state's
    count moved (a new state, as each engage builds, counts from 0)."""

    def __init__(self) -> None:
        self._state: object = None
        self._seen = 0

    def __call__(self, app: Any) -> bool:
        s = app.s_mpc
        if s is not self._state:
            self._state, self._seen = s, 0
        if s.solves == self._seen:
            return False
        self._seen = s.solves
        return True


class MpcRecorder:
    """The winch ECU's probe (see the module docstring); ``every``: the sampling period in
    solves."""

    def __init__(self, node: EcuNode, path: Path, every: int = SAMPLE_EVERY) -> None:
        self.node = node
        self.every = every
        self.solves = 0
        self._solved = SolveWatch()
        self._cal: object = None
        self._f: IO[str] | None = path.open("w", encoding="utf-8")
        self.cost = {bucket: Histogram() for bucket in COST_BUCKETS}

    def _line(self, obj: dict) -> None:
        if self._f is not None:
            self._f.write(json.dumps(obj, separators=(",", ":")) + "\n")
            self._f.flush()

    def __call__(self, task_ns: int | None = None) -> None:
        app = self.node.app
        solved = self._solved(app)
        if task_ns is not None:
            predicted = ran_prediction(app, self.node.tick_count)
            if solved or predicted:
                bucket = "solve_predict" if solved and predicted else (
                    "solve" if solved else "predict")
                self.cost[bucket].add(task_ns)
        if not solved:
            return
        self.solves += 1
        if self.solves % self.every:
            return
        cal = self.node.cal
        if cal is not self._cal:  # the first sample, or the first after a reboot
            self._cal = cal
            p = cal.mpc
            self._line({"kind": "qp", "qp": qp_digest(p, cal.mpc_du_max_q20), "n": p.n,
                        "n_theta": p.n_theta, "iters": p.iters,
                        "du_max_q20": cal.mpc_du_max_q20})
        self._line({"kind": "solve", "solve": self.solves, "tick": self.node.tick_count,
                    "theta": list(app.mpc_theta), "z": list(app.s_mpc.z_q)})

    def close(self) -> None:
        if self._f is not None:
            self._line({"kind": "cost", **{b: h.summary("tick") for b, h in self.cost.items()}})
            self._line({"kind": "end", "solves": self.solves})
            self._f.close()
            self._f = None


def attach(node: EcuNode, rundir: Path) -> MpcRecorder | None:
    """The probe of an ECU that runs the MPC (None for the PID)."""
    if node.cal.controller != CONTROLLER_MPC:
        return None
    return MpcRecorder(node, rundir / SAMPLES_FILE)


class MpcReference:
    """The run's QP in floats and the ECU's fixed-point data for it, from the calibration
    ``values``; :meth:`gap` compares one recorded solve with the float optimum."""

    def __init__(self, values: Mapping[str, Any]) -> None:
        cal = build_calibration(values)
        self.spec = mpc_spec(values)
        self.qp: MpcQp = design(self.spec)
        self.fgm: FgmParams = cal.mpc
        self.du_max_q20: int = cal.mpc_du_max_q20
        self.c_theta = theta_cost_matrix(self.spec)
        # the float H, F are those of the ECU's QP only if they quantize to its data
        self.digest = (qp_digest(self.fgm, self.du_max_q20) if self.qp.fgm == self.fgm
                       else "the float QP rebuilt from the calibration is not the ECU's")

    def cost(self, z: np.ndarray, theta: np.ndarray) -> float:
        """The horizon's whole cost ``J`` (the module docstring), >= 0."""
        return qp_cost(self.qp, z, theta) + float(theta @ self.c_theta @ theta)

    def gap(self, theta_q: list[int], z_q: list[int]) -> tuple[float, float]:
        """``(gap_rel, u0_err_v)`` of a recorded solve (theta Q16, the applied solution Q20)
        against the float optimum in the same box (the module docstring)."""
        theta = np.asarray(theta_q, dtype=np.float64) / 2.0**THETA_FRAC
        lo_q, hi_q = rate_box(self.fgm, int(theta_q[1]) << (Z_FRAC - THETA_FRAC),
                              self.du_max_q20)
        lsb = 2.0**-Z_FRAC
        lo, hi = np.asarray(lo_q, dtype=np.float64) * lsb, np.asarray(hi_q, dtype=np.float64) * lsb
        z = np.asarray(z_q, dtype=np.float64) * lsb
        z_star = solve_float(self.qp, theta, lo, hi)
        j_star = self.cost(z_star, theta)
        gap = (self.cost(z, theta) - j_star) / max(j_star, J_FLOOR)
        return gap, float(z[0] - z_star[0])


def read_samples(path: Path) -> list[dict]:
    """The file's lines as dicts; a torn last line (a crash while writing) is left out."""
    out = []
    with path.open(encoding="utf-8") as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return out


def mpc_metrics(rundir: Path, values: Mapping[str, Any]) -> dict:
    """The module docstring's keys from ``rundir``'s samples and the calibration ``values``."""
    out: dict[str, Any] = dict.fromkeys(KEYS)
    if int(values["winch_controller"]) != CONTROLLER_MPC:
        return out
    out["mpc_iters"] = int(values["mpc_iters"])
    path = rundir / SAMPLES_FILE
    if not path.exists():
        return out
    ref = MpcReference(values)
    gaps: list[float] = []
    u0_err: list[float] = []
    skipped = 0
    qp = None
    solves = 0
    for rec in read_samples(path):
        kind = rec.get("kind")
        if kind == "qp":
            qp = rec["qp"]
        elif kind == "solve":
            solves = rec["solve"]
            if qp != ref.digest:
                skipped += 1
                continue
            g, e = ref.gap(rec["theta"], rec["z"])
            gaps.append(g)
            u0_err.append(abs(e))
        elif kind == "cost":
            for bucket, key in COST_BUCKETS.items():
                h = rec.get(bucket) or {}
                for q in ("p50", "p99", "max"):
                    out[f"{key}_{q}_us"] = h.get(f"tick_{q}_us")
        elif kind == "end":
            solves = rec["solves"]
    out.update({
        "mpc_solves": solves,
        "mpc_cost_samples": len(gaps),
        "mpc_cost_skipped": skipped,
        "mpc_cost_gap_rel_max": max(gaps) if gaps else None,
        "mpc_cost_gap_rel_median": statistics.median(gaps) if gaps else None,
        "mpc_u0_err_max_v": max(u0_err) if u0_err else None,
    })
    return out


PROBE = EcuProbe(files=(SAMPLES_FILE,), attach=attach, metrics=mpc_metrics)
