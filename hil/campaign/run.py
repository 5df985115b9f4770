"""``hil campaign run FILE --out DIR``: every scenario of a campaign, isolated and in parallel,
judged by its verdicts, with results.jsonl (as they finish), results.json and junit.xml.

Each scenario runs as ``python -m hil.campaign.worker DIR/scenarios/<name>`` (a process of its
own, in a session of its own, with ``PR_SET_PDEATHSIG``: it dies with the thread that started
it), so its bus is its own (the virtual transport lives in that process; a Unix-transport run
gets the channel ``hil-<its pid>``), a crash is that process's exit status, and a hang is ended
by killing its process group (the scenario and its node processes) at its timeout.

Locally, a thread pool of ``--jobs`` threads each drives one such process at a time. With
``--scheduler ADDRESS`` the same function (:func:`scenario_task`) is submitted to a Dask
distributed cluster, one task per scenario; there the scenario's process runs on the worker
(``DIR`` must be a path every worker sees) and the task returns its outcome and metrics.

Ctrl-C or SIGTERM: every running scenario gets SIGTERM (its runner stops its nodes and writes
its partial results), is killed after :data:`STOP_GRACE_S`, the scenarios not started never
start, and results.json and junit.xml are written with the finished ones (exit status 130).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO
from xml.etree import ElementTree as ET

from hil.campaign.model import Campaign, CampaignError, Scenario, VerdictError
from hil.errors import RunInterrupted

POLL_S = 0.2  # a task looks at its scenario's process and at the stop request this often
STOP_GRACE_S = 8.0  # SIGTERM to SIGKILL: the runner's stop (3 s) and its results
RESULT_FILES = ("results.json", "results.jsonl", "junit.xml")
_LOCAL_STOP = threading.Event()


# ------------------------------------------------------------------ one scenario, one process
def _child_setup() -> None:
    """The scenario's process: a session of its own (a terminal's Ctrl-C reaches the campaign
    alone, which stops the scenarios in order); SIGTERM when the thread that started it dies."""
    os.setsid()
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
    except OSError:
        pass


def _killpg(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


def _reason(code: int, stderr: str) -> str:
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"the scenario's process died ({name})" + (f": {lines[-1]}" if lines else "")
    if errors:
        return errors[-1][len("error:"):].strip()
    if lines:
        return f"crashed (exit status {code}): {lines[-1]}"
    return f"crashed (exit status {code})"


def run_scenario_process(spec: dict, should_stop: Any = None) -> dict:
    """Run one scenario (``spec``: name, config, out_dir, timeout_s, pythonpath) in a process of
    its own; its outcome: ``exit`` (None: killed), ``timed_out``, ``interrupted``, ``reason``,
    ``metrics`` (metrics.json, None if none), ``duration_s``, ``host``."""
    out = Path(spec["out_dir"])
    t0 = time.monotonic()
    outcome: dict[str, Any] = {"name": spec["name"], "exit": None, "timed_out": False,
                               "interrupted": False, "reason": None, "metrics": None,
                               "duration_s": 0.0, "host": socket.gethostname()}
    if should_stop is not None and should_stop():
        outcome.update(interrupted=True, reason="interrupted before it started")
        return outcome
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.json").write_text(json.dumps(spec, indent=2) + "\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (spec.get("pythonpath"),
                                                    env.get("PYTHONPATH")) if p)
    with open(out / "stderr.log", "wb") as err:
        p = subprocess.Popen([sys.executable, "-m", "hil.campaign.worker", str(out)],
                             stdin=subprocess.DEVNULL, stdout=err, stderr=err, env=env,
                             preexec_fn=_child_setup)
        deadline = t0 + spec["timeout_s"]
        try:
            while True:
                try:
                    p.wait(timeout=POLL_S)
                    break
                except subprocess.TimeoutExpired:
                    pass
                if time.monotonic() > deadline:
                    _killpg(p.pid, signal.SIGKILL)
                    p.wait()
                    outcome["timed_out"] = True
                    break
                if should_stop is not None and should_stop():
                    _killpg(p.pid, signal.SIGTERM)
                    try:
                        p.wait(timeout=STOP_GRACE_S)
                    except subprocess.TimeoutExpired:
                        _killpg(p.pid, signal.SIGKILL)
                        p.wait()
                    outcome["interrupted"] = True
                    break
        finally:
            if p.poll() is None:  # this thread is being unwound: leave nothing behind
                _killpg(p.pid, signal.SIGKILL)
                p.wait()
            _killpg(p.pid, signal.SIGKILL)  # a node process its scenario left in its group
    outcome["duration_s"] = round(time.monotonic() - t0, 3)
    outcome["exit"] = p.returncode
    stderr = (out / "stderr.log").read_text(errors="replace")
    if outcome["timed_out"]:
        outcome["reason"] = f"timed out after {spec['timeout_s']:g} s"
    elif outcome["interrupted"] or p.returncode == 130:
        outcome["interrupted"] = True
        outcome["reason"] = "interrupted"
    elif p.returncode != 0:
        outcome["reason"] = _reason(p.returncode, stderr)
    with contextlib.suppress(OSError, ValueError):
        outcome["metrics"] = json.loads((out / "metrics.json").read_text())
    return outcome


def scenario_task(spec: dict) -> dict:
    """The Dask task: :func:`run_scenario_process` on the worker, stopped when the campaign
    sets the distributed Event ``spec["stop_event"]``."""
    should_stop = None
    if spec.get("stop_event"):
        from distributed import Event

        event = Event(spec["stop_event"])
        last = {"t": 0.0, "set": False}

        def should_stop() -> bool:  # one round trip to the scheduler a second at most
            now = time.monotonic()
            if not last["set"] and now - last["t"] >= 1.0:
                last["t"] = now
                last["set"] = event.is_set()
            return last["set"]

    return run_scenario_process(spec, should_stop)


# ------------------------------------------------------------------ verdicts
def judge(camp: Campaign, s: Scenario, outcome: dict, out_rel: str) -> dict:
    """results.json's record of a finished scenario."""
    metrics = outcome.get("metrics")
    rec: dict[str, Any] = {
        "name": s.name, "group": s.group, "target": s.target, "params": s.params(),
        "tolerances": dict(s.tolerances), "status": "error", "reason": outcome.get("reason"),
        "verdicts": [], "metrics": metrics, "out_dir": out_rel,
        "duration_s": outcome.get("duration_s", 0.0)}
    if outcome.get("exit") != 0 or outcome.get("timed_out"):
        rec["reason"] = rec["reason"] or "failed"
        return rec
    if metrics is None:
        rec["reason"] = "the run wrote no metrics.json"
        return rec
    for v in s.verdicts:
        try:
            rec["verdicts"].append(v.check(metrics))
        except VerdictError as exc:
            rec["reason"] = f"{camp.file}: scenario {s.name!r}: verdict {v.expr!r}: {exc}"
            return rec
    bad = [v for v in rec["verdicts"] if not v["ok"]]
    rec["status"] = "failed" if bad else "passed"
    rec["reason"] = "; ".join(f"{v['expr']}: value {v['value']!r}, limit {v['limit']!r}"
                              for v in bad) or None
    return rec


