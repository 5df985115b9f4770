"""The winch's tracking results, PID and MPC, beside the paper's (issues 9 and 11), as Markdown.

Each row is a real HIL run (``hil.run.runner.run``: ECU and plant on the bus, lockstep, the given
transport) of 80 s, the paper's record length; the metric is the paper's, the standard
deviation of the tracking error after the initial transient (``track_err_std_cm``, from 10 s,
``hil.winch.metrics``). The runs are independent, and ``--jobs`` of them run at once, each in a
process of its own (a run's bus channel is its process's, ``hil-PID``: runs at once never
share one); each run's progress lines go to ``OUT/<run>.log``, one line per finished run to
stderr.

Without ``--mpc`` (issue 9): the paper's PID with every correction (dither, dead-band and gain
correction), the MPC with the same corrections, then the PID with the dither off, the gain
correction off, and both corrections off (the valve as it is), on the test case and the
benchmark-like record (``hil.winch.profiles``).

``--mpc`` (issue 11): the PID against the MPC on every reference of ``references()``: the test
case, the benchmark-like record and the JONSWAP sea states of ``SEA_STATES``, with the MPC/PID
ratio, the paper's figures where it has them (its two records), and two verdicts: "MPC <= 1.2
cm" (issue 11's target, on the paper's two records only) and "MPC < PID" (every row). It writes
``OUT/pid_vs_mpc_<reference>.png`` for each reference (``hil.winch.plot.plot_compare``, as
``hil plot-compare``) and exits 1 if a verdict fails or a run does not end in RUN.

``SEA_STATES``, mild to rough: Hs 1, 2 and 3 m at Tp 7, 9 and 11 s (the peak period growing
with the height, as in a developed sea), seeds 1, 2, 3. The winch can follow all three: over
the 80 s their peak heave velocity is 0.59, 1.01 and 1.56 m/s, i.e. 0.42, 0.72 and 1.11 rps
at the 0.446 m drum, against the 3 rps (4.2 m/s of line) of the valve's linear range, the
5.4 rps of the controllers' voltage bound (``u_max_v`` 3 V at 1.8 rps/V) and the pump's
7.9 rps; the peak heave of the roughest is 2.4 m, its peak acceleration 1.3 m/s^2 (the speed
loop's time constant is 1/24 s). Nothing saturates, so the roughest stays at Hs 3 m, inside
the operating limits commonly quoted for heave-compensated offshore lifting, Hs 2.5 to 4 m
[ASSUMED: typical figures, not a data sheet of this winch]. The heave is the sea surface's
(the vessel's RAO taken as 1, ``hil.winch.profiles``): a real vessel's would be smaller.

    python -m hil.winch.table [--mpc] [--jobs 2] [--transport virtual|unix]
                                [--out out/winch_table]
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import os
import signal
import sys
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from canlayer.transport import TransportError, resolve_transport
from hil.errors import RunError
from hil.run.config import RunConfig
from hil.winch.metrics import PAPER_MPC_STD_CM, PAPER_PID_STD_CM

DURATION_S = 80.0
PROFILES = ("testcase", "benchmark")
VARIANTS = (
    ("PID, dither + dead-band + gain correction", {}),
    ("MPC (winch_controller=mpc), the same corrections", {"winch_controller": "mpc"}),
    ("dither off", {"dither_enable": "0"}),
    ("gain correction off", {"gain_correction_enable": "0"}),
    ("dead-band and gain correction off (linearize_enable=0)", {"linearize_enable": "0"}),
)
SEA_STATES = ((1.0, 7.0, 1), (2.0, 9.0, 2), (3.0, 11.0, 3))
"""The ``--mpc`` table's JONSWAP sea states, ``(Hs m, Tp s, seed)``, mild to rough (why these:
the module docstring)."""
MPC_LIMIT_CM = 1.2  # issue 11: the MPC's tracking error std on the paper's two records [cm]
MPC = {"winch_controller": "mpc"}
JOBS_DEFAULT = 2


@dataclass(frozen=True)
class Reference:
    """A heave record of the ``--mpc`` table."""

    key: str  # in file names
    label: str  # in the table
    profile: str
    profile_args: dict[str, float] = field(default_factory=dict)
    seed: int = 0

    @property
    def paper(self) -> bool:
        """One of the paper's two records (it has their figures, and the 1.2 cm verdict)."""
        return self.profile in PAPER_MPC_STD_CM


