"""A campaign's HTML report: ``DIR/report.html`` from ``DIR/results.json``.

The page is self-contained (inline style, no script, nothing fetched): a summary table (one row
per scenario, its status coloured), each scenario's verdicts and its run's ``plot.png`` (a
relative link into ``scenarios/<name>/``), and, for each group of three scenarios or more, the
distribution of every numeric metric across them (histograms, the verdicts' limits drawn as
lines) as PNGs in ``DIR/report_files/``. Every string from ``results.json`` is escaped.

``hil campaign report DIR`` (re)writes it; ``check_results`` names what a malformed
``results.json`` lacks.
"""

from __future__ import annotations

import argparse
import html
import json
import math
import os
import re
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any
from urllib.parse import quote

REPORT = "report.html"
FILES_DIR = "report_files"
RESULTS = "results.json"
RESULTS_MAX_BYTES = 256 << 20
MIN_GROUP = 3  # scenarios a group needs for distribution plots
PER_FIGURE = 12  # histograms per PNG (4 rows of 3)
STATUSES = ("passed", "failed", "error")

TOP_KEYS = {"campaign": str, "file": str, "started": str, "duration_s": (int, float),
            "jobs": int, "scheduler": (str, type(None)), "totals": dict, "scenarios": list}
TOTALS_KEYS = ("scenarios", "passed", "failed", "errors")
SCENARIO_KEYS = {"name": str, "group": str, "target": str, "params": dict, "tolerances": dict,
                 "status": str, "reason": (str, type(None)), "verdicts": list,
                 "metrics": (dict, type(None)), "out_dir": str, "duration_s": (int, float)}
VERDICT_KEYS = ("expr", "key", "op", "limit", "value", "ok")
TYPE_NAMES = {str: "a string", int: "an integer", dict: "an object", list: "a list",
              type(None): "null", float: "a number"}


class ReportError(ValueError):
    """results.json is missing, unreadable or does not have the campaign schema (one line)."""


def _type_name(t: type | tuple) -> str:
    ts = t if isinstance(t, tuple) else (t,)
    if set(ts) == {int, float}:
        return "a number"
    return " or ".join(TYPE_NAMES.get(x, x.__name__) for x in ts)


def _need(obj: Mapping, key: str, kind: type | tuple, where: str) -> Any:
    if key not in obj:
        raise ReportError(f"{where}: missing key {key!r}")
    v = obj[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(v, bool) and bool not in kinds or not isinstance(v, kinds):
        raise ReportError(f"{where}.{key}: {_type_name(kind)} expected, got "
                          f"{type(v).__name__}")
    return v


def check_results(results: Any, where: str = RESULTS) -> None:
    """ReportError naming the first missing key or wrong type of ``results`` (the schema of
    ``hil campaign run``'s results.json)."""
    if not isinstance(results, dict):
        raise ReportError(f"{where}: an object expected at the top, got "
                          f"{type(results).__name__}")
    for key, kind in TOP_KEYS.items():
        _need(results, key, kind, where)
    for key in TOTALS_KEYS:
        _need(results["totals"], key, int, f"{where}: totals")
    for i, s in enumerate(results["scenarios"]):
        w = f"{where}: scenarios[{i}]"
        if not isinstance(s, dict):
            raise ReportError(f"{w}: an object expected, got {type(s).__name__}")
        for key, kind in SCENARIO_KEYS.items():
            _need(s, key, kind, w)
        w = f"{where}: scenarios[{i}] ({s['name']})"
        if s["status"] not in STATUSES:
            raise ReportError(f"{w}.status: {s['status']!r} is not one of "
                              f"{', '.join(STATUSES)}")
        for j, v in enumerate(s["verdicts"]):
            if not isinstance(v, dict):
                raise ReportError(f"{w}.verdicts[{j}]: an object expected")
            for key in VERDICT_KEYS:
                if key not in v:
                    raise ReportError(f"{w}.verdicts[{j}]: missing key {key!r}")


def read_results(directory: Path) -> dict:
    """``DIR/results.json``, checked (ReportError: missing, unreadable, not JSON, schema)."""
    if not directory.is_dir():
        raise ReportError(f"campaign directory {directory}: "
                          + ("not a directory" if directory.exists() else "no such directory"))
    path = directory / RESULTS
    try:
        if not path.is_file():
            raise ReportError(f"no {path} (`hil campaign run FILE --out {directory}` writes it)"
                              if not path.exists() else f"{path} is not a regular file")
        if path.stat().st_size > RESULTS_MAX_BYTES:
            raise ReportError(f"{path} is larger than {RESULTS_MAX_BYTES} bytes")
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ReportError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ReportError(f"{path}: not UTF-8 text") from None
    try:
        results = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}: malformed JSON: {exc.msg} (line {exc.lineno}, column "
                          f"{exc.colno})") from None
    except RecursionError:
        raise ReportError(f"{path}: malformed JSON: nested too deeply") from None
    check_results(results, str(path))
    return results