# ------------------------------------------------------------------ reports
def totals(records: list[dict]) -> dict:
    st = [r["status"] for r in records]
    return {"scenarios": len(st), "passed": st.count("passed"), "failed": st.count("failed"),
            "errors": st.count("error")}


def write_junit(path: Path, results: dict) -> None:
    """One testsuite, one testcase per scenario (classname: its group)."""
    t = results["totals"]
    counts = {"tests": str(t["scenarios"]), "failures": str(t["failed"]),
              "errors": str(t["errors"])}
    time_s = f"{results['duration_s']:.3f}"
    root = ET.Element("testsuites", name=results["campaign"], time=time_s, **counts)
    suite = ET.SubElement(root, "testsuite", name=results["campaign"], skipped="0",
                          time=time_s, timestamp=results["started"],
                          hostname=socket.gethostname(), file=results["file"], **counts)
    props = ET.SubElement(suite, "properties")
    for k in ("file", "jobs", "scheduler"):
        ET.SubElement(props, "property", name=k, value=str(results[k]))
    for r in results["scenarios"]:
        tc = ET.SubElement(suite, "testcase", classname=r["group"], name=r["name"],
                           time=f"{r['duration_s']:.3f}")
        if r["status"] == "failed":
            el = ET.SubElement(tc, "failure", message=r["reason"] or "", type="verdict")
            el.text = "\n".join(f"{v['expr']}: value {v['value']!r}, limit {v['limit']!r}"
                                for v in r["verdicts"] if not v["ok"])
        elif r["status"] == "error":
            kind = "timeout" if (r["reason"] or "").startswith("timed out") else "error"
            el = ET.SubElement(tc, "error", message=r["reason"] or "", type=kind)
            el.text = f"{r['reason']}\nresults in {r['out_dir']}/ (stderr.log)"
        ET.SubElement(tc, "system-out").text = f"results in {r['out_dir']}/"
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def dir_names(camp: Campaign) -> dict[str, str]:
    """Each scenario's folder under scenarios/: its name, with characters a path should not
    hold (``/`` of ``friction-drift:1.5/30@10``) as ``_``; unique."""
    out: dict[str, str] = {}
    used: set[str] = set()
    for s in camp.scenarios:
        base = re.sub(r"[^A-Za-z0-9_.,=+#@:\[\]-]", "_", s.name)
        d, k = base, 2
        while d in used:
            d, k = f"{base}~{k}", k + 1
        used.add(d)
        out[s.name] = d
    return out