def references() -> list[Reference]:
    """The test case, the benchmark-like record, then ``SEA_STATES``."""
    refs = [Reference("testcase", "test case", "testcase"),
            Reference("benchmark", "benchmark-like", "benchmark")]
    for hs, tp, seed in SEA_STATES:
        refs.append(Reference(f"jonswap_hs{hs:g}_tp{tp:g}_seed{seed}",
                              f"JONSWAP Hs {hs:g} m, Tp {tp:g} s, seed {seed}", "jonswap",
                              {"hs_m": hs, "tp_s": tp}, seed))
    return refs


@dataclass(frozen=True)
class Job:
    """One run: its folder's name under ``--out``, the reference and the ``--set`` values."""

    name: str
    profile: str
    profile_args: dict[str, float]
    seed: int
    sets: dict[str, str]
    duration_s: float


@dataclass(frozen=True)
class Result:
    std_cm: float | None  # None: the run failed or has no metric
    max_line_speed_m_s: float | None
    error: str | None  # why there is no valid metric


def run_job(job: Job, out: str, transport: str) -> Result:
    """One lockstep run into ``OUT/<name>/``, its progress lines into ``OUT/<name>.log``.
    A run that fails, or ends in another state than RUN (its metric counts RUN ticks only),
    has no valid metric: ``error`` says why."""
    from hil.run.runner import run

    rundir = Path(out) / job.name
    rundir.parent.mkdir(parents=True, exist_ok=True)
    cfg = RunConfig(target="winch", profile=job.profile, profile_args=dict(job.profile_args),
                    seed=job.seed, duration_s=job.duration_s, transport=transport,
                    sets=dict(job.sets), out=str(rundir), plot=True)
    with _stderr_to(Path(out) / f"{job.name}.log"):
        try:
            m = run(cfg)
        except RunError as exc:
            return Result(None, None, str(exc))
    if m["final_state"] != "RUN" or m["track_err_std_cm"] is None:
        dtcs = ", ".join(d["dtc"] for d in m.get("dtcs", [])) or "no DTC"
        return Result(None, m.get("max_line_speed_m_s"),
                      f"ended in {m['final_state']} ({dtcs})")
    return Result(m["track_err_std_cm"], m["max_line_speed_m_s"], None)


@contextlib.contextmanager
def _stderr_to(path: Path) -> Iterator[None]:
    """This process's stderr, file descriptor 2 included (a unix run's node processes inherit
    it), into ``path`` for the block."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(path, "w") as log, contextlib.redirect_stderr(log):
            os.dup2(log.fileno(), 2)
            try:
                yield
            finally:
                log.flush()
                os.dup2(saved, 2)
    finally:
        os.close(saved)


def _ignore_sigint() -> None:
    """A worker between runs leaves Ctrl-C to the parent (a run handles its own)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_all(jobs: Sequence[Job], out: str, transport: str, n_jobs: int) -> dict[str, Result]:
    """Every job, ``n_jobs`` at a time (1: in this process), one stderr line per finished run."""
    results: dict[str, Result] = {}
    print(f"{len(jobs)} runs of {jobs[0].duration_s:g} s, {n_jobs} at a time, into {out}/",
          file=sys.stderr, flush=True)

    def done(job: Job, r: Result) -> None:
        results[job.name] = r
        what = f"{r.std_cm:.2f} cm" if r.std_cm is not None else f"FAILED: {r.error}"
        speed = ("" if r.max_line_speed_m_s is None
                 else f", max line speed {r.max_line_speed_m_s:.2f} m/s")
        print(f"  [{len(results)}/{len(jobs)}] {job.name}: {what}{speed} ({out}/{job.name}/)",
              file=sys.stderr, flush=True)

    if n_jobs == 1:
        for job in jobs:
            done(job, run_job(job, out, transport))
        return results
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter per worker, no fork
    with ProcessPoolExecutor(n_jobs, mp_context=ctx, initializer=_ignore_sigint) as pool:
        futures = {pool.submit(run_job, job, out, transport): job for job in jobs}
        try:
            for f in as_completed(futures):
                done(futures[f], f.result())
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return results


# ---------------------------------------------------------------- the --mpc table


@dataclass(frozen=True)
class Row:
    reference: Reference
    pid_cm: float | None
    mpc_cm: float | None


def verdicts(pid_cm: float | None, mpc_cm: float | None,
             paper: bool) -> tuple[bool | None, bool]:
    """``(MPC <= 1.2 cm, MPC < PID)`` for one row; the first is None off the paper's two
    records (no such target there). A row missing a metric (a failed run) fails both."""
    if pid_cm is None or mpc_cm is None:
        return (False if paper else None), False
    return (mpc_cm <= MPC_LIMIT_CM if paper else None), mpc_cm < pid_cm


