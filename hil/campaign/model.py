"""Campaign files (TOML): scenarios, their matrix and Monte Carlo expansion, and verdicts.

    [campaign]
    name = "etb_regression"
    seed = 0                      # the Monte Carlo draws' seed (default 0)

    [defaults]                    # any scenario key but name, matrix, tolerances
    target = "etb"
    duration_s = 1.5

    [[scenario]]
    name = "step_bound"
    profile = "step"
    sets = { pos_i_enable = 1 }   # calibration, as --set (TOML types)
    plant = { coulomb = 0.3 }     # plant parameters, as a --plant file's values
    faults = ["tps2-offset:10@1.0"]
    options = { compensation = "off", transport = "virtual" }
    verdicts = ["rise_time_ms <= 79.2", "final_state == 'RUN'"]
    timeout_s = 120               # default 60 + 20 x duration_s
    [scenario.matrix]             # cartesian product, in this order
    seed = [0, 5]
    fault = ["", "crc-corrupt:5@0.5"]   # each one added to faults ("": none)
    [scenario.tolerances]         # n Monte Carlo draws of plant parameters
    n = 20
    seed = 7
    coulomb = { dist = "uniform", lo = 0.25, hi = 0.32 }
    static = { dist = "normal", mean = 0.37, sd = 0.01 }

Scenario keys: ``target``, ``profile``, ``duration_s``, ``seed``, ``sets``, ``plant``,
``faults``, ``options``, ``verdicts``, ``timeout_s`` (and ``name``, ``matrix``, ``tolerances``).
``options`` takes the target's options (``compensation``), its profile options (``hs``, ``tp``),
``mode``, ``transport``, ``rt`` and ``can_fd`` (Mbit/s), as ``hil run`` does; a campaign's
default transport is ``virtual`` (each scenario is its own process: its own bus). Tables
(``sets``, ``plant``, ``options``) merge over the defaults; lists (``faults``, ``verdicts``)
replace them. Matrix keys: ``seed``, ``profile``, ``duration_s``, ``fault`` and the option
names.

A verdict is ``KEY OP LITERAL``: KEY a metrics.json key (``a.b`` goes into a table, ``dtcs.0.dtc``
into a list), OP one of
``<= < >= > == !=``, LITERAL a number, a quoted string, ``None``, ``true``/``false``. Parsed
here, never evaluated as Python. An ordering op needs a number; a value that is not a number
(``None``) then fails it.

A replay scenario (``replay = "LOG"``, relative to the campaign file; ``signal_tol = {Name =
tol}``) replays a recorded log into a lone ECU (``hil.logs.replay``) instead of running: it takes
no ``plant``, ``faults``, ``matrix`` or ``tolerances``, and its verdicts judge the replay's
summary keys (``replay_mismatches``, ``replay_max_diff_<Signal>``, ...).

Expanded names: ``group`` alone, ``group[seed=3,profile=staircase]`` for a matrix, ``group#07``
for a draw (``group[seed=3]#07`` for both). Draw ``d`` of entry ``i`` comes from
``numpy.random.default_rng([campaign seed, tolerances seed, i, d])``, the parameters in file
order: the same file gives the same draws.

Every error is a :class:`CampaignError` (exit status 2) naming the file, the scenario and the key.
"""

from __future__ import annotations

import copy
import itertools
import math
import operator
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.errors import RunError
from hil.run.config import RunConfig, validate
from hil.targets import DEFAULT_TARGET

TOP_KEYS = {"campaign", "defaults", "scenario"}
CAMPAIGN_KEYS = {"name", "seed", "description"}
SCENARIO_KEYS = {"name", "target", "profile", "duration_s", "seed", "sets", "plant", "faults",
                 "options", "verdicts", "timeout_s", "matrix", "tolerances", "replay",
                 "signal_tol"}
DEFAULT_KEYS = SCENARIO_KEYS - {"name", "matrix", "tolerances", "replay"}
REPLAY_REFUSES = ("plant", "faults", "matrix", "tolerances")  # a replay has no plant
RUN_OPTIONS = ("mode", "transport", "rt", "can_fd")  # RunConfig fields
MATRIX_CORE = ("seed", "profile", "duration_s", "fault")
DEFAULT_TRANSPORT = "virtual"
NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")


