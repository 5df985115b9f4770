"""HIL scenarios as pytest tests: the ``pytest11`` entry point ``hil`` (pyproject.toml), loaded by
pytest wherever hil-bench is installed (``-p hil.campaign.pytest_plugin`` where it is not).

- the fixture ``hil_scenario``: a function that runs one scenario and returns its
  :class:`HilResult` (the metrics as a mapping, ``.out_dir``, ``.check("KEY OP LITERAL")``)::

      def test_step(hil_scenario):
          r = hil_scenario(target="etb", profile="step", duration_s=1.0, seed=0,
                           sets={"pos_i_enable": 1}, faults=["crc-corrupt:5@0.5"])
          r.check("rise_time_ms <= 79.2", "final_state == 'RUN'")

- the marker ``@pytest.mark.hil_campaign(FILE, only=None, limit=None, timeout_s=None)`` on a
  test taking ``hil_case``: one test per expanded scenario of the campaign file (ids: the
  scenario names; ``only`` and ``limit`` as ``hil campaign run --only/--limit``), ``hil_case``
  that scenario's :class:`HilResult`; ``hil_case.assert_verdicts()`` fails with the file's bounds
  not met. A relative FILE is looked up beside the test module, then under the rootdir.

- the ini option ``hil_campaign_files`` (file-name globs, default none, e.g.
  ``campaign_*.toml``): campaign files collected as test files, one item per scenario, failing
  with its bounds not met.

Each scenario runs as a campaign's does (:func:`hil.campaign.run.run_scenario_process`: a
process of its own, its own bus, killed at its timeout) into a folder under the test's
``tmp_path``. A scenario whose run crashed, timed out or lacks a metric a verdict names fails the
test (``pytest.fail``) with the reason and the folder; in ``hil_case`` that happens at set-up,
so pytest reports it as an error, as ``hil campaign run`` does. Nothing heavy is imported here:
the campaign modules (numpy, python-can) load when a scenario is built.
"""

from __future__ import annotations

import fnmatch
import itertools
import re
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

MARKER = "hil_campaign"
INI_FILES = "hil_campaign_files"


class HilResult(Mapping):
    """A scenario's run: its metrics.json as a read-only mapping (``r["rise_time_ms"]``,
    ``r.metrics`` the dict), ``name``, ``status`` (``passed``, or ``failed``: a verdict of its
    own not met), ``reason`` (the bounds not met), ``verdicts`` (each checked: expr, key, op,
    limit, value, ok), ``out_dir`` (the ``hil run`` folder: plot, trace, logs), ``duration_s``."""

    def __init__(self, name: str, record: dict, out_dir: str | Path) -> None:
        self.name = name
        self.metrics: dict = record["metrics"] or {}
        self.status: str = record["status"]
        self.reason: str | None = record["reason"]
        self.verdicts: list[dict] = record["verdicts"]
        self.duration_s: float = record["duration_s"]
        self.out_dir = Path(out_dir)

    def __getitem__(self, key: str) -> Any:
        return self.metrics[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.metrics)

    def __len__(self) -> int:
        return len(self.metrics)

    def __repr__(self) -> str:
        return f"<HilResult {self.name} {self.status} out_dir={str(self.out_dir)!r}>"

    def check(self, *exprs: str) -> HilResult:
        """Fail the test with every bound of ``exprs`` (campaign verdicts, ``"KEY OP
        LITERAL"``) that the metrics do not meet, with its value and limit."""
        __tracebackhide__ = True
        from hil.campaign.model import parse_verdict

        bad = []
        for expr in exprs:
            try:
                checked = parse_verdict(expr).check(self.metrics)
            except ValueError as exc:  # bad syntax, or VerdictError: no such metric
                pytest.fail(f"{self.name}: verdict {expr!r}: {exc}")
            if not checked["ok"]:
                bad.append(checked)
        if bad:
            pytest.fail(self._bounds(bad))
        return self

    def assert_verdicts(self) -> HilResult:
        """Fail the test with the scenario's own verdicts (its campaign file's, or
        ``hil_scenario(verdicts=...)``) that were not met."""
        __tracebackhide__ = True
        bad = [v for v in self.verdicts if not v["ok"]]
        if bad:
            pytest.fail(self._bounds(bad))
        return self

    def _bounds(self, bad: list[dict]) -> str:
        text = "; ".join(f"{v['expr']}: value {v['value']!r}, limit {v['limit']!r}" for v in bad)
        return f"{self.name}: bound not met: {text} (results in {self.out_dir})"


def _run(scenario: Any, out_dir: Path, timeout_s: float | None = None,
         file: str = "hil_scenario", pytrace: bool = True) -> HilResult:
    """Run one :class:`hil.campaign.model.Scenario` in its own process into ``out_dir``;
    pytest.fail on a crash, a timeout, a missing metric (``pytrace``: with the test's
    traceback)."""
    __tracebackhide__ = pytrace  # pytrace=False: the message alone (nothing hidden to note)
    from hil.campaign.model import Campaign
    from hil.campaign.run import judge, run_scenario_process, scenario_spec

    spec = scenario_spec(scenario, out_dir, timeout_s)
    outcome = run_scenario_process(spec)
    rec = judge(Campaign("pytest", file, 0, [scenario]), scenario, outcome, spec["out_dir"])
    if rec["status"] == "error":
        pytest.fail(f"hil scenario {scenario.name}: {rec['reason']} (results in "
                    f"{spec['out_dir']}, its stderr.log)", pytrace=pytrace)
    return HilResult(scenario.name, rec, spec["out_dir"])


