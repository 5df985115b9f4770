"""Shared helpers for the tests that run whole HIL scenarios."""

from __future__ import annotations

import json
import os
from pathlib import Path

from hil.run.config import RunConfig
from hil.run.results import load_trace
from hil.run.runner import run


def run_scenario(out: Path, **kw) -> tuple[dict, dict]:
    """Run one scenario (virtual transport, lockstep unless told) and return (metrics, trace)."""
    kw.setdefault("transport", "virtual")
    kw.setdefault("plot", False)
    if kw["transport"] == "virtual":
        kw.setdefault("channel", f"test-{out.name}")
    options = {k: kw.pop(k) for k in ("compensation",) if k in kw}  # target options
    cfg = RunConfig(out=str(out), options=options, **kw)
    metrics = run(cfg)
    assert metrics["width_checked"] == (os.environ.get("HIL_FXP_CHECK") == "1")
    assert metrics["width_violations"] == []  # every scenario of the suite, width-checked
    assert json.loads((out / "metrics.json").read_text()) == json.loads(json.dumps(metrics))
    return metrics, load_trace(out)


def payloads(log: Path) -> list[tuple[str, str]]:
    """(id, data) of every frame of a candump -L log, timestamps and channel aside."""
    out = []
    for line in log.read_text().splitlines():
        parts = line.split()
        ident, _, data = parts[2].partition("#")
        out.append((ident, data))
    return out
