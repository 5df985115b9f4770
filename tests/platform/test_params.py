"""Typed, grouped parameters (canlayer/params.py) and the ETB calibration declared on them.

Every accept/refuse rule is a table row; every refusal must be exactly one line that starts with
the parameter's name (and, for a cross-parameter rule, names both parameters and their values).
The CLI half runs ``hil`` in a subprocess like a user would.
"""

from __future__ import annotations

import dataclasses
import json
import math
from fractions import Fraction

import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_cli import _env, hil

from canlayer.params import (
    KINDS,
    CalibrationError,
    Param,
    ParamSet,
    Row,
    Rule,
    at_most,
    enum,
    flag,
    integer,
    less_than,
    not_equal,
    real,
    within,
)
from firmware.common.blocks.feedforward import InertiaFfParams
from firmware.common.blocks.friction import FrictionParams
from firmware.common.blocks.pid import PidParams
from firmware.common.blocks.rls import RlsParams
from firmware.common.blocks.shaper import ShaperParams
from firmware.common.blocks.svf import SvfParams
from firmware.common.blocks.velocity import VelocityParams
from firmware.etb import calibration
from firmware.etb.adapt import FrictionAdaptParams
from firmware.etb.blocks import CurrentPiParams, DualSensorParams, SpringFfParams
from firmware.etb.calibration import PARAMS, build_calibration, resolve

ETB_GROUPS = ("plant model", "position loop", "shaper", "feed-forward", "friction", "adaptation",
              "current loop", "sensors", "supervision", "bus security")


def refusal(fn, *args) -> str:
    """The message of the CalibrationError ``fn(*args)`` raises; checks it is one line."""
    with pytest.raises(CalibrationError) as info:
        fn(*args)
    msg = str(info.value)
    assert "\n" not in msg and "\r" not in msg and msg == msg.strip(), repr(msg)
    assert isinstance(info.value, ValueError)
    return msg


# ----------------------------------------------------------------------------- a generic set
# A second target's parameters (a hydraulic winch): nothing here is ETB-specific.
WINCH = ParamSet(
    (
        flag("brake_enable", True, "supervision", "hold brake engaged when idle"),
        enum("mode", ("manual", "auto", "tension"), "auto", "control", "control mode"),
        integer("valve_dead_ms", "ms", 5, 0, 50, "valve", "valve dead time"),
        real("rope_max_m", "m", 120.0, 1.0, 500.0, "geometry", "rope length"),
        real("pull_lo_kn", "kN", 1.0, 0.0, 50.0, "control", "low pull limit"),
        real("pull_hi_kn", "kN", 20.0, 0.0, 50.0, "control", "high pull limit"),
        real("pull_set_kn", "kN", 5.0, 0.0, 50.0, "control", "pull setpoint"),
    ),
    rules=(
        less_than("pull_lo_kn", "pull_hi_kn"),
        within("pull_set_kn", "pull_lo_kn", "pull_hi_kn"),
        Rule(("mode", "brake_enable"), lambda m, b: not (m == 2 and b == 0),
             "tension mode needs the brake"),
    ),
)


def test_defaults_resolve_with_their_types():
    v = WINCH.resolve()
    assert v == {"brake_enable": 1, "mode": 1, "valve_dead_ms": 5, "rope_max_m": 120.0,
                 "pull_lo_kn": 1.0, "pull_hi_kn": 20.0, "pull_set_kn": 5.0}
    assert [type(v[n]) for n in ("brake_enable", "mode", "valve_dead_ms", "rope_max_m")] == [
        int, int, int, float]
    assert WINCH.resolve(None) == WINCH.resolve({}) == WINCH.defaults()


