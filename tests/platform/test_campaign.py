"""Campaign files (hil/campaign/model.py): verdict syntax, matrix and Monte Carlo expansion,
names, reproducible draws, and the one-line errors. No scenario runs here."""

from __future__ import annotations

from pathlib import Path

import pytest
from clihelp import REPO, error_lines, hil

from hil.campaign.model import (
    CampaignError,
    VerdictError,
    load_campaign,
    parse_literal,
    parse_verdict,
)


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


HEAD = '[campaign]\nname = "t"\nseed = 3\n[defaults]\ntarget = "etb"\nduration_s = 0.5\n'


# ---------------------------------------------------------------------------- verdicts
@pytest.mark.parametrize(("text", "key", "op", "limit"), [
    ("rms_error_pct <= 2.5", "rms_error_pct", "<=", 2.5),
    ("final_state == 'LIMP'", "final_state", "==", "LIMP"),
    ('final_state != "RUN"', "final_state", "!=", "RUN"),
    ("limp_entered_ms<=1010", "limp_entered_ms", "<=", 1010),
    ("limp_entered_ms == None", "limp_entered_ms", "==", None),
    ("secoc == false", "secoc", "==", False),
    ("x > -1e-3", "x", ">", -0.001),
    ("boot.bank == 'a'", "boot.bank", "==", "a"),
])
def test_verdict_syntax(text: str, key: str, op: str, limit: object) -> None:
    v = parse_verdict(text)
    assert (v.key, v.op, v.limit) == (key, op, limit)
    assert type(v.limit) is type(limit)


@pytest.mark.parametrize("text", [
    "rms_error_pct", "rms_error_pct <= ", "<= 2", "a <=> 2", "a <= 2 + 1", "a <= abc",
    "__import__('os') == 1", "a == 'x", "a < 'text'", "a <= None", "a.b() == 1", "a == [1]",
])
def test_bad_verdicts_are_refused(text: str) -> None:
    with pytest.raises(ValueError):
        parse_verdict(text)


def test_verdict_values_and_unknown_metrics() -> None:
    m = {"rms": 2.0, "state": "LIMP", "limp": None, "flag": True, "n": 1,
         "dtcs": [{"dtc": "TPS_PLAUSIBILITY"}]}
    assert parse_verdict("rms <= 2").check(m)["ok"]
    assert not parse_verdict("rms < 2").check(m)["ok"]
    assert parse_verdict("state == 'LIMP'").check(m)["ok"]
    assert not parse_verdict("limp <= 1010").check(m)["ok"]  # None is no number
    assert parse_verdict("limp == None").check(m)["ok"]
    assert not parse_verdict("flag == 1").check(m)["ok"]  # a flag is not the number 1
    assert parse_verdict("n == 1").check(m)["ok"] and parse_verdict("n == 1.0").check(m)["ok"]
    assert parse_verdict("dtcs.0.dtc == 'TPS_PLAUSIBILITY'").check(m)["ok"]
    r = parse_verdict("rms <= 1.5").check(m)
    assert r == {"expr": "rms <= 1.5", "key": "rms", "op": "<=", "limit": 1.5, "value": 2.0,
                 "ok": False}
    with pytest.raises(VerdictError, match="no metric 'nope'"):
        parse_verdict("nope < 1").check(m)
    with pytest.raises(ValueError):
        parse_literal("1_0")


# ---------------------------------------------------------------------------- expansion
def test_matrix_and_tolerances_expand_with_stable_names(tmp_path: Path) -> None:
    p = write(tmp_path, HEAD + """
[[scenario]]
name = "step_bound"
profile = "step"
verdicts = ["rise_time_ms <= 79.2"]
[scenario.matrix]
seed = [1, 2, 3]
profile = ["step", "staircase"]
fault = ["", "crc-corrupt:5@0.2"]

[[scenario]]
name = "mc_friction"
profile = "step"
options = { compensation = "coulomb" }
[scenario.tolerances]
n = 12
seed = 7
coulomb = { dist = "uniform", lo = 0.25, hi = 0.32 }
static = { dist = "normal", mean = 0.37, sd = 0.01 }
""")
    c = load_campaign(p)
    names = [s.name for s in c.scenarios]
    assert len(names) == 3 * 2 * 2 + 12 == len(set(names))
    assert names[0] == "step_bound[seed=1,profile=step,fault=none]"
    assert "step_bound[seed=3,profile=staircase,fault=crc-corrupt:5@0.2]" in names
    assert names[12] == "mc_friction#00" and names[-1] == "mc_friction#11"
    s = c.scenarios[3]
    assert (s.group, s.seed, s.profile, s.faults) == ("step_bound", 1, "staircase",
                                                     ["crc-corrupt:5@0.2"])
    mc = c.scenarios[12:]
    assert all(0.25 <= s.tolerances["coulomb"] <= 0.32 for s in mc)
    assert len({s.tolerances["coulomb"] for s in mc}) == 12
    assert mc[0].plant == mc[0].tolerances and mc[0].params()["sets"] == {
        "friction_mode": "coulomb"}
    # the same file draws the same values; another campaign seed others
    again = load_campaign(p)
    assert [s.tolerances for s in again.scenarios] == [s.tolerances for s in c.scenarios]
    other = load_campaign(write(tmp_path, p.read_text().replace("seed = 3", "seed = 4"), "o"))
    assert other.scenarios[12].tolerances != mc[0].tolerances
    assert [s.name for s in c.select(["mc_friction"], 2).scenarios] == ["mc_friction#00",
                                                                        "mc_friction#01"]