# ------------------------------------------------------------------------------- helpers
def esc(x: Any) -> str:
    """Any value as escaped text: strings as they are, numbers compactly, the rest as JSON."""
    if isinstance(x, str):
        return html.escape(x)
    if isinstance(x, bool) or x is None:
        return html.escape(json.dumps(x))
    if isinstance(x, float):
        return html.escape(f"{x:.6g}")
    if isinstance(x, int):
        return html.escape(str(x))
    try:
        return html.escape(json.dumps(x, sort_keys=True, default=str))
    except (TypeError, ValueError):
        return html.escape(repr(x))


def _number(x: Any) -> float | None:
    if isinstance(x, bool) or not isinstance(x, int | float):
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def numeric_metrics(metrics: Mapping | None, prefix: str = "", depth: int = 0
                    ) -> Iterator[tuple[str, float]]:
    """``(key, value)`` of every finite number in ``metrics``, nested objects as ``a.b``."""
    for k, v in (metrics or {}).items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and depth < 3:
            yield from numeric_metrics(v, key + ".", depth + 1)
        else:
            n = _number(v)
            if n is not None:
                yield key, n


def _limits(verdict: Mapping) -> list[float]:
    lim = verdict.get("limit")
    if isinstance(lim, list | tuple):
        return [n for n in (_number(x) for x in lim) if n is not None]
    n = _number(lim)
    return [] if n is None else [n]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text)[:40].strip("_") or "group"


def _href(path: str) -> str:
    return html.escape(quote(path.replace(os.sep, "/")))


# --------------------------------------------------------------------- distribution plots
def group_distributions(scenarios: list[dict], group: str, files_dir: Path, index: int
                        ) -> tuple[list[str], dict[str, float]]:
    """The PNGs of ``group``'s metric histograms (file names in ``files_dir``) and the metrics
    that have one value across the group (listed, not drawn, unless a verdict limits them)."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    values: dict[str, list[float]] = {}
    for s in scenarios:
        for k, v in numeric_metrics(s.get("metrics")):
            values.setdefault(k, []).append(v)
    limits: dict[str, list[tuple[str, float]]] = {}
    for s in scenarios:
        for v in s["verdicts"]:
            if isinstance(v, Mapping) and isinstance(v.get("key"), str):
                for lim in _limits(v):
                    pair = (str(v.get("op", "")), lim)
                    if pair not in limits.setdefault(v["key"], []):
                        limits[v["key"]].append(pair)
    constant = {k: vs[0] for k, vs in values.items()
                if len(set(vs)) == 1 and k not in limits}
    drawn = [k for k in values if k not in constant]
    drawn.sort(key=lambda k: (k not in limits, k))  # the metrics with verdicts first
    names = []
    for n0 in range(0, len(drawn), PER_FIGURE):
        chunk = drawn[n0:n0 + PER_FIGURE]
        rows = -(-len(chunk) // 3)
        height = 2.6 * rows + 0.6
        fig = Figure(figsize=(12.0, height))
        FigureCanvasAgg(fig)
        # fixed margins: a constrained layout took half of a campaign report's time
        fig.subplots_adjust(left=0.05, right=0.99, bottom=0.4 / height, top=1 - 0.75 / height,
                            wspace=0.22, hspace=0.55)
        axes = fig.subplots(rows, 3, squeeze=False).ravel()
        for ax, key in zip(axes, chunk, strict=False):
            vs = np.asarray(values[key])
            lo, hi = float(vs.min()), float(vs.max())
            bins = min(20, max(5, len(vs))) if hi > lo else 1
            ax.hist(vs, bins=bins, color="#4c72b0", alpha=0.85,
                    range=None if hi > lo else (lo - 0.5, hi + 0.5))
            for i, (op, lim) in enumerate(limits.get(key, [])):
                ax.axvline(lim, color="#c44e52", ls="--", lw=1.5,
                           label=f"limit {op} {lim:.4g}" if i < 4 else None)
            if key in limits:
                ax.legend(fontsize=7, loc="upper right")
            ax.set_title(key, fontsize=9, loc="left")
            ax.set_ylabel("scenarios", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.set_title(f"n={len(vs)}", fontsize=7, loc="right", color="0.3")
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        for ax in axes[len(chunk):]:
            ax.set_visible(False)
        fig.suptitle(f"group {group}: {len(scenarios)} scenarios", fontsize=10)
        name = f"dist-{index:02d}-{_slug(group)}-{n0 // PER_FIGURE + 1}.png"
        fig.savefig(files_dir / name, dpi=80)
        names.append(name)
    return names, constant


# --------------------------------------------------------------------------------- page
STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #eee; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.status { font-weight: bold; }
.passed { background: #d4edda; color: #155724; }
.failed { background: #f8d7da; color: #721c24; }
.error { background: #fff3cd; color: #856404; }
.ok-yes { color: #155724; } .ok-no { color: #721c24; font-weight: bold; }
section.scenario { border-top: 2px solid #ccc; margin-top: 1.5em; }
img { max-width: 100%; border: 1px solid #ddd; }
.noplot { color: #777; font-style: italic; }
code { font-size: 0.95em; }
"""