GOOD = [
    # bool
    ("brake_enable", True, 1), ("brake_enable", False, 0), ("brake_enable", 1, 1),
    ("brake_enable", 0, 0), ("brake_enable", 1.0, 1), ("brake_enable", 0.0, 0),
    ("brake_enable", "1", 1), ("brake_enable", "0", 0), ("brake_enable", "true", 1),
    ("brake_enable", "FALSE", 0), ("brake_enable", "On", 1), ("brake_enable", "off", 0),
    ("brake_enable", "yes", 1), ("brake_enable", "NO", 0), ("brake_enable", " 1 ", 1),
    ("brake_enable", "1.0", 1), ("brake_enable", Fraction(1), 1),
    # enum
    ("mode", "manual", 0), ("mode", "AUTO", 1), ("mode", " Tension", 2), ("mode", 0, 0),
    ("mode", 2, 2), ("mode", 2.0, 2), ("mode", "1", 1),
    # int
    ("valve_dead_ms", 7, 7), ("valve_dead_ms", 7.0, 7), ("valve_dead_ms", "7", 7),
    ("valve_dead_ms", "1e1", 10), ("valve_dead_ms", "+3", 3), ("valve_dead_ms", 0, 0),
    ("valve_dead_ms", 50, 50), ("valve_dead_ms", "5.0", 5),
    # real
    ("rope_max_m", 1, 1.0), ("rope_max_m", 500, 500.0), ("rope_max_m", "1e2", 100.0),
    ("rope_max_m", "2.5", 2.5), ("rope_max_m", ".5e1", 5.0), ("rope_max_m", "7.", 7.0),
    ("rope_max_m", Fraction(5, 2), 2.5), ("rope_max_m", " 3 ", 3.0),
]


@pytest.mark.parametrize("name,value,expected", GOOD)
def test_good_values(name, value, expected):
    got = WINCH.resolve({name: value})[name]
    assert got == expected and type(got) is type(expected)


BAD = [
    # bool: only exactly 0 or 1
    ("brake_enable", 0.5, "brake_enable is a flag: 0 or 1, got 0.5"),
    ("brake_enable", 1.5, "brake_enable is a flag: 0 or 1, got 1.5"),
    ("brake_enable", 2, "brake_enable is a flag: 0 or 1, got 2"),
    ("brake_enable", -1, "brake_enable is a flag: 0 or 1, got -1"),
    ("brake_enable", "0.5", "brake_enable is a flag: 0 or 1, got 0.5"),
    ("brake_enable", "2", "brake_enable is a flag: 0 or 1, got 2"),
    ("brake_enable", "maybe", "brake_enable is a flag"),
    ("brake_enable", "", "brake_enable is a flag"),
    ("brake_enable", math.nan, "brake_enable is a flag"),
    ("brake_enable", None, "brake_enable is a flag"),
    # enum: a label or an exact index
    ("mode", 1.5, "mode is one of manual, auto, tension (or index 0..2), got 1.5"),
    ("mode", 3, "mode is one of manual, auto, tension"),
    ("mode", -1, "mode is one of manual, auto, tension"),
    ("mode", "magic", "mode is one of manual, auto, tension"),
    ("mode", "1.5", "got 1.5"),
    ("mode", True, "mode is one of"),
    ("mode", math.inf, "mode is one of"),
    # int: integral and in range
    ("valve_dead_ms", 3.5, "valve_dead_ms is an integer (ms), got 3.5"),
    ("valve_dead_ms", "3.5", "valve_dead_ms is an integer (ms), got 3.5"),
    ("valve_dead_ms", 51, "valve_dead_ms=51 out of range [0, 50] ms"),
    ("valve_dead_ms", -1, "valve_dead_ms=-1 out of range [0, 50] ms"),
    ("valve_dead_ms", "1_0", "valve_dead_ms: '1_0' is not a number"),
    ("valve_dead_ms", "0x10", "is not a number"),
    ("valve_dead_ms", True, "valve_dead_ms is an integer, got True"),
    ("valve_dead_ms", math.nan, "valve_dead_ms: nan is not a finite number"),
    ("valve_dead_ms", "9" * 30, "valve_dead_ms=999"),
    ("valve_dead_ms", "9" * 5000, "valve_dead_ms=999"),
    # real: finite and in range
    ("rope_max_m", math.nan, "rope_max_m: nan is not a finite number"),
    ("rope_max_m", math.inf, "rope_max_m: inf is not a finite number"),
    ("rope_max_m", -math.inf, "not a finite number"),
    ("rope_max_m", "nan", "rope_max_m: nan is not a finite number"),
    ("rope_max_m", "-Infinity", "not a finite number"),
    ("rope_max_m", 0.5, "rope_max_m=0.5 out of range [1, 500] m"),
    ("rope_max_m", 500.0001, "rope_max_m=500.0001 out of range"),
    ("rope_max_m", "1e999", "rope_max_m=1e999 out of range"),
    ("rope_max_m", 2**100, "rope_max_m=1267650600228229401496703205376 out of range"),
    ("rope_max_m", "1_0", "rope_max_m: '1_0' is not a number"),
    ("rope_max_m", "abc", "rope_max_m: 'abc' is not a number"),
    ("rope_max_m", "", "rope_max_m: '' is not a number"),
    ("rope_max_m", "1e", "is not a number"),
    ("rope_max_m", "١٠", "is not a number"),  # Arabic-Indic digits: float() takes them
    ("rope_max_m", "1\n2", "is not a number"),
    ("rope_max_m", [1], "rope_max_m is a real number, got list [1]"),
    ("rope_max_m", None, "rope_max_m is a real number, got NoneType"),
    ("rope_max_m", False, "rope_max_m is a real number, got False"),
    # unknown names: the closest declared names are suggested
    ("rope_max", 1, "rope_max is not a known parameter; did you mean rope_max_m?"),
    ("brake_enabled", 1, "brake_enabled is not a known parameter; did you mean brake_enable"),
    ("zzz", 1, "zzz is not a known parameter"),
]