def test_defaults_merge_tables_and_replace_lists(tmp_path: Path) -> None:
    c = load_campaign(write(tmp_path, HEAD.replace('duration_s = 0.5', '''duration_s = 0.5
sets = { pos_i_enable = 0, shaper_enable = 0 }
faults = ["crc-corrupt:5@0.2"]
verdicts = ["final_state == 'RUN'"]''') + """
[[scenario]]
name = "a"
sets = { shaper_enable = 1 }
faults = []
"""))
    s = c.scenarios[0]
    assert s.sets == {"pos_i_enable": 0, "shaper_enable": 1}
    assert s.faults == [] and [v.expr for v in s.verdicts] == ["final_state == 'RUN'"]
    assert s.default_timeout_s() == 70.0


@pytest.mark.parametrize(("body", "needle"), [
    ('[[scenario]]\nname = "a"\nprofil = "step"\n', "scenario 'a': unknown key 'profil'"),
    ('[[scenario]]\nname = "a"\nverdicts = ["x <== 1"]\n', "scenario 'a': verdicts: bad verdict"),
    ('[[scenario]]\nname = "a"\ntarget = "nope"\n', "scenario 'a': target: "),
    ('[[scenario]]\nname = "a"\nsets = { no_such = 1 }\n', "scenario 'a': "),
    ('[[scenario]]\nname = "a"\nplant = { no_such = 1 }\n', "scenario 'a': plant: "),
    ('[[scenario]]\nname = "a"\nplant = { coulomb = "x" }\n', "scenario 'a': plant: "),
    ('[[scenario]]\nname = "a"\nprofile = "nope"\n', "scenario 'a': unknown profile 'nope'"),
    ('[[scenario]]\nname = "a"\nfaults = ["nope@0.1"]\n', "scenario 'a': "),
    ('[[scenario]]\nname = "a"\nfaults = ["plant-stop@3"]\n', "at or after the run's end"),
    ('[[scenario]]\nname = "a"\noptions = { compensaton = "off" }\n',
     "option 'compensaton'"),
    ('[[scenario]]\nname = "a"\n[scenario.matrix]\nsed = [1]\n',
     "scenario 'a': matrix: unknown key 'sed'"),
    ('[[scenario]]\nname = "a"\n[scenario.matrix]\nseed = []\n', "matrix.seed"),
    ('[[scenario]]\nname = "a"\n[scenario.tolerances]\nn = 2\nno_such = {dist="uniform", '
     'lo=0, hi=1}\n', "scenario 'a#00': tolerances: "),
    ('[[scenario]]\nname = "a"\n[scenario.tolerances]\nn = 2\ncoulomb = {dist="beta"}\n',
     "tolerances.coulomb: dist"),
    ('[[scenario]]\nname = "a"\n[scenario.tolerances]\ncoulomb = {dist="normal", mean=0.3, '
     'sd=0.01}\n', "tolerances.n"),
    ('[[scenario]]\nname = "a"\n[[scenario]]\nname = "a"\n', "two [[scenario]] entries"),
    ('[[scenario]]\nname = "a b"\n', "name: letters"),
    ('[scenarios]\n', "key 'scenarios': unknown"),
])
def test_bad_campaigns_name_file_scenario_and_key(tmp_path: Path, body: str,
                                                  needle: str) -> None:
    p = write(tmp_path, HEAD + body)
    with pytest.raises(CampaignError) as exc:
        load_campaign(p)
    text = str(exc.value)
    assert text.startswith(f"{p}: ") and needle in text and "\n" not in text, text


def test_bad_input_through_the_cli_is_one_line_exit_2(tmp_path: Path) -> None:
    bad = write(tmp_path, HEAD + '[[scenario]]\nname = "a"\nprofil = "step"\n')
    good = write(tmp_path, HEAD + '[[scenario]]\nname = "a"\n', "g.toml")
    for args in (["campaign", "run", str(bad), "--out", str(tmp_path / "o")],
                 ["campaign", "run", str(tmp_path / "missing.toml"), "--out", "x"],
                 ["campaign", "run", str(good), "--out", str(tmp_path / "o"), "--jobs", "0"],
                 ["campaign", "run", str(good), "--out", str(tmp_path / "o"),
                  "--timeout-s", "-1"],
                 ["campaign", "run", str(good), "--out", str(good)],
                 ["campaign", "run", str(good), "--out", str(tmp_path / "o"), "--only", "zz"],
                 ["campaign", "list", str(good), "--limit", "0"]):
        r = hil(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert len(error_lines(r.stderr)) == 1 and "Traceback" not in r.stderr, r.stderr


def test_shipped_campaigns_expand() -> None:
    etb = load_campaign(REPO / "campaigns" / "etb_regression.toml")
    assert len(etb.scenarios) >= 50
    assert all(s.verdicts for s in etb.scenarios)
    winch = load_campaign(REPO / "campaigns" / "winch_regression.toml")
    assert {s.target for s in winch.scenarios} == {"winch"}