@pytest.fixture
def hil_scenario(tmp_path: Path) -> Any:
    """``hil_scenario(target=None, profile=None, duration_s=1.0, seed=0, sets=None,
    plant=None, faults=None, options=None, verdicts=None, timeout_s=None, name=None)``: run
    one scenario (the keys of a campaign's ``[[scenario]]``, checked as there; target None: the
    default target; profile None: the target's default; transport: virtual) into
    ``tmp_path/hil/NN-NAME``; a :class:`HilResult`."""
    counter = itertools.count()

    def run(target: str | None = None, profile: str | None = None, duration_s: float = 1.0,
            seed: int = 0, sets: dict | None = None, plant: dict | None = None,
            faults: list[str] | None = None, options: dict | None = None,
            verdicts: list[str] | None = None, timeout_s: float | None = None,
            name: str | None = None) -> HilResult:
        __tracebackhide__ = True
        from hil.campaign.model import CampaignError, make_scenario
        from hil.targets import DEFAULT_TARGET

        target = target or DEFAULT_TARGET
        n = next(counter)
        entry = {"name": name or f"{target}-{profile or 'default'}", "target": target,
                 "profile": profile, "duration_s": duration_s, "seed": seed, "sets": sets,
                 "plant": plant, "faults": faults, "options": options, "verdicts": verdicts,
                 "timeout_s": timeout_s}
        try:
            s = make_scenario({k: v for k, v in entry.items() if v is not None})
        except CampaignError as exc:
            error = str(exc)
        else:
            return _run(s, tmp_path / "hil" / f"{n:02d}-{s.name}")
        pytest.fail(error)

    return run


@dataclass(frozen=True)
class _Case:
    scenario: Any  # hil.campaign.model.Scenario
    file: str
    timeout_s: float | None = None


@pytest.fixture
def hil_case(request: pytest.FixtureRequest, tmp_path: Path) -> HilResult:
    """The run of one scenario of the test's ``@pytest.mark.hil_campaign`` file."""
    case = getattr(request, "param", None)
    if not isinstance(case, _Case):
        pytest.fail("hil_case: the test needs @pytest.mark.hil_campaign(FILE)", pytrace=False)
    return _run(case.scenario, tmp_path / "hil", case.timeout_s, case.file, pytrace=False)


def _mark_args(file: str | Path, only: str | list[str] | None = None, limit: int | None = None,
               timeout_s: float | None = None) -> tuple:
    return file, [only] if isinstance(only, str) else only, limit, timeout_s


def _load(path: Path, only: list[str] | None = None, limit: int | None = None) -> Any:
    from hil.campaign.model import CampaignError, load_campaign

    try:
        return load_campaign(path).select(only, limit)
    except CampaignError as exc:
        error = str(exc)
    pytest.fail(error, pytrace=False)  # outside the except: one message, no chained one


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{MARKER}(file, only=None, limit=None, timeout_s=None): one test per "
        "scenario of a HIL campaign file; the test takes hil_case (hil.campaign.pytest_plugin)")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addini(INI_FILES, type="args", default=[],
                  help="file-name globs of HIL campaign TOML files to collect as tests, one "
                       "item per scenario (default: none; e.g. campaign_*.toml)")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    mark = metafunc.definition.get_closest_marker(MARKER)
    if mark is None:
        return
    where = metafunc.definition.nodeid
    if "hil_case" not in metafunc.fixturenames:
        pytest.fail(f"{where}: @pytest.mark.{MARKER} needs a test taking hil_case",
                    pytrace=False)
    try:
        args = _mark_args(*mark.args, **mark.kwargs)
    except TypeError:
        args = None
    if args is None:
        pytest.fail(f"{where}: usage: @pytest.mark.{MARKER}(file, only=None, limit=None, "
                    "timeout_s=None)", pytrace=False)
    file, only, limit, timeout_s = args
    path = Path(file)
    if not path.is_absolute():
        beside = metafunc.definition.path.parent / path
        path = beside if beside.exists() else metafunc.config.rootpath / path
    camp = _load(path, only, limit)
    metafunc.parametrize("hil_case", [_Case(s, camp.file, timeout_s) for s in camp.scenarios],
                         ids=[s.name for s in camp.scenarios], indirect=True)


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    if file_path.suffix != ".toml":
        return None
    patterns = parent.config.getini(INI_FILES)
    if any(fnmatch.fnmatch(file_path.name, p) for p in patterns):
        return CampaignFile.from_parent(parent, path=file_path)
    return None


class CampaignFile(pytest.File):
    """A campaign file collected as a test file (``hil_campaign_files``)."""

    def collect(self) -> Iterator[pytest.Item]:
        camp = _load(self.path)
        for s in camp.scenarios:
            yield CampaignItem.from_parent(self, name=s.name, case=_Case(s, camp.file))


class CampaignItem(pytest.Item):
    """One scenario of a collected campaign file: passes when its verdicts hold."""

    def __init__(self, *, case: _Case, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.case = case

    def runtest(self) -> None:
        factory = getattr(self.config, "_tmp_path_factory", None)
        stem = re.sub(r"\W", "_", self.name)[:30]
        out = (factory.mktemp(stem) if factory is not None
               else Path(tempfile.mkdtemp(prefix=f"hil-{stem}-")))
        _run(self.case.scenario, out / "hil", None, self.case.file).assert_verdicts()

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException],
                     style: Any = None) -> Any:
        if excinfo.errisinstance(pytest.fail.Exception):
            return str(excinfo.value)
        return super().repr_failure(excinfo, style)

    def reportinfo(self) -> tuple[Path, int | None, str]:
        return self.path, None, f"hil scenario {self.name}"