def _summary_rows(scenarios: list[dict]) -> Iterator[str]:
    for i, s in enumerate(scenarios):
        st = s["status"]
        reason = "" if s["reason"] is None else esc(s["reason"])
        dur = _number(s["duration_s"])
        yield (f'<tr class="scenario-row"><td><a href="#s{i}">{esc(s["name"])}</a></td>'
               f'<td>{esc(s["group"])}</td><td>{esc(s["target"])}</td>'
               f'<td class="status {esc(st)}">{esc(st)}</td><td>{reason}</td>'
               f'<td class="num">{"" if dur is None else f"{dur:.2f}"}</td></tr>')


def _scenario_section(i: int, s: dict, results_dir: Path, out_dir: Path) -> str:
    st = s["status"]
    parts = [f'<section class="scenario" id="s{i}">',
             f'<h3>{esc(s["name"])} <span class="status {esc(st)}">{esc(st)}</span></h3>']
    if s["reason"] is not None:
        parts.append(f"<p>reason: {esc(s['reason'])}</p>")
    p = s["params"]
    items = [f"{esc(k)}: <code>{esc(p[k])}</code>" for k in ("profile", "duration_s", "seed")
             if k in p]
    for k in ("sets", "plant", "faults"):
        if p.get(k):
            items.append(f"{esc(k)}: <code>{esc(p[k])}</code>")
    if s["tolerances"]:
        items.append(f"tolerances: <code>{esc(s['tolerances'])}</code>")
    parts.append(f"<p>group {esc(s['group'])}, target {esc(s['target'])}; "
                 + "; ".join(items) + "</p>")
    if s["verdicts"]:
        parts.append('<table class="verdicts"><thead><tr><th>expr</th><th>value</th>'
                     "<th>limit</th><th>ok</th></tr></thead><tbody>")
        for v in s["verdicts"]:
            ok = v.get("ok") is True
            parts.append(f'<tr><td><code>{esc(v.get("expr"))}</code></td>'
                         f'<td class="num">{esc(v.get("value"))}</td>'
                         f'<td class="num">{esc(v.get("op"))} {esc(v.get("limit"))}</td>'
                         f'<td class="{"ok-yes" if ok else "ok-no"}">'
                         f'{"yes" if ok else "no"}</td></tr>')
        parts.append("</tbody></table>")
    else:
        parts.append("<p>no verdicts</p>")
    plot = results_dir / s["out_dir"] / "plot.png"
    if plot.is_file():
        rel = os.path.relpath(plot, out_dir)
        parts.append(f'<p><img class="plot" src="{_href(rel)}" '
                     f'alt="plot of {esc(s["name"])}" loading="lazy"></p>')
    else:
        parts.append('<p class="noplot">no plot</p>')
    parts.append("</section>")
    return "\n".join(parts)