def row_passes(row: Row) -> bool:
    within, beats = verdicts(row.pid_cm, row.mpc_cm, row.reference.paper)
    return within is not False and beats


def _cm(x: float | None) -> str:
    return "failed" if x is None else f"{x:.2f}"


def _verdict(v: bool | None) -> str:
    return "-" if v is None else ("pass" if v else "FAIL")


def mpc_table(rows: Iterable[Row]) -> list[str]:
    """The ``--mpc`` table's Markdown lines."""
    lines = [f"| reference ({DURATION_S:g} s, std from 10 s) | PID std, cm | MPC std, cm | "
             f"MPC/PID | paper PID / MPC, cm | MPC <= {MPC_LIMIT_CM:g} cm | MPC < PID |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        ref = r.reference
        ratio = ("-" if r.pid_cm is None or r.mpc_cm is None or r.pid_cm == 0
                 else f"{r.mpc_cm / r.pid_cm:.2f}")
        paper = (f"{PAPER_PID_STD_CM[ref.profile]:.2f} / {PAPER_MPC_STD_CM[ref.profile]:.2f}"
                 if ref.paper else "-")
        within, beats = verdicts(r.pid_cm, r.mpc_cm, ref.paper)
        lines.append(f"| {ref.label} | {_cm(r.pid_cm)} | {_cm(r.mpc_cm)} | {ratio} | {paper} | "
                     f"{_verdict(within)} | {_verdict(beats)} |")
    return lines


def _mpc_main(args: argparse.Namespace) -> int:
    refs = references()
    jobs = [Job(f"{ref.key}_{ctrl}", ref.profile, ref.profile_args, ref.seed, sets, DURATION_S)
            for ref in refs for ctrl, sets in (("pid", {}), ("mpc", MPC))]
    res = run_all(jobs, args.out, args.transport, args.jobs)
    rows = [Row(ref, res[f"{ref.key}_pid"].std_cm, res[f"{ref.key}_mpc"].std_cm)
            for ref in refs]
    from hil.winch.plot import plot_compare

    out = Path(args.out)
    for row in rows:
        if row.pid_cm is not None and row.mpc_cm is not None:
            key = row.reference.key
            png = out / f"pid_vs_mpc_{key}.png"
            plot_compare(out / f"{key}_pid", out / f"{key}_mpc", png)
            print(f"  wrote {png}", file=sys.stderr, flush=True)
    print("\n".join(mpc_table(rows)))
    failed = [r.reference.label for r in rows if not row_passes(r)]
    if failed:
        print(f"verdict failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------- the variants table


def _variants_main(args: argparse.Namespace) -> int:
    jobs = [Job(f"{profile}_{i}", profile, {}, 0, dict(sets), DURATION_S)
            for i, (_, sets) in enumerate(VARIANTS) for profile in PROFILES]
    res = run_all(jobs, args.out, args.transport, args.jobs)
    print("| tracking error std, cm (80 s, from 10 s) | test case | benchmark-like |")
    print("|---|---|---|")
    for i, (label, _) in enumerate(VARIANTS):
        cells = " | ".join(_cm(res[f"{p}_{i}"].std_cm) for p in PROFILES)
        print(f"| {label} | {cells} |")
    print(f"| paper, PID (experiment) | {PAPER_PID_STD_CM['testcase']:.2f} | "
          f"{PAPER_PID_STD_CM['benchmark']:.2f} |")
    print(f"| paper, MPC (experiment) | {PAPER_MPC_STD_CM['testcase']:.2f} | "
          f"{PAPER_MPC_STD_CM['benchmark']:.2f} |")
    return 0 if all(r.error is None for r in res.values()) else 1


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"a whole number of runs >= 1 expected, got {text!r}")
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mpc", action="store_true",
                    help="PID against MPC on every reference (the JONSWAP sea states too), with "
                         "verdicts and a PID | MPC plot per reference; exit 1 if a verdict fails")
    ap.add_argument("--jobs", type=_positive_int, default=JOBS_DEFAULT,
                    help=f"runs at once, each in a process (default {JOBS_DEFAULT})")
    ap.add_argument("--transport", default="virtual")
    ap.add_argument("--out", default="out/winch_table")
    args = ap.parse_args(argv)
    try:
        bus = resolve_transport(args.transport, None)  # a bad name: one line, before a run
        if bus.channel and args.jobs > 1:  # socketcan's vcan0: one bus for every run
            raise RunError(f"--transport {args.transport} puts every run on {bus.channel}: "
                           "two at once would share it (--jobs 1, or virtual or unix)")
        return _mpc_main(args) if args.mpc else _variants_main(args)
    except (RunError, TransportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
