"""The campaign's HTML report (``hil.campaign.html.write_html``, ``hil campaign report DIR``)
on a synthetic results.json: three real 0.3 s runs, a failed scenario whose run left no plot
and a crashed one without outputs. The page is checked by parsing it (html.parser): one summary
row per scenario with its status, every image a PNG on disk, distribution plots for the group
of three, every string escaped; and by a headless browser if this host has one."""

from __future__ import annotations

import copy
import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from hil.campaign.html import ReportError, check_results, write_html
from hil.cli import main as hil_main
from hil.run.config import RunConfig
from hil.run.runner import run

NASTY = '<script>alert("x")</script> & \'q\''


class Page(HTMLParser):
    """What the tests look at: the summary table's rows (cells and classes), images, sections,
    every start tag."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.tags: list[str] = []
        self.rows: list[list[tuple[str, str]]] = []  # summary tbody: (class, text) per cell
        self.imgs: list[dict[str, str | None]] = []
        self.sections: dict[str, str] = {}  # id -> its text
        self._in_summary = self._in_tbody = False
        self._cell: list | None = None
        self._section: str | None = None
        self._depth = 0

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        self.tags.append(tag)
        if tag == "table" and a.get("id") == "summary":
            self._in_summary = True
        if self._in_summary and tag == "tbody":
            self._in_tbody = True
        if self._in_tbody and tag == "tr":
            self.rows.append([])
        if self._in_tbody and tag == "td":
            self._cell = [a.get("class") or "", ""]
        if tag == "img":
            self.imgs.append(a)
        if tag == "section" and a.get("id"):
            self._section = a["id"]
            self.sections[self._section] = ""

    def handle_endtag(self, tag: str) -> None:
        if tag == "td" and self._cell is not None:
            self.rows[-1].append((self._cell[0], self._cell[1].strip()))
            self._cell = None
        if tag == "tbody":
            self._in_tbody = False
        if tag == "table":
            self._in_summary = False
        if tag == "section":
            self._section = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell[1] += data
        if self._section is not None:
            self.sections[self._section] += data


def _parse(path: Path) -> Page:
    p = Page()
    p.feed(path.read_text(encoding="utf-8"))
    p.close()
    return p


def _verdict(key: str, op: str, limit: float, value: float) -> dict:
    ok = value <= limit if op == "<=" else value >= limit
    return {"expr": f"{key} {op} {limit}", "key": key, "op": op, "limit": limit, "value": value,
            "ok": ok}


def _scenario(name: str, group: str, status: str, metrics: dict | None, verdicts: list,
              reason: str | None = None, seed: int = 0) -> dict:
    return {"name": name, "group": group, "target": "etb",
            "params": {"profile": "step", "duration_s": 0.3, "seed": seed,
                       "sets": {"pos_i_enable": 1}, "plant": {}, "faults": []},
            "tolerances": {"bus_load_pct": 60.0}, "status": status, "reason": reason,
            "verdicts": verdicts, "metrics": metrics, "out_dir": f"scenarios/{name}",
            "duration_s": 1.25}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("campaign") / "c"
    scenarios = []
    for i in range(3):
        name = f"step_seed{i}"
        m = run(RunConfig(target="etb", profile="step", duration_s=0.3, seed=i,
                          transport="virtual", out=str(d / "scenarios" / name)))
        limit = 60.0 if i < 2 else 1.0  # the third one fails its bus-load verdict
        v = [_verdict("bus_load_pct", "<=", limit, m["bus_load_pct"]),
             _verdict("frames_rejected", "<=", 0, m["frames_rejected"])]
        ok = all(x["ok"] for x in v)
        scenarios.append(_scenario(name, "step", "passed" if ok else "failed", m, v,
                                   None if ok else "bus_load_pct <= 1.0", seed=i))
    assert (d / "scenarios" / "step_seed0" / "plot.png").is_file()
    m0 = scenarios[0]["metrics"]
    scenarios.append(_scenario(NASTY, "faults & <b>", "failed", m0,
                               [_verdict("bus_load_pct", "<=", 1.0, m0["bus_load_pct"])],
                               reason=f"verdict {NASTY}"))
    scenarios.append(_scenario("crashed", "faults & <b>", "error", None, [],
                               reason="RunError: the plant stopped at 0.1 s"))
    results = {"campaign": f"nightly {NASTY}", "file": "campaigns/nightly.toml",
               "started": "2025-01-02T03:04:05+00:00", "duration_s": 12.5, "jobs": 2,
               "scheduler": None,
               "totals": {"scenarios": 5, "passed": 2, "failed": 2, "errors": 1},
               "scenarios": scenarios}
    (d / "results.json").write_text(json.dumps(results, indent=1))
    return d


def _results(campaign: Path) -> dict:
    return json.loads((campaign / "results.json").read_text())


def test_report_has_one_row_per_scenario_with_its_status(campaign: Path) -> None:
    results = _results(campaign)
    path = write_html(results, campaign)
    assert path == campaign / "report.html"
    page = _parse(path)
    rows = page.rows
    assert len(rows) == len(results["scenarios"])
    for row, s in zip(rows, results["scenarios"], strict=True):
        name, group, target, status, reason, dur = row
        assert name[1] == s["name"] and group[1] == s["group"] and target[1] == "etb"
        assert status[1] == s["status"] and s["status"] in status[0].split()  # its colour
        assert reason[1] == (s["reason"] or "")
        assert float(dur[1]) == pytest.approx(s["duration_s"], abs=0.01)
    # each scenario's section: its verdicts and its plot, or "no plot"
    for i, s in enumerate(results["scenarios"]):
        text = page.sections[f"s{i}"]
        for v in s["verdicts"]:
            assert v["expr"] in text
        has_plot = (campaign / s["out_dir"] / "plot.png").is_file()
        assert ("no plot" in text) == (not has_plot)
    assert "no plot" in page.sections["s4"] and "no plot" in page.sections["s3"]


def test_every_image_is_a_png_beside_the_report(campaign: Path) -> None:
    path = write_html(_results(campaign), campaign)
    page = _parse(path)
    srcs = [img["src"] for img in page.imgs]
    assert srcs, "no image"
    for src in srcs:
        assert src and "://" not in src and not src.startswith("/")  # relative links only
        f = campaign / src
        assert f.is_file(), src
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", src
    plots = [s for s in srcs if s.endswith("/plot.png")]
    assert sorted(plots) == [f"scenarios/step_seed{i}/plot.png" for i in range(3)]
    dist = [img["src"] for img in page.imgs if img.get("class") == "dist"]
    assert dist and all(s.startswith("report_files/dist-00-step-") for s in dist)
    assert not [s for s in srcs if "faults" in s]  # a group of two: no distributions


def test_the_html_escapes_every_string(campaign: Path) -> None:
    path = write_html(_results(campaign), campaign)
    text = path.read_text()
    assert "<script" not in text and "<b>" not in text
    assert "&lt;script&gt;" in text
    page = _parse(path)
    assert "script" not in page.tags and "b" not in page.tags
    assert page.rows[3][0][1] == NASTY  # and it reads back as written


def test_distribution_plots_only_for_groups_of_three(campaign: Path, tmp_path: Path) -> None:
    from hil.campaign.html import group_distributions

    results = _results(campaign)
    step = [s for s in results["scenarios"] if s["group"] == "step"]
    names, constant = group_distributions(step, "step", tmp_path, 0)
    assert names and all((tmp_path / n).is_file() for n in names)
    assert "frames_rejected" not in constant  # a verdict's metric is drawn, constant or not
    assert constant.get("settling_band_pct") == 2.0  # the same in every run: listed
    # a report of the two-scenario group alone has none
    faults = copy.deepcopy(results)
    faults["scenarios"] = [s for s in results["scenarios"] if s["group"] != "step"]
    out = tmp_path / "f"
    out.mkdir()
    page = _parse(write_html(faults, out, results_dir=campaign))
    assert not [i for i in page.imgs if i.get("class") == "dist"]
    assert not list((out / "report_files").glob("*.png"))


def test_report_command_rewrites_and_removes_stale_plots(
        campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    files = campaign / "report_files"
    files.mkdir(exist_ok=True)
    (files / "dist-99-old-1.png").write_bytes(b"old")
    assert hil_main(["campaign", "report", str(campaign)]) == 0
    out = capsys.readouterr().out
    assert f"wrote {campaign / 'report.html'}" in out and "5 scenarios" in out
    assert not (files / "dist-99-old-1.png").exists()
    assert (campaign / "report.html").stat().st_size > 1000


def _one_error(capsys: pytest.CaptureFixture[str], d: Path, needle: str) -> None:
    status = hil_main(["campaign", "report", str(d)])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert status == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err


def test_report_command_errors(campaign: Path, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    _one_error(capsys, tmp_path / "nowhere", "no such directory")
    d = tmp_path / "d"
    d.mkdir()
    _one_error(capsys, d, f"no {d / 'results.json'}")
    (d / "results.json").write_text('{"campaign": "x",\n "file": }')
    _one_error(capsys, d, "malformed JSON: Expecting value (line 2, column 10)")
    good = _results(campaign)
    for mutate, needle in [
            (lambda r: r.pop("totals"), "missing key 'totals'"),
            (lambda r: r["totals"].pop("errors"), "totals: missing key 'errors'"),
            (lambda r: r["scenarios"][1].pop("status"), "scenarios[1]: missing key 'status'"),
            (lambda r: r["scenarios"][2]["verdicts"][0].pop("limit"),
             "scenarios[2] (step_seed2).verdicts[0]: missing key 'limit'"),
            (lambda r: r["scenarios"][0].update(status="maybe"), "'maybe' is not one of"),
            (lambda r: r["scenarios"][0].update(metrics=[1]), "metrics: an object or null"),
            (lambda r: r.update(jobs="2"), "jobs: an integer expected, got str"),
            (lambda r: r.update(scenarios={}), "scenarios: a list expected")]:
        r = copy.deepcopy(good)
        mutate(r)
        (d / "results.json").write_text(json.dumps(r))
        _one_error(capsys, d, needle)
        with pytest.raises(ReportError):
            check_results(r)
    (d / "results.json").write_text("[]")
    _one_error(capsys, d, "an object expected at the top")


BROWSERS = ("chromium", "chromium-browser", "google-chrome", "firefox")


def test_a_headless_browser_renders_the_report(campaign: Path, tmp_path: Path) -> None:
    browser = next((b for b in BROWSERS if shutil.which(b)), None)
    if browser is None:
        pytest.skip("no headless browser on this host (chromium, firefox)")
    path = write_html(_results(campaign), campaign)
    if "firefox" in browser:
        shot = tmp_path / "shot.png"
        r = subprocess.run([browser, "--headless", "--screenshot", str(shot), path.as_uri()],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and shot.is_file(), r.stderr
        return
    r = subprocess.run([browser, "--headless", "--disable-gpu", "--no-sandbox", "--dump-dom",
                        path.as_uri()], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert 'id="summary"' in r.stdout and "step_seed2" in r.stdout


def test_an_interrupted_campaign_says_so_at_the_top(campaign: Path) -> None:
    results = {**_results(campaign), "interrupted": True, "planned": 9}
    page = write_html(results, campaign).read_text()
    assert "interrupted: 5 of 9 scenarios finished" in page
    assert "interrupted" not in write_html(_results(campaign), campaign).read_text()