class CampaignError(RunError):
    """A campaign file that cannot be run (exit status 2), in one line."""


class VerdictError(ValueError):
    """A verdict that cannot be evaluated on a run's metrics (an unknown key)."""


# ------------------------------------------------------------------------------- verdicts
OPS = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt,
       "==": operator.eq, "!=": operator.ne}
_VERDICT_RE = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z0-9_]+)*)\s*"
                         r"(<=|>=|==|!=|<|>)\s*(.*?)\s*")
_NUMBER_RE = re.compile(r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?")
_WORDS = {"None": None, "none": None, "null": None, "true": True, "True": True,
          "false": False, "False": False}


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def parse_literal(text: str) -> Any:
    """A verdict's literal (ValueError: not one)."""
    if text in _WORDS:
        return _WORDS[text]
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"" \
            and text[0] not in text[1:-1]:
        return text[1:-1]
    if _NUMBER_RE.fullmatch(text):
        return int(text) if re.fullmatch(r"[-+]?\d+", text) else float(text)
    raise ValueError(f"bad literal {text!r}: a number, a quoted string, None, true or false "
                     "expected")


@dataclass(frozen=True)
class Verdict:
    expr: str
    key: str
    op: str
    limit: Any

    def value(self, metrics: dict) -> Any:
        v: Any = metrics
        for part in self.key.split("."):
            if isinstance(v, list) and part.isdigit() and int(part) < len(v):
                v = v[int(part)]  # dtcs.0.dtc: the first DTC's name
            elif isinstance(v, dict) and part in v:
                v = v[part]
            else:
                raise VerdictError(f"no metric {self.key!r} in metrics.json")
        return v

    def check(self, metrics: dict) -> dict:
        """``{"expr", "key", "op", "limit", "value", "ok"}`` (VerdictError: no such metric)."""
        v = self.value(metrics)
        if self.op in ("==", "!="):
            same = (v == self.limit and (_is_number(v) == _is_number(self.limit))
                    and isinstance(v, bool) == isinstance(self.limit, bool))
            ok = same if self.op == "==" else not same
        else:
            ok = _is_number(v) and math.isfinite(v) and OPS[self.op](v, self.limit)
        return {"expr": self.expr, "key": self.key, "op": self.op, "limit": self.limit,
                "value": v, "ok": bool(ok)}


def parse_verdict(text: object) -> Verdict:
    """``"rms_error_pct <= 2.5"`` (ValueError: bad syntax)."""
    if not isinstance(text, str):
        raise ValueError(f"a verdict is a string 'KEY OP LITERAL', got {text!r}")
    m = _VERDICT_RE.fullmatch(text)
    if not m or not m.group(3):
        raise ValueError(f"bad verdict {text!r}: 'KEY OP LITERAL' expected, OP one of "
                         f"{' '.join(OPS)}")
    key, op, lit = m.groups()
    try:
        limit = parse_literal(lit)
    except ValueError as exc:
        raise ValueError(f"bad verdict {text!r}: {exc}") from None
    if op not in ("==", "!=") and not _is_number(limit):
        raise ValueError(f"bad verdict {text!r}: {op} needs a number")
    return Verdict(text.strip(), key, op, limit)


# ------------------------------------------------------------------------------- scenarios
@dataclass
class Scenario:
    """One expanded scenario: what runs, and how it is judged."""

    name: str
    group: str
    target: str
    profile: str | None
    duration_s: float
    seed: int
    sets: dict[str, Any] = field(default_factory=dict)
    plant: dict[str, Any] = field(default_factory=dict)
    faults: list[str] = field(default_factory=list)
    options: dict[str, Any] = field(default_factory=dict)
    verdicts: list[Verdict] = field(default_factory=list)
    timeout_s: float | None = None
    tolerances: dict[str, float] = field(default_factory=dict)
    replay: str | None = None  # a recorded log replayed into a lone ECU (hil.logs.replay)
    signal_tol: dict[str, float] = field(default_factory=dict)  # the replay's tolerances

    def default_timeout_s(self) -> float:
        return 60.0 + 20.0 * self.duration_s

    def run_config(self, out: str) -> RunConfig:
        """The scenario's ``hil run`` configuration (unvalidated: the channel stays None, so
        the run gets one of its own, ``hil-<pid>``)."""
        from hil.run.config import fd_bitrate
        from hil.targets import get_target

        t = get_target(self.target)
        opts = {o.name for o in t.options}
        popts = {o.name: o.arg for o in t.profile_options}
        cfg = RunConfig(target=self.target, profile=self.profile, duration_s=self.duration_s,
                        seed=self.seed, sets=dict(self.sets), plant=dict(self.plant),
                        faults=list(self.faults), out=out, plot=False,
                        transport=DEFAULT_TRANSPORT)
        for key, value in self.options.items():
            if key in opts:
                cfg.options[key] = value
            elif key in popts or key in popts.values():
                cfg.profile_args[popts.get(key, key)] = float(value)
            elif key == "can_fd":
                cfg.fd_data_bitrate = fd_bitrate(float(value))
            elif key in ("mode", "transport", "rt"):
                setattr(cfg, key, value)
            else:
                raise CampaignError(f"option {key!r}: target {self.target} has no such option "
                                    f"(choose from {', '.join(sorted(opts | set(popts)))}, "
                                    f"{', '.join(RUN_OPTIONS)})")
        return cfg

    def params(self) -> dict:
        """results.json's ``params``: the target options folded into ``sets`` (the
        compensation is ``friction_mode``)."""
        from hil.targets import get_target

        sets = dict(self.sets)
        for o in get_target(self.target).options:
            if o.name in self.options:
                sets.setdefault(o.param, self.options[o.name])
        out = {"profile": self.profile, "duration_s": self.duration_s, "seed": self.seed,
               "sets": sets, "plant": dict(self.plant), "faults": list(self.faults)}
        if self.replay is not None:
            out["replay"] = self.replay
            out["signal_tol"] = dict(self.signal_tol)
        return out

    def replay_spec(self) -> dict | None:
        """The worker's replay (hil.logs.replay.ReplayInput's fields and the log), None for a
        run."""
        if self.replay is None:
            return None
        from hil.targets import get_target

        opts = {o.name: str(self.options[o.name]) for o in get_target(self.target).options
                if o.name in self.options}
        return {"log": self.replay, "target": self.target, "sets": dict(self.sets),
                "options": opts, "signal_tol": dict(self.signal_tol)}


@dataclass
class Campaign:
    name: str
    file: str
    seed: int
    scenarios: list[Scenario]

    def select(self, only: list[str] | None = None, limit: int | None = None) -> Campaign:
        """The scenarios of the given groups (or names), the first ``limit`` of them."""
        picked = self.scenarios
        if only:
            known = {s.group for s in picked} | {s.name for s in picked}
            unknown = [g for g in only if g not in known]
            if unknown:
                groups = ", ".join(_unique(s.group for s in picked))
                raise CampaignError(f"{self.file}: --only {unknown[0]!r}: no such group or "
                                    f"scenario (groups: {groups})")
            picked = [s for s in picked if s.group in only or s.name in only]
        if limit is not None:
            picked = picked[:limit]
        return Campaign(self.name, self.file, self.seed, picked)


def _unique(items: Any) -> list:
    return list(dict.fromkeys(items))


def _fmt(v: Any) -> str:
    if isinstance(v, str):
        return v or "none"
    if isinstance(v, list):
        return "+".join(map(_fmt, v)) or "none"
    return repr(v)


class _Loader:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.file = str(path)

    def err(self, where: str, msg: str) -> CampaignError:
        return CampaignError(f"{self.file}: {where}: {msg}")

    def load(self) -> Campaign:
        try:
            data = tomllib.loads(self.path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise CampaignError(f"{self.file}: no such campaign file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise CampaignError(f"{self.file}: cannot read it: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise CampaignError(f"{self.file}: not a TOML file: {exc}") from None
        for key in data:
            if key not in TOP_KEYS:
                raise self.err(f"key {key!r}", "unknown (expected campaign, defaults, "
                                               "[[scenario]])")
        camp = data.get("campaign")
        if not isinstance(camp, dict):
            raise self.err("[campaign]", "missing: a [campaign] table with name = ... expected")
        self._known(camp, CAMPAIGN_KEYS, "[campaign]")
        name = camp.get("name")
        if not isinstance(name, str) or not NAME_RE.fullmatch(name):
            raise self.err("[campaign] name", f"a name of letters, digits, _ . - expected, "
                                              f"got {name!r}")
        seed = camp.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise self.err("[campaign] seed", f"an integer >= 0 expected, got {seed!r}")
        defaults = data.get("defaults", {})
        if not isinstance(defaults, dict):
            raise self.err("[defaults]", "a table expected")
        self._known(defaults, DEFAULT_KEYS, "[defaults]")
        entries = data.get("scenario")
        if not isinstance(entries, list) or not entries:
            raise self.err("[[scenario]]", "none: at least one [[scenario]] expected")
        out: list[Scenario] = []
        groups: set[str] = set()
        for i, entry in enumerate(entries):
            if not isinstance(entry, dict):
                raise self.err(f"scenario #{i + 1}", "a table expected")
            group = entry.get("name")
            where = f"scenario {group!r}" if isinstance(group, str) else f"scenario #{i + 1}"
            if not isinstance(group, str) or not NAME_RE.fullmatch(group):
                raise self.err(where, f"name: letters, digits, _ . - expected, got {group!r}")
            if group in groups:
                raise self.err(where, "name: two [[scenario]] entries have this name")
            groups.add(group)
            self._known(entry, SCENARIO_KEYS, where)
            out += self.expand(i, group, where, defaults, entry, seed)
        names = [s.name for s in out]
        dup = next((n for n in names if names.count(n) > 1), None)
        if dup:
            raise self.err(f"scenario {dup!r}", "two expanded scenarios have this name")
        return Campaign(name, self.file, seed, out)

    def _known(self, table: dict, allowed: set[str], where: str) -> None:
        for key in table:
            if key not in allowed:
                raise self.err(where, f"unknown key {key!r} (expected one of "
                                      f"{', '.join(sorted(allowed))})")

    def _table(self, where: str, key: str, v: Any) -> dict:
        if not isinstance(v, dict):
            raise self.err(where, f"{key}: a table expected, got {v!r}")
        return dict(v)

    def _strings(self, where: str, key: str, v: Any) -> list[str]:
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise self.err(where, f"{key}: a list of strings expected, got {v!r}")
        return list(v)

    def expand(self, index: int, group: str, where: str, defaults: dict, entry: dict,
               campaign_seed: int) -> list[Scenario]:
        merged: dict[str, Any] = {}
        for key in DEFAULT_KEYS:
            d, e = defaults.get(key), entry.get(key)
            if key in ("sets", "plant", "options", "signal_tol"):
                merged[key] = {**self._table("[defaults]", key, d or {}),
                               **self._table(where, key, e or {})}
            else:
                merged[key] = e if key in entry else d
        for key in ("faults", "verdicts"):
            merged[key] = self._strings(where, key, merged[key] or [])
        verdicts = []
        for text in merged["verdicts"]:
            try:
                verdicts.append(parse_verdict(text))
            except ValueError as exc:
                raise self.err(where, f"verdicts: {exc}") from None
        target = merged["target"] or DEFAULT_TARGET
        dur = merged["duration_s"] if merged["duration_s"] is not None else 2.0
        if not _is_number(dur):
            raise self.err(where, f"duration_s: a number expected, got {dur!r}")
        sd = merged["seed"] if merged["seed"] is not None else 0
        if not isinstance(sd, int) or isinstance(sd, bool):
            raise self.err(where, f"seed: an integer expected, got {sd!r}")
        timeout = merged["timeout_s"]
        if timeout is not None and (not _is_number(timeout) or not timeout > 0):
            raise self.err(where, f"timeout_s: seconds > 0 expected, got {timeout!r}")
        replay = self._replay(where, entry, merged)
        base = Scenario(name=group, group=group, target=str(target), profile=merged["profile"],
                        duration_s=float(dur), seed=sd, sets=merged["sets"],
                        plant=merged["plant"], faults=merged["faults"],
                        options=merged["options"], verdicts=verdicts,
                        timeout_s=None if timeout is None else float(timeout),
                        replay=replay, signal_tol=merged["signal_tol"])
        combos = self.matrix(where, base, self._table(where, "matrix", entry.get("matrix", {})))
        draws = self.tolerances(where, index, campaign_seed,
                                self._table(where, "tolerances", entry.get("tolerances", {})))
        out = []
        for sc in combos:
            for suffix, drawn in draws:
                s = copy.deepcopy(sc)
                s.name += suffix
                s.tolerances = drawn
                s.plant.update(drawn)
                self.check(s)
                out.append(s)
        return out

    def _replay(self, where: str, entry: dict, merged: dict) -> str | None:
        """A replay scenario's log (relative to the campaign file), None for a run."""
        if "replay" not in entry:
            if entry.get("signal_tol"):
                raise self.err(where, "signal_tol: only a replay scenario takes it")
            return None
        log = entry["replay"]
        if not isinstance(log, str) or not log.strip():
            raise self.err(where, f"replay: the path of a candump -L log expected, got {log!r}")
        for key in REPLAY_REFUSES:
            if entry.get(key) or merged.get(key):
                raise self.err(where, f"{key}: a replay scenario takes none (the log holds "
                                      "the plant's frames)")
        path = Path(log) if Path(log).is_absolute() else self.path.parent / log
        if not path.is_file():
            raise self.err(where, f"replay: no such log {path}")
        return str(path.resolve())

    def matrix(self, where: str, base: Scenario, matrix: dict) -> list[Scenario]:
        if not matrix:
            return [base]
        from hil.targets import TargetError, get_target

        try:
            t = get_target(base.target)
        except TargetError as exc:
            raise self.err(where, f"target: {exc}") from None
        allowed = (*MATRIX_CORE, *(o.name for o in t.options),
                   *(o.name for o in t.profile_options), *RUN_OPTIONS)
        for key, values in matrix.items():
            if key not in allowed:
                raise self.err(where, f"matrix: unknown key {key!r} (expected one of "
                                      f"{', '.join(allowed)})")
            if not isinstance(values, list) or not values:
                raise self.err(where, f"matrix.{key}: a non-empty list expected, got {values!r}")
        out = []
        for combo in itertools.product(*matrix.values()):
            s = copy.deepcopy(base)
            for key, v in zip(matrix, combo, strict=True):
                if key == "fault":
                    specs = v if isinstance(v, list) else [v]
                    if not all(isinstance(x, str) for x in specs):
                        raise self.err(where, f"matrix.fault: fault specs (strings) expected, "
                                              f"got {v!r}")
                    s.faults = [*s.faults, *(x for x in specs if x)]
                elif key == "seed":
                    if not isinstance(v, int) or isinstance(v, bool):
                        raise self.err(where, f"matrix.seed: integers expected, got {v!r}")
                    s.seed = v
                elif key == "duration_s":
                    if not _is_number(v):
                        raise self.err(where, f"matrix.duration_s: numbers expected, got {v!r}")
                    s.duration_s = float(v)
                elif key == "profile":
                    s.profile = v
                else:
                    s.options = {**s.options, key: v}
            label = ",".join(f"{k}={_fmt(v)}" for k, v in zip(matrix, combo, strict=True))
            s.name = f"{base.group}[{label}]"
            out.append(s)
        return out

    def tolerances(self, where: str, index: int, campaign_seed: int,
                   tol: dict) -> list[tuple[str, dict[str, float]]]:
        if not tol:
            return [("", {})]
        import numpy as np

        n, tseed = tol.pop("n", None), tol.pop("seed", 0)
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise self.err(where, f"tolerances.n: the number of draws (an integer >= 1) "
                                  f"expected, got {n!r}")
        if not isinstance(tseed, int) or isinstance(tseed, bool) or tseed < 0:
            raise self.err(where, f"tolerances.seed: an integer >= 0 expected, got {tseed!r}")
        if not tol:
            raise self.err(where, "tolerances: no parameter to draw")
        specs = {}
        for key, spec in tol.items():
            w = f"tolerances.{key}"
            if not isinstance(spec, dict):
                raise self.err(where, f"{w}: a table {{dist = ...}} expected, got {spec!r}")
            dist = spec.get("dist")
            need = {"uniform": ("lo", "hi"), "normal": ("mean", "sd")}.get(dist)
            if need is None:
                raise self.err(where, f"{w}: dist 'uniform' or 'normal' expected, "
                                      f"got {dist!r}")
            extra = set(spec) - {"dist", *need}
            if extra:
                raise self.err(where, f"{w}: unknown key {sorted(extra)[0]!r} (dist {dist} "
                                      f"takes {', '.join(need)})")
            vals = [spec.get(k) for k in need]
            if not all(_is_number(v) and math.isfinite(v) for v in vals):
                raise self.err(where, f"{w}: numbers {', '.join(need)} expected")
            if (dist == "uniform" and not vals[0] < vals[1]) or (dist == "normal"
                                                                 and vals[1] < 0):
                raise self.err(where, f"{w}: lo < hi (uniform) or sd >= 0 (normal) expected")
            specs[key] = (dist, float(vals[0]), float(vals[1]))
        width = max(2, len(str(n - 1)))
        out = []
        for d in range(n):
            rng = np.random.default_rng([campaign_seed, tseed, index, d])
            drawn = {k: float(rng.uniform(a, b) if dist == "uniform" else rng.normal(a, b))
                     for k, (dist, a, b) in specs.items()}
            out.append((f"#{d:0{width}d}", drawn))
        return out

    def check(self, s: Scenario) -> None:
        """Everything ``hil run`` would refuse, before anything starts."""
        where = f"scenario {s.name!r}"
        from canlayer.params import CalibrationError
        from hil.targets import TargetError, get_target

        try:
            t = get_target(s.target)
        except TargetError as exc:
            raise self.err(where, f"target: {exc}") from None
        if s.replay is not None:
            from hil.logs.replay import resolve_tolerances

            try:
                resolve_tolerances(t.bus_spec(), t.ecu.node, s.signal_tol)
            except RunError as exc:
                raise self.err(where, f"signal_tol: {exc}") from None
        if s.plant and t.plant.params is None:
            raise self.err(where, f"plant: target {s.target} declares no plant parameters")
        for key, value in s.plant.items():
            try:
                p = t.plant.params.lookup(key)
                p.parse(value)
            except CalibrationError as exc:
                w = "tolerances" if key in s.tolerances else "plant"
                raise self.err(where, f"{w}: {exc}") from None
        try:
            cfg = s.run_config("unused")
        except CampaignError as exc:
            raise self.err(where, str(exc)) from None
        except RunError as exc:
            raise self.err(where, f"options: {exc}") from None
        try:
            validate(copy.deepcopy(cfg))
        except RunError as exc:
            raise self.err(where, str(exc)) from None
        if s.profile is None:
            s.profile = t.default_profile


def load_campaign(path: str | Path) -> Campaign:
    """Read, expand and check a campaign file (CampaignError: one line)."""
    return _Loader(Path(path)).load()


def make_scenario(entry: dict, file: str = "hil_scenario") -> Scenario:
    """One scenario from a ``[[scenario]]`` table's keys (``name`` optional, no ``matrix`` or
    ``tolerances``), checked as a campaign file's are (CampaignError: one line naming
    ``file``, the scenario and the key). The pytest plugin's ``hil_scenario`` builds its
    scenarios here."""
    loader = _Loader(Path(file))
    entry = {"name": "scenario", **entry}
    group = entry["name"]
    where = f"scenario {group!r}"
    if not isinstance(group, str) or not NAME_RE.fullmatch(group):
        raise loader.err(where, f"name: letters, digits, _ . - expected, got {group!r}")
    loader._known(entry, SCENARIO_KEYS - {"matrix", "tolerances"}, where)
    return loader.expand(0, group, where, {}, entry, 0)[0]
