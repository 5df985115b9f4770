"""``hil campaign run`` as a user runs it: every outcome (passed, a failed bound, a crash, a
child killed, a hang, a verdict on an unknown metric) with the rest completing; the reports
(results.json's schema, junit.xml against a JUnit XSD, read back with junitparser);
--jobs 1 against --jobs 2; Ctrl-C mid-campaign; a Dask cluster. Scenarios are 0.5 s long."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
from clihelp import REPO, children_of, env, gone, hil, start_hil

FAULTS = REPO / "tests" / "data" / "campaign_faults.toml"
XSD = REPO / "tests" / "data" / "junit.xsd"
HOOK = {"HIL_CAMPAIGN_TEST_HOOK": "crash=crash,hang=hang,die=die"}
# metrics.json keys measured on the wall clock or the host, and the bus channel (each run has
# its own, hil-<pid>); the rest is simulated, bit-exact
HOST_KEYS = ("realtime_factor", "peak_rss", "_us", "wall", "rt_means", "channel")

SCENARIO_KEYS = {"name", "group", "target", "params", "tolerances", "status", "reason",
                 "verdicts", "metrics", "out_dir", "duration_s"}


def simulated(metrics: dict | None) -> dict | None:
    if metrics is None:
        return None
    return {k: v for k, v in metrics.items() if not any(h in k for h in HOST_KEYS)}


def comparable(results: dict) -> list[dict]:
    return [{**{k: v for k, v in r.items() if k != "duration_s"},
             "metrics": simulated(r["metrics"])} for r in results["scenarios"]]


@pytest.fixture(scope="module")
def faults_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    tmp = tmp_path_factory.mktemp("campaign")
    out = tmp / "out"
    r = hil("campaign", "run", str(FAULTS), "--out", str(out), "--jobs", "2",
            env=env(tmp, **HOOK), timeout=180)
    return out, r


def test_every_outcome_gets_its_status_and_reason(faults_run) -> None:
    out, r = faults_run
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    res = json.loads((out / "results.json").read_text())
    by = {s["name"]: s for s in res["scenarios"]}
    assert [s["name"] for s in res["scenarios"]] == ["ok", "bound", "crash", "hang",
                                                     "no_metric", "die"]  # file order
    assert by["ok"]["status"] == "passed" and by["ok"]["reason"] is None
    assert all(v["ok"] for v in by["ok"]["verdicts"]) and len(by["ok"]["verdicts"]) == 3
    b = by["bound"]
    assert b["status"] == "failed"
    bad = [v for v in b["verdicts"] if not v["ok"]]
    assert [(v["key"], v["op"], v["limit"]) for v in bad] == [("rise_time_ms", "<=", 10)]
    assert b["reason"] == f"rise_time_ms <= 10: value {bad[0]['value']!r}, limit 10"
    assert bad[0]["value"] > 30
    assert by["crash"]["status"] == "error"
    assert "RuntimeError: test hook: scenario crash crashed" in by["crash"]["reason"]
    assert by["die"]["status"] == "error" and "died (SIGKILL)" in by["die"]["reason"]
    assert by["hang"] == {**by["hang"], "status": "error", "reason": "timed out after 4 s"}
    assert by["no_metric"]["status"] == "error"
    assert "verdict 'no_such_metric < 1': no metric 'no_such_metric'" in by["no_metric"][
        "reason"] and "scenario 'no_metric'" in by["no_metric"]["reason"]
    # schema
    assert set(res) == {"campaign", "file", "started", "duration_s", "jobs", "scheduler",
                        "planned", "interrupted", "totals", "scenarios"}
    assert (res["campaign"], res["jobs"], res["scheduler"]) == ("faults", 2, None)
    assert (res["planned"], res["interrupted"]) == (6, False)
    assert res["totals"] == {"scenarios": 6, "passed": 1, "failed": 1, "errors": 4}
    for s in res["scenarios"]:
        assert set(s) == SCENARIO_KEYS
        assert set(s["params"]) == {"profile", "duration_s", "seed", "sets", "plant", "faults"}
        assert s["out_dir"] == f"scenarios/{s['name']}" and (out / s["out_dir"]).is_dir()
    assert (out / "scenarios" / "ok" / "metrics.json").exists()
    lines = (out / "results.jsonl").read_text().splitlines()
    assert sorted(json.loads(ln)["name"] for ln in lines) == sorted(by)
    assert "[6/6] 1 passed 1 failed 4 errors" in r.stderr
    assert "wall time" in r.stdout and "ok" in r.stdout


def test_junit_xml_validates_and_reads_back(faults_run) -> None:
    import junitparser
    import xmlschema

    out, _ = faults_run
    xmlschema.XMLSchema(str(XSD)).validate(str(out / "junit.xml"))
    xml = junitparser.JUnitXml.fromfile(str(out / "junit.xml"))
    suites = list(xml)
    assert len(suites) == 1 and suites[0].name == "faults"
    assert (suites[0].tests, suites[0].failures, suites[0].errors) == (6, 1, 4)
    cases = {c.name: c for c in suites[0]}
    assert cases["ok"].is_passed and cases["ok"].classname == "ok"
    (fail,) = cases["bound"].result
    assert isinstance(fail, junitparser.Failure) and "rise_time_ms <= 10" in fail.message
    (err,) = cases["hang"].result
    assert isinstance(err, junitparser.Error) and err.message == "timed out after 4 s"
    assert isinstance(cases["crash"].result[0], junitparser.Error)
    assert cases["hang"].time >= 4.0


def test_jobs_1_and_jobs_2_give_the_same_results(tmp_path: Path) -> None:
    """The shipped throttle campaign's first scenarios, one at a time and two at a time."""
    res = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"j{jobs}"
        r = hil("campaign", "run", str(REPO / "campaigns" / "etb_regression.toml"), "--limit",
                "3", "--out", str(out), "--jobs", jobs, env=env(tmp_path), timeout=180)
        assert r.returncode == 0, r.stdout + r.stderr
        res[jobs] = json.loads((out / "results.json").read_text())
    assert res["1"]["totals"] == res["2"]["totals"] == {"scenarios": 3, "passed": 3,
                                                         "failed": 0, "errors": 0}
    assert comparable(res["1"]) == comparable(res["2"])