@pytest.mark.parametrize("name,value,needle", BAD,
                         ids=[f"{n}-{i}" for i, (n, _, _) in enumerate(BAD)])
def test_bad_values_give_one_line_naming_the_parameter(name, value, needle):
    msg = refusal(WINCH.resolve, {name: value})
    assert msg.startswith(name), msg
    assert needle in msg, msg
    assert len(msg) < 200


def test_huge_integer_is_refused_without_converting_it_to_text():
    msg = refusal(WINCH.resolve, {"rope_max_m": 10**5000})  # str() of it raises ValueError
    assert msg == "rope_max_m=an integer of 16610 bits out of range [1, 500] m"


@pytest.mark.parametrize("overrides,names,needle", [
    ({"pull_lo_kn": 30}, ("pull_lo_kn=30", "pull_hi_kn=20"),
     "pull_lo_kn=30 must be less than pull_hi_kn=20"),
    ({"pull_lo_kn": 20}, ("pull_lo_kn=20", "pull_hi_kn=20"), "must be less than"),
    ({"pull_set_kn": 25}, ("pull_set_kn=25", "pull_lo_kn=1", "pull_hi_kn=20"),
     "pull_set_kn=25 must lie within [pull_lo_kn=1, pull_hi_kn=20]"),
    ({"pull_set_kn": 0.5}, ("pull_set_kn=0.5",), "must lie within"),
    # a general Rule without a leading field: prefixed with every name=value (enum labels)
    ({"mode": "tension", "brake_enable": "off"}, ("mode=tension", "brake_enable=0"),
     "mode=tension, brake_enable=0: tension mode needs the brake"),
])
def test_rules_name_both_parameters_and_values(overrides, names, needle):
    msg = refusal(WINCH.resolve, overrides)
    assert needle in msg and all(n in msg for n in names), msg


def test_rules_see_all_values_whatever_the_order():
    # each override alone breaks a rule; together they are consistent
    ok = {"pull_set_kn": 30, "pull_hi_kn": 40}
    assert WINCH.resolve(ok)["pull_set_kn"] == 30.0
    assert WINCH.resolve(dict(reversed(ok.items()))) == WINCH.resolve(ok)
    refusal(WINCH.resolve, {"pull_set_kn": 30})


def test_rule_helpers():
    v = {"a": 1.0, "b": 1.0, "c": 2.0}
    ps = {n: real(n, "-", 0.0, 0.0, 9.0, "g", "x") for n in v}
    assert less_than("a", "b").violation(v, ps) == "a=1 must be less than b=1"
    assert at_most("a", "b").violation(v, ps) is None
    assert at_most("c", "b", "why").violation(v, ps) == "c=2 must not exceed b=1 (why)"
    assert not_equal("a", "b").violation(v, ps) == "a=1 must differ from b=1"
    assert not_equal("a", "c").violation(v, ps) is None
    assert within("a", "b", "c").violation(v, ps) is None
    assert within("c", "a", "b").violation(v, ps) == "c=2 must lie within [a=1, b=1]"
    with pytest.raises(ValueError, match="outside"):
        Rule(("a",), bool, "{b} is bad")
    with pytest.raises(ValueError):
        Rule((), bool, "nothing")


