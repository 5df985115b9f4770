"""The pytest plugin (hil/campaign/pytest_plugin.py): the hil_scenario fixture, the hil_campaign
marker with hil_case, campaign files collected as tests. Each test writes a tiny test module and
campaign (0.5 s steps on the virtual transport) and runs pytest on them in a subprocess
(pytester), with this checkout's plugin given by ``-p`` (the installed entry point may be
another checkout's, or missing) and no other plugin auto-loaded."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

REPO = Path(__file__).resolve().parents[2]

CAMPAIGN = """
[campaign]
name = "mini"

[defaults]
target = "etb"
profile = "step"
duration_s = 0.5
options = { transport = "virtual" }

[[scenario]]
name = "ok"
verdicts = ["final_state == 'RUN'", "limp_entered_ms == None"]

[[scenario]]
name = "bound"
verdicts = ["final_state == 'RUN'", "rise_time_ms <= 10"]

[[scenario]]
name = "hang"
"""


@pytest.fixture
def hil_pytester(pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch) -> pytest.Pytester:
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p))
    monkeypatch.setenv("PYTEST_DISABLE_PLUGIN_AUTOLOAD", "1")
    monkeypatch.delenv("HIL_CAMPAIGN_TEST_HOOK", raising=False)
    pytester.makefile(".toml", mini=CAMPAIGN)
    return pytester


def run(pt: pytest.Pytester, *args: str) -> pytest.RunResult:
    return pt.runpytest_subprocess("-p", "hil.campaign.pytest_plugin", "-v", "--strict-markers",
                                   *args)


def test_marker_parametrizes_by_scenario_and_fails_with_the_bound(
        hil_pytester: pytest.Pytester) -> None:
    hil_pytester.makepyfile(test_user="""
        import pytest

        @pytest.mark.hil_campaign("mini.toml", only=["ok", "bound"])
        def test_case(hil_case):
            assert (hil_case.out_dir / "metrics.json").is_file()
            assert hil_case["final_state"] == "RUN"
            hil_case.assert_verdicts()

        def test_fixture(hil_scenario):
            r = hil_scenario(profile="step", duration_s=0.5, seed=1, sets={"pos_i_enable": 1})
            assert r.out_dir.is_dir() and r.metrics["final_state"] == "RUN"
            assert r.check("final_state == 'RUN'", "rise_time_ms <= 200") is r
            r.check("overshoot_pct <= 50", "rise_time_ms <= 1")
    """)
    res = run(hil_pytester)
    res.assert_outcomes(passed=1, failed=2)
    res.stdout.fnmatch_lines([
        "*test_user.py::test_case[[]ok[]] PASSED*",
        "*test_user.py::test_case[[]bound[]] FAILED*",
        "*test_user.py::test_fixture FAILED*",
    ])
    out = res.stdout.str()
    assert "bound: bound not met: rise_time_ms <= 10: value " in out
    assert "etb-step: bound not met: rise_time_ms <= 1: value " in out
    assert "overshoot_pct" not in out.split("rise_time_ms <= 1: value", 1)[1].split("\n")[0]


def test_a_crash_fails_the_test_and_a_timeout_is_a_setup_error(
        hil_pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HIL_CAMPAIGN_TEST_HOOK", "boom=die,hang=hang")
    hil_pytester.makepyfile(test_user="""
        import pytest

        def test_crash(hil_scenario):
            hil_scenario(name="boom", duration_s=0.3)

        @pytest.mark.hil_campaign("mini.toml", only="hang", timeout_s=2)
        def test_hang(hil_case):
            hil_case.assert_verdicts()
    """)
    res = run(hil_pytester)
    res.assert_outcomes(failed=1, errors=1)
    res.stdout.fnmatch_lines([
        "*ERROR at setup of test_hang[[]hang[]]*",
        "*hil scenario hang: timed out after 2 s (results in *",
        "*hil scenario boom: the scenario's process died (SIGKILL)*",
    ])
    assert "All traceback entries are hidden" not in res.stdout.str()


def test_bad_input_is_one_clear_line(hil_pytester: pytest.Pytester) -> None:
    hil_pytester.makefile(".toml", bad=CAMPAIGN.replace('name = "ok"', 'name = "ok"\nfoo = 1'))
    hil_pytester.makepyfile(test_file="""
        import pytest

        @pytest.mark.hil_campaign("bad.toml")
        def test_case(hil_case):
            pass
    """, test_only="""
        import pytest

        @pytest.mark.hil_campaign("mini.toml", only=["nope"])
        def test_case(hil_case):
            pass
    """, test_usage="""
        import pytest

        @pytest.mark.hil_campaign("mini.toml")
        def test_no_case():
            pass
    """, test_fixture="""
        def test_fixture(hil_scenario):
            hil_scenario(sets={"no_such_parameter": 1})

        def test_no_marker(hil_case):
            pass
    """)
    res = run(hil_pytester, "--continue-on-collection-errors")
    res.assert_outcomes(failed=1, errors=4)  # three modules not collected, one set-up error
    res.stdout.fnmatch_lines_random([
        "*bad.toml: scenario 'ok': unknown key 'foo'*",
        "*mini.toml: --only 'nope': no such group or scenario*",
        "*test_usage.py::test_no_case: @pytest.mark.hil_campaign needs a test taking hil_case*",
        "*hil_scenario: scenario 'etb-default'*no_such_parameter*",
        "*hil_case: the test needs @pytest.mark.hil_campaign(FILE)*",
    ])
    assert "During handling" not in res.stdout.str()


def test_campaign_files_are_collected_only_when_asked(hil_pytester: pytest.Pytester) -> None:
    hil_pytester.makefile(".toml", campaign_mini=CAMPAIGN.split("[[scenario]]\nname = \"hang\"")[0])
    res = run(hil_pytester, "--collect-only", "-q")
    assert "campaign_mini" not in res.stdout.str()  # default: no TOML file is a test
    hil_pytester.makeini("[pytest]\nhil_campaign_files = campaign_*.toml\n")
    res = run(hil_pytester)
    res.assert_outcomes(passed=1, failed=1)
    res.stdout.fnmatch_lines(["*campaign_mini.toml::ok PASSED*",
                              "*campaign_mini.toml::bound FAILED*",
                              "*bound: bound not met: rise_time_ms <= 10: value *"])


def test_an_installed_entry_point_loads_it(hil_pytester: pytest.Pytester,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """As in a user's project with hil-bench installed: pytest finds it by its pytest11 entry
    point (here a dist-info of its own on PYTHONPATH), ``-p no:hil`` turns it off."""
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert meta["project"]["entry-points"]["pytest11"] == {"hil": "hil.campaign.pytest_plugin"}
    dist = hil_pytester.mkdir("site") / "hil_plugin_probe-0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: hil-plugin-probe\nVersion: 0\n")
    (dist / "entry_points.txt").write_text("[pytest11]\nhil = hil.campaign.pytest_plugin\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join((os.environ["PYTHONPATH"],
                                                      str(dist.parent))))
    monkeypatch.delenv("PYTEST_DISABLE_PLUGIN_AUTOLOAD")
    marker = "@pytest.mark.hil_campaign(file, only=None, limit=None, timeout_s=None)*"
    res = hil_pytester.runpytest_subprocess("--markers")
    res.stdout.fnmatch_lines(["*" + marker])
    res = hil_pytester.runpytest_subprocess("-p", "no:hil", "--markers")
    assert "hil_campaign" not in res.stdout.str()


def test_the_plugin_imports_nothing_heavy() -> None:
    # the plugin's own package (a docstring) aside: nothing of the campaign machinery, the run
    # or the libraries until a test asks for a scenario
    code = ("import sys, hil.campaign.pytest_plugin; print(sorted(m for m in sys.modules if m in "
            "('numpy', 'can', 'cantools', 'matplotlib') or m.startswith(('hil.campaign.', "
            "'hil.run', 'canlayer', 'firmware', 'plant_emulator')) and m != "
            "'hil.campaign.pytest_plugin'))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