def test_sigint_stops_every_run_and_keeps_the_finished_ones(tmp_path: Path) -> None:
    camp = tmp_path / "c.toml"
    camp.write_text('[campaign]\nname = "stop"\n[defaults]\nprofile = "step"\n'
                    'verdicts = ["final_state == \'RUN\'"]\n'
                    '[[scenario]]\nname = "first"\nduration_s = 0.3\n'
                    '[[scenario]]\nname = "long"\nduration_s = 60\n'
                    '[scenario.matrix]\nseed = [1, 2, 3]\n')
    out = tmp_path / "out"
    p = start_hil("campaign", "run", str(camp), "--out", str(out), "--jobs", "1",
                  env=env(tmp_path))
    seen: set[int] = set()
    t_end = time.monotonic() + 60
    jsonl = out / "results.jsonl"
    while time.monotonic() < t_end:
        for k in children_of(p.pid):
            seen.add(k)
            seen.update(children_of(k))
        if jsonl.exists() and jsonl.read_text().count("\n") >= 1 and len(seen) >= 2 \
                and (out / "scenarios" / "long[seed=1]" / "scenario.json").exists():
            break
        assert p.poll() is None, p.communicate()
        time.sleep(0.05)
    time.sleep(0.5)  # the long scenario is under way
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=30)
    assert p.returncode == 130, stderr
    assert "Traceback" not in stderr and "error: interrupted" in stderr
    for k in seen:
        assert gone(k), f"process {k} left behind"
    res = json.loads((out / "results.json").read_text())
    assert [s["name"] for s in res["scenarios"]] == ["first"]
    assert res["scenarios"][0]["status"] == "passed"
    assert res["interrupted"] is True and res["planned"] == 4  # a partial result says so
    assert (out / "junit.xml").exists()
    assert not (out / "scenarios" / "long[seed=2]").exists()  # never started


def test_a_dask_cluster_gives_the_local_verdicts_and_metrics(faults_run, tmp_path: Path,
                                                             monkeypatch) -> None:
    distributed = pytest.importorskip("distributed")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(REPO), os.environ.get(
        "PYTHONPATH", "")]).rstrip(os.pathsep))  # the workers import this checkout's hil
    local_out, _ = faults_run
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        out = tmp_path / "dask"
        r = hil("campaign", "run", str(FAULTS), "--only", "ok", "--only", "bound",
                "--only", "no_metric", "--out", str(out), "--scheduler",
                cluster.scheduler_address, env=env(tmp_path), timeout=180)
    assert r.returncode == 1, r.stdout + r.stderr
    res = json.loads((out / "results.json").read_text())
    assert res["scheduler"].startswith("tcp://127.0.0.1:") and res["jobs"] == 2
    local = {s["name"]: s for s in comparable(json.loads(
        (local_out / "results.json").read_text()))}
    for s in comparable(res):
        assert s == local[s["name"]]
    assert [s["status"] for s in res["scenarios"]] == ["passed", "failed", "error"]