# ----------------------------------------------------------------------------- declarations
@pytest.mark.parametrize("make,needle", [
    (lambda: real("x", "-", 5.0, 0.0, 1.0, "g", "d"), "default refused"),
    (lambda: real("x", "-", 0.5, 1.0, 0.0, "g", "d"), "finite interval"),
    (lambda: real("x", "-", 0.5, 0.0, math.inf, "g", "d"), "finite interval"),
    (lambda: integer("x", "-", 1, 0, 2.5, "g", "d"), "integral bounds"),
    (lambda: integer("x", "-", 1.5, 0, 2, "g", "d"), "default refused"),
    (lambda: flag("x", 2, "g", "d"), "flag's default"),
    (lambda: enum("x", (), "a", "g", "d"), "distinct labels"),
    (lambda: enum("x", ("a", "A"), "a", "g", "d"), "distinct labels"),
    (lambda: enum("x", ("a", "1"), "a", "g", "d"), "looks like a number"),
    (lambda: enum("x", ("a", "b"), "c", "g", "d"), "default refused"),
    (lambda: Param("x", "float", 1.0, "g", "d", lo=0, hi=2), "kind"),
    (lambda: Param("x", "real", 1.0, "g", "d"), "needs lo and hi"),
    (lambda: Param("x", "bool", 1, "g", "d", lo=0, hi=1), "no lo/hi"),
    (lambda: Param("not a name", "bool", 1, "g", "d"), "identifier"),
    (lambda: Param("x", "bool", 1, "", "d"), "group"),
    (lambda: ParamSet([flag("x", 1, "g", "d"), flag("x", 0, "g", "d")]), "declared twice"),
    (lambda: ParamSet([flag("x", 1, "g", "d")], [less_than("x", "y")]), "undeclared"),
    (lambda: ParamSet([flag("x", 1, "g", "d"), flag("y", 1, "g", "d")],
                      [less_than("x", "y")]), "default values break a rule"),
])
def test_bad_declarations_fail_at_import_time(make, needle):
    with pytest.raises(ValueError, match=needle):
        make()


@given(st.floats(1.0, 500.0))
def test_any_real_in_range_round_trips_through_text(x):
    assert WINCH.resolve({"rope_max_m": repr(x)})["rope_max_m"] == x
    assert WINCH.resolve({"rope_max_m": x})["rope_max_m"] == x


@given(st.integers(0, 50))
def test_any_int_in_range_round_trips_through_text(n):
    assert WINCH.resolve({"valve_dead_ms": str(n)})["valve_dead_ms"] == n


# ----------------------------------------------------------------------------- listing
def test_table_rows_and_json():
    rows = WINCH.table()
    assert all(isinstance(r, Row) and all(isinstance(f, str) for f in r) for r in rows)
    by = {r.name: r for r in rows}
    assert by["mode"] == Row("mode", "enum", "auto", "-", "manual|auto|tension", "control",
                             "control mode")
    assert by["brake_enable"][1:5] == ("bool", "1", "-", "0|1")
    assert by["valve_dead_ms"].range == "[0, 50]" and by["rope_max_m"].default == "120"
    d = json.loads(json.dumps(WINCH.to_dict()))
    assert [e["name"] for e in d] == list(WINCH.names)
    e = {x["name"]: x for x in d}
    assert e["mode"]["default"] == "auto" and e["mode"]["choices"] == ["manual", "auto", "tension"]
    assert e["brake_enable"]["default"] is True and e["brake_enable"]["lo"] is None
    assert e["valve_dead_ms"]["lo"] == 0 and isinstance(e["valve_dead_ms"]["hi"], int)
    assert e["rope_max_m"] == {"name": "rope_max_m", "kind": "real", "default": 120.0,
                               "unit": "m", "lo": 1.0, "hi": 500.0, "choices": [],
                               "group": "geometry", "doc": "rope length"}


def test_format_table_groups_in_declaration_order_with_aligned_columns():
    text = WINCH.format_table()
    lines = text.splitlines()
    headers = [ln[:-1] for ln in lines if ln.endswith(":") and not ln.startswith(" ")]
    assert headers == ["supervision", "control", "valve", "geometry"] == list(WINCH.groups())
    assert lines[0].split() == ["name", "type", "default", "unit", "range/choices", "meaning"]
    col = lines[0].index("meaning")
    for r in WINCH.table():
        (ln,) = [ln for ln in lines if ln.startswith(f"  {r.name} ")]
        assert ln[col:] == r.doc and ln.split()[1:3] == [r.kind, r.default], ln
        assert ln.index(r.range) == lines[0].index("range/choices")
    assert all(len(ln) <= 100 for ln in lines)