def write_html(results: dict, out_dir: Path, results_dir: Path | None = None) -> Path:
    """Write ``out_dir/report.html`` (and its PNGs in ``out_dir/report_files/``) for
    ``results`` (results.json's content); scenario ``out_dir``s are relative to
    ``results_dir`` (default ``out_dir``, the campaign's folder). Returns the page's path."""
    check_results(results, "results")
    out_dir = Path(out_dir)
    results_dir = Path(results_dir) if results_dir is not None else out_dir
    files_dir = out_dir / FILES_DIR
    files_dir.mkdir(parents=True, exist_ok=True)
    for old in files_dir.glob("dist-*.png"):  # an earlier report's plots
        old.unlink()
    scenarios = results["scenarios"]
    t = results["totals"]
    dur = _number(results["duration_s"])
    head = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>Campaign {esc(results['campaign'])}</title>",
        f"<style>{STYLE}</style></head><body>",
        f"<h1>Campaign {esc(results['campaign'])}</h1>",
        f"<p>file <code>{esc(results['file'])}</code>, started {esc(results['started'])}, "
        f"{'' if dur is None else f'{dur:.1f} s, '}{esc(results['jobs'])} jobs"
        + (f", scheduler {esc(results['scheduler'])}" if results["scheduler"] else "") + "</p>",
        *([f'<p class="failed">interrupted: {esc(t["scenarios"])} of '
           f'{esc(results.get("planned"))} scenarios finished</p>']
          if results.get("interrupted") else []),
        '<table class="totals"><tr><th>scenarios</th><th>passed</th><th>failed</th>'
        f"<th>errors</th></tr><tr><td class=\"num\">{esc(t['scenarios'])}</td>"
        f"<td class=\"num passed\">{esc(t['passed'])}</td>"
        f"<td class=\"num failed\">{esc(t['failed'])}</td>"
        f"<td class=\"num error\">{esc(t['errors'])}</td></tr></table>",
        "<h2>Scenarios</h2>",
        '<table id="summary"><thead><tr><th>scenario</th><th>group</th><th>target</th>'
        "<th>status</th><th>reason</th><th>duration [s]</th></tr></thead><tbody>",
        *_summary_rows(scenarios), "</tbody></table>",
    ]
    groups: dict[str, list[dict]] = {}
    for s in scenarios:
        groups.setdefault(s["group"], []).append(s)
    dist = ["<h2>Distributions</h2>"]
    big = [(g, ss) for g, ss in groups.items() if len(ss) >= MIN_GROUP]
    if not big:
        dist.append(f"<p>no group has {MIN_GROUP} scenarios or more</p>")
    for gi, (g, ss) in enumerate(big):
        pngs, constant = group_distributions(ss, g, files_dir, gi)
        dist.append(f'<div class="group" id="g{gi}"><h3>group {esc(g)} ({len(ss)} '
                    "scenarios)</h3>")
        if not pngs:
            dist.append("<p>no numeric metric varies</p>")
        for name in pngs:
            dist.append(f'<p><img class="dist" src="{_href(f"{FILES_DIR}/{name}")}" '
                        f'alt="distributions of group {esc(g)}"></p>')
        if constant:
            same = ", ".join(f"{esc(k)} = {esc(v)}" for k, v in sorted(constant.items()))
            dist.append(f"<details><summary>{len(constant)} metrics with one value across "
                        f"the group</summary><p>{same}</p></details>")
        dist.append("</div>")
    details = ["<h2>Scenario details</h2>",
               *(_scenario_section(i, s, results_dir, out_dir) for i, s in enumerate(scenarios))]
    page = "\n".join([*head, *dist, *details, "</body></html>", ""])
    path = out_dir / REPORT
    fd, tmp = tempfile.mkstemp(prefix=".report-", suffix=".html", dir=out_dir)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(page)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return path


def cmd_report(args: argparse.Namespace) -> int:
    """``hil campaign report DIR``: (re)write DIR/report.html from DIR/results.json."""
    from hil.errors import RunError

    directory = Path(args.dir)
    try:
        results = read_results(directory)
        path = write_html(results, directory)
    except ReportError as exc:
        raise RunError(str(exc)) from None
    except OSError as exc:
        raise RunError(f"cannot write the report in {directory}: {exc.strerror or exc}") from None
    n_png = len(list((directory / FILES_DIR).glob("dist-*.png")))
    t = results["totals"]
    print(f"wrote {path} ({t['scenarios']} scenarios: {t['passed']} passed, {t['failed']} "
          f"failed, {t['errors']} errors; {n_png} distribution plots in {FILES_DIR}/)")
    return 0