class Progress:
    """``[ 12/60] 11 passed 1 failed 0 errors  NAME ...`` on stderr: one line each (a bar
    redrawn with ``\\r`` on a terminal)."""

    def __init__(self, total: int, stream: TextIO) -> None:
        self.total, self.stream, self.done = total, stream, 0
        self.counts = {"passed": 0, "failed": 0, "error": 0}
        self.tty = stream.isatty()

    def update(self, rec: dict) -> None:
        self.done += 1
        self.counts[rec["status"]] += 1
        c, w = self.counts, len(str(self.total))
        head = (f"[{self.done:>{w}}/{self.total}] {c['passed']} passed {c['failed']} failed "
                f"{c['error']} errors")
        tail = f"  {rec['name']} {rec['status']} ({rec['duration_s']:.1f} s)"
        if rec["status"] != "passed":
            tail += f": {rec['reason']}"
        if self.tty:
            cols = shutil.get_terminal_size((100, 24)).columns
            n = 20
            fill = round(n * self.done / max(self.total, 1))
            line = f"{'#' * fill}{'.' * (n - fill)} {head}{tail}"
            if rec["status"] != "passed":  # keep failures on the screen
                self.stream.write(f"\r\033[K{head}{tail}\n")
            self.stream.write(f"\r\033[K{line[:cols - 1]}")
        else:
            self.stream.write(head + tail + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and self.done:
            self.stream.write("\n")
            self.stream.flush()


# ------------------------------------------------------------------ the campaign
def _prepare_out(out: Path) -> None:
    if not str(out).strip():
        raise CampaignError("bad --out '': an output directory expected")
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name in RESULT_FILES:
            (out / name).unlink(missing_ok=True)
        if (out / "scenarios").is_dir() and not (out / "scenarios").is_symlink():
            shutil.rmtree(out / "scenarios")
        (out / "scenarios").mkdir()
    except OSError as exc:
        raise CampaignError(f"cannot use output directory {out}: {exc.strerror or exc}") \
            from None


def _run_local(specs: list[dict], jobs: int, done: Any) -> None:
    _LOCAL_STOP.clear()
    ex = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="scenario")
    futs = {ex.submit(run_scenario_process, spec, _LOCAL_STOP.is_set): spec for spec in specs}
    seen: set = set()
    try:
        for f in as_completed(futs):
            seen.add(f)
            done(futs[f], f.result())
    except KeyboardInterrupt:
        _hold_signals()
        _LOCAL_STOP.set()
        for f in futs:
            f.cancel()
        ex.shutdown(wait=True)
        for f in futs:  # those that finished meanwhile count
            if f not in seen and not f.cancelled() and f.exception() is None:
                done(futs[f], f.result())
        raise
    ex.shutdown(wait=True)


def _run_dask(specs: list[dict], scheduler: str, done: Any) -> int:
    try:
        from distributed import Client, Event, as_completed, wait
    except ImportError:
        raise CampaignError("--scheduler needs the dask distributed package: pip install "
                            "'hil-bench[campaign]'") from None
    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise CampaignError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
    stop_name = f"hil-campaign-stop-{uuid.uuid4().hex}"
    try:
        threads = sum(client.nthreads().values())
        for spec in specs:
            spec["stop_event"] = stop_name
        futs = {client.submit(scenario_task, spec, key=f"hil-scenario-{uuid.uuid4().hex}",
                              pure=False): spec for spec in specs}
        seen: set = set()

        def collect(f: Any) -> None:
            seen.add(f)
            try:
                outcome = f.result()
            except Exception as exc:  # noqa: BLE001 - a lost worker, a task that raised
                outcome = {"exit": None, "reason": f"dask: {type(exc).__name__}: {exc}",
                           "duration_s": 0.0, "metrics": None}
            done(futs[f], outcome)

        try:
            for f in as_completed(list(futs)):
                collect(f)
        except KeyboardInterrupt:
            _hold_signals()
            Event(stop_name, client=client).set()
            wait(list(futs), timeout=STOP_GRACE_S + 5.0)
            for f in futs:
                if f not in seen and f.done():
                    collect(f)
            client.cancel(list(futs))
            raise
        return threads
    finally:
        with contextlib.suppress(Exception):
            client.close()