def test_format_table_wraps_long_docs_under_the_meaning_column():
    long = ParamSet([real("x", "-", 1.0, 0.0, 2.0, "g", "word " * 60)])
    lines = long.format_table(width=90).splitlines()
    col = lines[0].index("meaning")
    body = lines[3:]
    assert len(body) > 3 and all(len(ln) <= 90 for ln in body)
    assert " ".join(ln[col:] for ln in body) == " ".join(["word"] * 60)
    narrow = long.format_table(width=10).splitlines()  # the meaning keeps 40 columns
    assert max(map(len, narrow)) <= col + 40 and len(narrow) > len(lines)
    assert all(ln[:col].strip() == "" and ln[col] != " " for ln in body[1:])


# ----------------------------------------------------------------------------- the ETB port
ETB_KINDS = {
    "pos_i_enable": "bool", "shaper_enable": "bool", "ff_dynamic_enable": "bool",
    "friction_mode": "enum", "adapt_enable": "bool", "adapt_model": "enum", "adapt_init": "enum",
    "tps_range_lo": "int", "tps_range_hi": "int", "tps_plaus_ms": "int",
    "init_valid_ms": "int", "rx_timeout_periods": "int", "secoc": "bool", "secoc_key_id": "int",
}


def test_etb_kinds_groups_and_docs():
    assert set(PARAMS.groups()) == set(ETB_GROUPS)
    for p in PARAMS:
        assert p.kind == ETB_KINDS.get(p.name, "real"), p.name
        assert p.group in ETB_GROUPS and len(p.doc) > 30, p.name
        assert p.kind in KINDS
    assert PARAMS["friction_mode"].choices == ("off", "coulomb", "stribeck", "adaptive")
    for n in ("tps1_count_0", "tps1_count_100", "tps2_count_0", "tps2_count_100"):
        assert PARAMS[n].kind == "real"  # half counts are calibration points
    assert calibration.resolve is not None and calibration.CalibrationError is CalibrationError


def test_etb_resolved_types():
    v = resolve()
    for name, value in v.items():
        want = float if PARAMS[name].kind == "real" else int
        assert type(value) is want, name
    assert v["friction_mode"] == 2 and v["pos_i_enable"] == 1 and v["tps_range_lo"] == 205
    assert resolve({"friction_mode": "coulomb"})["friction_mode"] == 1
    assert resolve({"friction_mode": 0.0, "pos_i_enable": 0.0}) == {
        **v, "friction_mode": 0, "pos_i_enable": 0}
    assert resolve({"tps1_count_0": "409.5"})["tps1_count_0"] == 409.5


@pytest.mark.parametrize("overrides,names", [
    ({"pos_i_enable": 0.5}, ("pos_i_enable",)),
    ({"shaper_enable": 2}, ("shaper_enable",)),
    ({"friction_mode": 1.5}, ("friction_mode",)),
    ({"friction_mode": "viscous"}, ("friction_mode",)),
    ({"tps_range_lo": 204.5}, ("tps_range_lo",)),
    ({"tps_plaus_ms": "20.5"}, ("tps_plaus_ms",)),
    ({"rx_timeout_periods": 1}, ("rx_timeout_periods",)),
    ({"duty_max": math.nan}, ("duty_max",)),
    ({"pos_bandwith_hz": 3}, ("pos_bandwith_hz", "pos_bandwidth_hz")),
    ({"tps_range_lo": 3000, "tps_range_hi": 2000}, ("tps_range_lo=3000", "tps_range_hi=2000")),
    ({"tps_range_lo": 2000, "tps_range_hi": 2000}, ("tps_range_lo=2000", "tps_range_hi=2000")),
    ({"tps1_count_0": 3685.5}, ("tps1_count_0=3685.5", "tps1_count_100=3685.5")),
    ({"tps2_count_100": "3685.5"}, ("tps2_count_0=3685.5", "tps2_count_100=3685.5")),
    ({"tps1_count_0": 100}, ("tps1_count_0=100", "tps_range_lo=205")),
    ({"tps2_count_0": 4000}, ("tps2_count_0=4000", "tps_range_hi=3890")),
    ({"tps_range_hi": 3000}, ("tps1_count_100=3685.5", "tps_range_hi=3000")),
    ({"tps_range_lo": 500}, ("tps1_count_0=409.5", "tps_range_lo=500")),
    ({"friction_fc_a": 1.0}, ("friction_fc_a=1", "friction_fs_a=0.964")),
    ({"friction_fs_a": 0.5}, ("friction_fc_a=0.7415", "friction_fs_a=0.5")),
])
def test_etb_refusals(overrides, names):
    msg = refusal(build_calibration, overrides)
    assert msg.startswith(names[0].split("=")[0]), msg
    assert all(n in msg for n in names), msg


def test_etb_edge_values_accepted():
    assert resolve({"friction_fc_a": 0.964})["friction_fc_a"] == 0.964  # Fc == Fs allowed
    # calibration points exactly on the band edges are valid
    cal = build_calibration({"tps_range_lo": 409, "tps1_count_0": 409, "tps2_count_100": 409})
    assert cal.tps.range_lo == 409 and cal.tps.c0_1 == 409


def test_default_calibration_records_are_pinned():
    """The records the default calibration builds, literally (changed on purpose only: last
    for the plant inertia correction, J 2.1e-3 -> 3.38e-3 kg m^2, and the shaper retune)."""
    cal = build_calibration()
    assert cal.vel_d == VelocityParams(alpha_q15=10304)
    assert cal.vel_fric == VelocityParams(alpha_q15=2979)
    assert cal.shaper == ShaperParams(enabled=1, vmax_q22=4613734, acc_q22=167772,
                                      dec_q22=209715)
    assert cal.pid == PidParams(kp_q16=1486, ki_t_q32=962880, kd_q20=9133, i_enable=1,
                                out_min_q10=-8192, out_max_q10=8192)
    assert cal.current == CurrentPiParams(kp_q12=1788, ki_q12=3072, kemf_q20=6308,
                                          duty_max_q15=29491)
    assert cal.spring == SpringFfParams(k_q16=234, preload_q10=1059, lh_q8=2048, band_log2=6)
    assert cal.inertia == InertiaFfParams(j_q24=2326, b_q24=6056)
    assert cal.ff_dynamic_enable == 0
    assert cal.friction == FrictionParams(
        mode=2, fc_q10=759, fs_q10=987, v_db_q8=5120, e_db_q8=26, table_dx_log2=5,
        stribeck_q15=(32768, 31740, 28844, 24593, 19673, 14765, 10397, 6869, 4257, 2476, 1351,
                      691, 332, 150, 63, 25, 9, 3, 1) + (0,) * 14, plan_alpha_q15=1937)
    assert cal.tps == DualSensorParams(c0_1=410, gain1_q16=512125, c0_2=3686,
                                       gain2_q16=-512125, range_lo=205, range_hi=3890,
                                       plaus_q8=1280, plaus_ticks=20)
    assert (cal.i_limit_q10, cal.rx_timeout_periods, cal.init_valid_ticks) == (8192, 10, 20)
    assert cal.adapt == FrictionAdaptParams(
        enable=1, svf=SvfParams(c1_q24=264935, c2_q24=2951602), g2_q16=9084558,
        g1_q24=6055984, g0_q32=15324710, lh_q8=2048, lh_band_q8=256, pos_lo_q8=512,
        pos_hi_q8=25088, v_db_q24=335544, hold_ticks=50, stribeck=0,
        table_dx_log2=cal.friction.table_dx_log2, stribeck_q15=cal.friction.stribeck_q15,
        rls=RlsParams(n=2, lambda_q30=1073383910, inv_lambda_q30=1074099857,
                      p0_q30=1073741824, p_min_q30=1074, p_max_q30=1073741824,
                      trace_max_q30=1073741824, theta_lo_q24=(0, 0),
                      theta_hi_q24=(65431142, 65431142)),
        init_q24=(12440306, 17347641, 16173236), out_alpha_q15=163, fs_ratio_q12=5325)
    assert dataclasses.astuple(calibration.design().pid) == pytest.approx(
        (0.02268008669239762,
         0.22418795371056632, 0.008709710711366213, 0.002180151530503212),
        rel=1e-15)
    # every integer record field is an int (flags/enums resolve to ints, not floats)
    def ints(rec) -> None:
        for g in dataclasses.fields(rec):
            val = getattr(rec, g.name)
            if dataclasses.is_dataclass(val):
                ints(val)
            else:
                assert all(type(x) is int for x in (val if isinstance(val, tuple) else (val,)))

    for f in dataclasses.fields(cal):
        if dataclasses.is_dataclass(getattr(cal, f.name)):
            ints(getattr(cal, f.name))