def _hold_signals() -> None:
    """Stopping: a second Ctrl-C must not cut the clean-up short."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


def scenario_spec(s: Scenario, out_dir: Path, timeout_s: float | None = None) -> dict:
    """What :func:`run_scenario_process` runs: the scenario's configuration into ``out_dir``
    (resolved), this checkout on the worker's PYTHONPATH, the timeout (``timeout_s``, else the
    scenario's own, else its default)."""
    import hil

    sdir = Path(out_dir).resolve()
    return {"name": s.name, "config": asdict(s.run_config(str(sdir))), "out_dir": str(sdir),
            "pythonpath": str(Path(hil.__file__).resolve().parents[1]),
            "replay": s.replay_spec(),
            "timeout_s": timeout_s or s.timeout_s or s.default_timeout_s()}


def run_campaign(camp: Campaign, out: Path, jobs: int, scheduler: str | None = None,
                 timeout_s: float | None = None, stream: TextIO = sys.stderr) -> dict:
    """Run every scenario; write the reports; return results.json's content (RunInterrupted
    after writing them, if interrupted)."""
    _prepare_out(out)
    dirs = dir_names(camp)
    by_name = {s.name: s for s in camp.scenarios}
    specs = [scenario_spec(s, out / "scenarios" / dirs[s.name], timeout_s)
             for s in camp.scenarios]
    started = datetime.now(UTC).isoformat(timespec="seconds")
    t0 = time.monotonic()
    records: dict[str, dict] = {}
    progress = Progress(len(specs), stream)
    interrupted = False
    with open(out / "results.jsonl", "w") as jsonl:
        def done(spec: dict, outcome: dict) -> None:
            if outcome.get("interrupted"):
                return
            s = by_name[spec["name"]]
            rec = judge(camp, s, outcome, f"scenarios/{dirs[s.name]}")
            records[s.name] = rec
            jsonl.write(json.dumps(rec) + "\n")
            jsonl.flush()
            progress.update(rec)

        try:
            if scheduler:
                jobs = _run_dask(specs, scheduler, done)
            else:
                _run_local(specs, jobs, done)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            progress.close()
    scenarios = [records[s.name] for s in camp.scenarios if s.name in records]
    results = {"campaign": camp.name, "file": camp.file, "started": started,
               "duration_s": round(time.monotonic() - t0, 3), "jobs": jobs,
               "scheduler": scheduler, "planned": len(specs), "interrupted": interrupted,
               "totals": totals(scenarios), "scenarios": scenarios}
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    write_junit(out / "junit.xml", results)
    if interrupted:
        print_summary(results, out, sys.stdout)
        raise RunInterrupted(f"interrupted; {len(scenarios)} of {len(specs)} scenarios "
                             f"finished, their results in {out}/ (results.json, junit.xml)")
    return results


def print_summary(results: dict, out: Path, stream: TextIO) -> None:
    """Per scenario its status and wall time, then the totals and the campaign's wall time."""
    rows = results["scenarios"]
    w = max([len(r["name"]) for r in rows] + [8])
    print(f"{'scenario':{w}s}  {'status':7s} {'time_s':>7s}  reason", file=stream)
    for r in rows:
        print(f"{r['name']:{w}s}  {r['status']:7s} {r['duration_s']:7.2f}  {r['reason'] or ''}",
              file=stream)
    t = results["totals"]
    busy = sum(r["duration_s"] for r in rows)
    where = (f"on {results['scheduler']} ({results['jobs']} worker threads)"
             if results["scheduler"] else f"with --jobs {results['jobs']}")
    print(f"campaign {results['campaign']}: {t['scenarios']} scenarios, {t['passed']} passed, "
          f"{t['failed']} failed, {t['errors']} errors; wall time {results['duration_s']:.1f} s "
          f"{where} (scenario times add up to {busy:.1f} s)", file=stream)
    print(f"results in {out}/ (results.json, results.jsonl, junit.xml, scenarios/)",
          file=stream)