def test_text_and_number_overrides_build_the_same_records():
    a = build_calibration({"pos_i_enable": "off", "friction_mode": "Coulomb",
                           "tps_plaus_ms": "25", "duty_max": "0.8"})
    b = build_calibration({"pos_i_enable": 0.0, "friction_mode": 1.0,
                           "tps_plaus_ms": 25.0, "duty_max": 0.8})
    assert a == b and a.pid.i_enable == 0 and a.friction.mode == 1 and a.tps.plaus_ticks == 25


# ----------------------------------------------------------------------------- the CLI
def one_error_line(r) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


@pytest.mark.parametrize("sets,names", [
    (["pos_i_enable=0.5"], ("pos_i_enable is a flag",)),
    (["friction_mode=1.5"], ("friction_mode", "off, coulomb, stribeck, adaptive")),
    (["tps_range_lo=3000", "tps_range_hi=2000"], ("tps_range_lo=3000", "tps_range_hi=2000")),
    (["tps1_count_0=3685.5"], ("tps1_count_0=3685.5", "tps1_count_100=3685.5")),
    (["tps2_count_0=409.5"], ("tps2_count_0=409.5", "tps2_count_100=409.5")),
    (["tps_plaus_ms=3.5"], ("tps_plaus_ms is an integer",)),
    (["duty_max=1_0"], ("duty_max", "not a number")),
    (["friction_fc_a=2"], ("friction_fc_a=2", "friction_fs_a=0.964")),
    (["pos_i_enabel=1"], ("pos_i_enabel", "pos_i_enable")),
])
def test_cli_refuses_bad_sets_with_one_line(tmp_path, sets, names):
    args = [a for s in sets for a in ("--set", s)]
    r = hil("run", "etb", "--duration", "0.1", "--no-plot", "--out", str(tmp_path / "o"), *args,
            env=_env(tmp_path))
    line = one_error_line(r)
    assert line.startswith("error: " + names[0].split("=")[0].split()[0]), line
    assert all(n in line for n in names), line
    assert not (tmp_path / "o").exists()  # refused before anything started


def test_cli_set_friction_mode_by_label_runs(tmp_path):
    out = tmp_path / "o"
    r = hil("run", "etb", "--duration", "0.3", "--no-plot", "--transport", "unix", "--channel",
            "paramtest", "--set", "friction_mode=coulomb", "--set", "pos_i_enable=on",
            "--json", "--out", str(out), env=_env(tmp_path))
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["compensation"] == "coulomb" and m["final_state"] == "RUN"
    cfg = json.loads((out / "run_config.json").read_text())
    assert cfg["sets"] == {"friction_mode": "coulomb", "pos_i_enable": "on"}  # text to the child


def test_cli_params_lists_groups_and_types():
    r = hil("params")
    assert r.returncode == 0 and r.stderr == ""
    lines = r.stdout.splitlines()
    for g in ETB_GROUPS:
        assert f"{g}:" in lines, g
    for word in ("type", "bool", "enum", "int", "real", "off|coulomb|stribeck", "[0, 4095]",
                 "%/s^2/A"):
        assert word in r.stdout, word
    row = next(ln for ln in lines if ln.split()[:1] == ["tps_range_lo"])
    assert row.split()[:5] == ["tps_range_lo", "int", "205", "count", "[0,"]
    assert all(p.name in r.stdout for p in PARAMS)


def test_cli_params_json():
    r = hil("params", "--json")
    assert r.returncode == 0
    d = json.loads(r.stdout)
    assert d == PARAMS.to_dict()
    fm = next(e for e in d if e["name"] == "friction_mode")
    assert fm["kind"] == "enum" and fm["default"] == "stribeck" and fm["group"] == "friction"
