"""Bad command lines and files, as a reliability campaign throws them: each one is refused before
any process starts, with exactly one ``error:`` line, a non-zero exit status, no traceback and
nothing left behind (no node process, no socket)."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.clihelp import REPO, node_processes

GOOD_CSV = "t_s,setpoint_pct\n0,10\n1,60\n"


@dataclass(frozen=True)
class Case:
    name: str
    args: tuple[str, ...]  # after `hil`; {d} is the case's own directory
    needle: str  # a word the error line must contain (the user's input or the reason)
    files: dict[str, str] = field(default_factory=dict)  # name -> text, written under {d}
    env: dict[str, str] = field(default_factory=dict)
    setup: Callable[[Path], None] | None = None
    exit_status: int = 2


def _run(*more: str) -> tuple[str, ...]:
    return ("run", "etb", "--duration", "0.2", "--out", "{d}/o", *more)


def _wrun(*more: str) -> tuple[str, ...]:
    return ("run", "winch", "--duration", "0.2", "--out", "{d}/o", *more)


def _csv(text: str) -> dict[str, str]:
    return {"p.csv": text}


def _plant(text: str) -> dict[str, str]:
    return {"plant.toml": text + "\n"}


PLANT = ("--plant", "{d}/plant.toml")


def _fifo(d: Path) -> None:
    os.mkfifo(d / "p.csv")


def _metrics_dir(d: Path) -> None:
    (d / "o" / "metrics.json").mkdir(parents=True)


def _out_is_file(d: Path) -> None:
    (d / "o").write_text("a file\n")


def _dbc_dir(text: str) -> Callable[[Path], None]:
    def setup(d: Path) -> None:
        (d / "dbc").mkdir()
        etb = (REPO / "dbc" / "etb.dbc").read_text()
        bench = (REPO / "dbc" / "bench.dbc").read_text()
        (d / "dbc" / "bench.dbc").write_text(bench)
        (d / "dbc" / "etb.dbc").write_text(text.replace("{ETB}", etb))
    return setup


def _duplicate_id_dbc(d: Path) -> None:
    _dbc_dir("{ETB}")(d)
    etb = (d / "dbc" / "etb.dbc").read_text()
    extra = "\nBO_ 256 DUPLICATE: 8 ETB_PLANT\n SG_ X : 0|8@1+ (1,0) [0|255] \"\" ETB_ECU\n"
    (d / "dbc" / "etb.dbc").write_text(etb + extra)


def _dbc_is_dir(d: Path) -> None:
    (d / "dbc").mkdir()
    (d / "dbc" / "bench.dbc").write_text((REPO / "dbc" / "bench.dbc").read_text())
    (d / "dbc" / "etb.dbc").mkdir()


DBC = {"HIL_DBC_DIR": "{d}/dbc"}

CASES = [
    # --- the command line itself
    Case("no-command", (), "required"),
    Case("unknown-command", ("fly",), "fly"),
    Case("no-target", ("run",), "required"),
    Case("unknown-target", ("run", "boat"), "boat"),
    Case("unknown-option", _run("--warp"), "--warp"),
    Case("option-without-value", _run("--seed"), "--seed"),
    Case("profile-and-csv", _run("--profile", "step", "--profile-csv", "x.csv"), "not allowed"),
    # --- duration
    Case("duration-zero", _run("--duration", "0"), "--duration"),
    Case("duration-negative", _run("--duration", "-1"), "--duration"),
    Case("duration-nan", _run("--duration", "nan"), "--duration"),
    Case("duration-inf", _run("--duration", "inf"), "--duration"),
    Case("duration-huge", _run("--duration", "1e9"), "--duration"),
    Case("duration-text", _run("--duration", "long"), "long"),
    Case("duration-below-one-tick", _run("--duration", "0.0001"), "--duration"),
    # --- seed, mode, profile, target options
    Case("seed-text", _run("--seed", "x"), "'x'"),
    Case("seed-negative", _run("--seed", "-1"), "--seed"),
    Case("mode-unknown", _run("--mode", "warp"), "unknown mode"),
    Case("mode-empty", _run("--mode", ""), "unknown mode"),
    Case("profile-unknown", _run("--profile", "bogus"), "unknown profile 'bogus'"),
    Case("profile-empty", _run("--profile", ""), "unknown profile ''"),
    Case("compensation-unknown", _run("--compensation", "magic"), "unknown compensation"),
    Case("compensation-empty", _run("--compensation", ""), "unknown compensation"),
    # --- output directory
    Case("out-empty", ("run", "etb", "--duration", "0.2", "--out", ""), "--out"),
    Case("out-metrics-is-dir", _run(), "metrics.json", setup=_metrics_dir),
    Case("out-is-a-file", _run(), "output directory", setup=_out_is_file),
    Case("out-unwritable", ("run", "etb", "--duration", "0.2", "--out", "/proc/hil-out"),
         "/proc/hil-out"),
    Case("out-under-a-file", ("run", "etb", "--duration", "0.2", "--out", "/etc/hostname/o"),
         "output directory"),
    # --- transport and channel
    Case("transport-unknown", _run("--transport", "carrier-pigeon"), "carrier-pigeon"),
    Case("transport-empty", _run("--transport", ""), "transport"),
    Case("channel-empty", _run("--channel", ""), "channel"),
    Case("channel-space", _run("--transport", "unix", "--channel", "a b"), "'a b'"),
    Case("channel-slash", _run("--transport", "unix", "--channel", "../etc"), "'../etc'"),
    Case("channel-too-long", _run("--transport", "unix", "--channel", "c" * 200), "channel"),
    Case("channel-newline", _run("--transport", "unix", "--channel", "a\nb"), "channel"),
    Case("socketcan-network-iface", _run("--transport", "socketcan", "--channel", "lo"), "lo"),
    Case("can-interface-bogus", _run(), "bogusif", env={"CAN_INTERFACE": "bogusif"}),
    Case("hil-targets-bogus", _run(), "nosuchtarget", env={"HIL_TARGETS": "nosuchtarget"}),
    # --- --set
    Case("set-unknown", _run("--set", "no_such_param=1"), "no_such_param"),
    Case("set-no-equals", _run("--set", "duty_max"), "NAME=VALUE"),
    Case("set-no-name", _run("--set", "=1"), "NAME=VALUE"),
    Case("set-text", _run("--set", "pos_bandwidth_hz=abc"), "not a number"),
    Case("set-empty-value", _run("--set", "pos_bandwidth_hz="), "pos_bandwidth_hz"),
    Case("set-nan", _run("--set", "pos_bandwidth_hz=nan"), "pos_bandwidth_hz"),
    Case("set-inf", _run("--set", "pos_bandwidth_hz=inf"), "pos_bandwidth_hz"),
    Case("set-out-of-range", _run("--set", "duty_max=7"), "out of range"),
    Case("set-negative", _run("--set", "duty_max=-0.5"), "duty_max"),
    Case("set-fraction-for-count", _run("--set", "tps1_count_0=3685.5"), "tps1_count_0"),
    Case("set-zero-span", _run("--set", "tps1_count_0=3685"), "tps1"),
    Case("set-bad-choice", _run("--set", "friction_mode=magic"), "friction_mode"),
    Case("set-bad-bool", _run("--set", "pos_i_enable=maybe"), "pos_i_enable"),
    Case("set-derived-too-slow", _run("--set", "pos_bandwidth_hz=0.5", "--set",
                                      "pos_phase_margin_deg=30", "--set",
                                      "pos_loop_delay_ms=0"), "too slow"),
    # --- --fault
    Case("fault-unknown", _run("--fault", "meteor@1"), "unknown fault"),
    Case("fault-no-time", _run("--fault", "plant-stop"), "plant-stop"),
    Case("fault-needs-value", _run("--fault", "crc-corrupt@0.1"), "needs a value"),
    Case("fault-takes-no-value", _run("--fault", "plant-stop:3@0.1"), "takes no value"),
    Case("fault-zero-count", _run("--fault", "crc-corrupt:0@0.1"), "whole number"),
    Case("fault-fraction-count", _run("--fault", "counter-repeat:1.5@0.1"), "whole number"),
    Case("fault-inf-value", _run("--fault", "sensor-drop:inf@0.1"), "sensor-drop"),
    Case("fault-negative-time", _run("--fault", "plant-stop@-1"), "-1"),
    Case("fault-nan-time", _run("--fault", "plant-stop@nan"), "nan"),
    Case("fault-huge-time", _run("--fault", "plant-stop@1e308"), "1e308"),
    Case("fault-after-end", _run("--fault", "plant-stop@5"), "after the run's end"),
    Case("fault-target-kind-no-value", _run("--fault", "tps2-offset@0.1"), "needs a value"),
    Case("fault-friction-scale-zero", _run("--fault", "friction-scale:0@0.1"), "F > 0"),
    Case("fault-friction-scale-negative", _run("--fault", "friction-scale:-2@0.1"), "F > 0"),
    Case("fault-friction-scale-text", _run("--fault", "friction-scale:lots@0.1"), "'lots'"),
    Case("fault-friction-scale-huge", _run("--fault", "friction-scale:1e6@0.1"), "at most"),
    Case("fault-friction-scale-no-value", _run("--fault", "friction-scale@0.1"),
         "needs a value"),
    Case("fault-friction-scale-period", _run("--fault", "friction-scale:2/1@0.1"), "'2/1'"),
    Case("fault-preload-scale-zero", _run("--fault", "preload-scale:0@0.1"), "F > 0"),
    Case("fault-drift-zero-factor", _run("--fault", "friction-drift:0/1@0.1"), "F > 0"),
    Case("fault-drift-zero-period", _run("--fault", "friction-drift:1.1/0@0.1"), "S > 0"),
    Case("fault-drift-negative-period", _run("--fault", "friction-drift:1.1/-5@0.1"), "S > 0"),
    Case("fault-drift-text-period", _run("--fault", "friction-drift:1.1/soon@0.1"), "'soon'"),
    Case("fault-drift-empty-period", _run("--fault", "friction-drift:1.1/@0.1"), "''"),
    Case("fault-drift-nan", _run("--fault", "friction-drift:nan@0.1"), "'nan'"),
    # --- --plant (a plant parameter file)
    Case("plant-missing-file", _run(*PLANT), "no such plant file"),
    Case("plant-not-toml", _run(*PLANT), "not a TOML file", files=_plant("coulomb = ")),
    Case("plant-unknown-key", _run(*PLANT), "coulom is not a known parameter; did you mean "
         "coulomb", files=_plant("coulom = 0.3")),
    Case("plant-text-for-number", _run(*PLANT), "coulomb takes a number",
         files=_plant('coulomb = "0.3"')),
    Case("plant-bool-for-number", _run(*PLANT), "km takes a number", files=_plant("km = true")),
    Case("plant-table", _run(*PLANT), "motor is not a known parameter",
         files=_plant("[motor]\nkm = 0.4")),
    Case("plant-fraction-for-int", _run(*PLANT), "substeps", files=_plant("substeps = 2.5")),
    Case("plant-zero-inertia", _run(*PLANT), "plate_inertia=0 out of range",
         files=_plant("plate_inertia = 0.0")),
    Case("plant-negative-friction", _run(*PLANT), "coulomb=-0.1 out of range",
         files=_plant("coulomb = -0.1")),
    Case("plant-nan", _run(*PLANT), "viscous: nan", files=_plant("viscous = nan")),
    Case("plant-static-below-coulomb", _run(*PLANT),
         "plant.toml: static=0.2 must be at least coulomb", files=_plant("static = 0.2")),
    Case("plant-tps-no-slope", _run(*PLANT), "tps1_v_closed=4.5 must differ from tps1_v_open",
         files=_plant("tps1_v_closed = 4.5")),
    Case("plant-tps-above-vref", _run(*PLANT), "tps1_v_open=4.5 must not exceed adc_vref=3.3",
         files=_plant("adc_vref = 3.3")),
    Case("plant-bus-format-field", _run(*PLANT), "adc_max is not a known parameter",
         files=_plant("adc_max = 1023")),
    # --- --profile-csv
    Case("csv-missing", _run("--profile-csv", "{d}/MISSING.csv"), "MISSING.csv"),
    Case("csv-empty", _run("--profile-csv", "{d}/p.csv"), "p.csv", files=_csv("")),
    Case("csv-header-only", _run("--profile-csv", "{d}/p.csv"), "p.csv",
         files=_csv("t_s,setpoint_pct\n")),
    Case("csv-wrong-header", _run("--profile-csv", "{d}/p.csv"), "t_s,setpoint_pct",
         files=_csv("time,value\n0,10\n")),
    Case("csv-text-value", _run("--profile-csv", "{d}/p.csv"), "p.csv:3",
         files=_csv("t_s,setpoint_pct\n0,10\n0.5,abc\n")),
    Case("csv-underscore-number", _run("--profile-csv", "{d}/p.csv"), "p.csv:3",
         files=_csv("t_s,setpoint_pct\n0,10\n0.5,1_0\n")),
    Case("csv-nan", _run("--profile-csv", "{d}/p.csv"), "p.csv:3",
         files=_csv("t_s,setpoint_pct\n0,10\n0.5,nan\n")),
    Case("csv-time-backwards", _run("--profile-csv", "{d}/p.csv"), "p.csv",
         files=_csv("t_s,setpoint_pct\n0,10\n0.5,20\n0.2,30\n")),
    Case("csv-out-of-range", _run("--profile-csv", "{d}/p.csv"), "p.csv",
         files=_csv("t_s,setpoint_pct\n0,10\n0.5,150\n")),
    Case("csv-too-few-columns", _run("--profile-csv", "{d}/p.csv"), "p.csv:2",
         files=_csv("t_s,setpoint_pct\n0\n")),
    Case("csv-binary", _run("--profile-csv", "{d}/p.csv"), "p.csv",
         files=_csv("\x00\x01\x02garbage\xff\n")),
    Case("csv-dev-zero", _run("--profile-csv", "/dev/zero"), "/dev/zero"),
    Case("csv-fifo", _run("--profile-csv", "{d}/p.csv"), "p.csv", setup=_fifo),
    Case("csv-directory", _run("--profile-csv", "{d}"), "is a directory"),
    # --- DBC files
    Case("dbc-dir-missing", _run(), "DBC", env={"HIL_DBC_DIR": "{d}/nowhere"}),
    Case("dbc-syntax-error", _run(), "etb.dbc", env=DBC, setup=_dbc_dir("BO_ this is not a dbc")),
    Case("dbc-empty", _run(), "etb.dbc", env=DBC, setup=_dbc_dir("")),
    Case("dbc-duplicate-id", _run(), "0x100 twice", env=DBC, setup=_duplicate_id_dbc),
    Case("dbc-is-a-directory", _run(), "etb.dbc", env=DBC, setup=_dbc_is_dir),
    Case("dbc-missing-message", _run(), "ETB_SENSORS", env=DBC,
         setup=_dbc_dir("{ETB}".replace("{ETB}", "VERSION \"\"\n"))),
    # --- the winch (and two targets on one bus)
    Case("winch-unknown-profile", _wrun("--profile", "tsunami"), "tsunami"),
    Case("winch-csv-bad-header", _wrun("--profile-csv", "{d}/p.csv"), "t_s,heave_m",
         files=_csv("t_s,setpoint_pct\n0,0\n1,0.5\n")),
    Case("winch-csv-not-a-number", _wrun("--profile-csv", "{d}/p.csv"), "p.csv",
         files=_csv("t_s,heave_m\n0,0\n1,high\n")),
    Case("winch-csv-beyond-range", _wrun("--profile-csv", "{d}/p.csv"), "p.csv",
         files=_csv("t_s,heave_m\n0,0\n1,40\n")),
    Case("winch-hs-out-of-range", _wrun("--profile", "jonswap", "--hs", "-1"), "hs"),
    Case("winch-tp-on-testcase", _wrun("--profile", "testcase", "--tp", "9"), "tp"),
    Case("winch-set-out-of-range", _wrun("--set", "dither_hz=900"), "dither_hz"),
    Case("winch-set-deadband-inverted", _wrun("--set", "deadband_lo_v=8"), "deadband"),
    Case("winch-plant-out-of-range", _wrun(*PLANT), "drum_diameter_m",
         files=_plant("drum_diameter_m = -1")),
    Case("winch-fault-etb-only", _wrun("--fault", "tps2-offset:5@0.1"), "tps2-offset"),
    Case("winch-fault-bad-value", _wrun("--fault", "spool-stuck:x@0.1"), "spool-stuck"),
    Case("etb-fault-winch-only", _run("--fault", "load-step:500@0.1"), "load-step"),
    Case("system-unknown-member-set", ("run", "etb+winch", "--duration", "0.2", "--out",
                                       "{d}/o", "--set", "boat.x=1"), "boat.x=1"),
    Case("system-member-bad-set", ("run", "etb+winch", "--duration", "0.2", "--out", "{d}/o",
                                   "--set", "winch.dither_hz=900"), "dither_hz"),
    Case("characterize-unknown-experiment", ("characterize", "winch", "wobble"), "wobble"),
    # --- the other commands
    Case("busload-unknown-target", ("busload", "boat"), "boat"),
    Case("params-unknown-target", ("params", "boat"), "boat"),
    Case("plant-params-unknown-target", ("plant-params", "boat"), "boat"),
    Case("bound-bad-number", ("bound", "--from-pct", "x"), "'x'"),
    Case("bound-beyond-travel", ("bound", "--to-pct", "150"), "--to-pct"),
    Case("bound-no-step", ("bound", "--from-pct", "30", "--to-pct", "30"), "no step"),
    Case("bound-duty-zero", ("bound", "--duty-max", "0"), "--duty-max"),
    Case("bound-duty-nan", ("bound", "--duty-max", "nan"), "--duty-max"),
    Case("bench-zero-duration", ("bench", "--duration", "0"), "--duration"),
    Case("bench-zero-winch-duration", ("bench", "--only", "winch-tick", "--winch-duration", "0"),
         "--winch-duration"),
    Case("bench-unknown-part", ("bench", "--only", "throttle"), "throttle"),
    # --- flashing: the run's --flash, --key, --nvm; hil ecu, hil flash, hil diag
    Case("flash-no-at", _run("--flash", "img.bin"), "IMAGE@SECONDS"),
    Case("flash-bad-time", _run("--flash", "img.bin@soon"), "IMAGE@SECONDS"),
    Case("flash-missing-image", _run("--flash", "{d}/nope.bin@0.1"), "no such image"),
    Case("flash-not-an-image", _run("--flash", "{d}/x.bin@0.1"), "x.bin",
         files={"x.bin": "not an image\n"}),
    Case("flash-winch-image-into-etb", _run("--flash", "{d}/w.bin@0.1"), "for winch",
         setup=lambda d: _winch_image(d / "w.bin")),
    Case("flash-after-the-end", _run("--flash", "{d}/e.bin@5"), "after the run's end",
         setup=lambda d: _etb_image(d / "e.bin")),
    Case("flash-realtime", _run("--mode", "realtime", "--flash", "{d}/e.bin@0.1"), "lockstep",
         setup=lambda d: _etb_image(d / "e.bin")),
    Case("run-key-missing", _run("--key", "{d}/nokey"), "nokey"),
    Case("ecu-unknown-target", ("ecu", "--target", "boat", "--channel", "c"), "boat"),
    Case("ecu-bad-duration", ("ecu", "--target", "etb", "--channel", "c", "--duration", "-1"),
         "--duration"),
    Case("ecu-bad-channel", ("ecu", "--target", "etb", "--channel", "../x", "--duration", "1"),
         "'../x'"),
]


def _etb_image(path: Path) -> None:
    from udsbench import image_for

    path.write_bytes(image_for("etb"))


def _winch_image(path: Path) -> None:
    from udsbench import image_for

    path.write_bytes(image_for("winch"))


def _prepare(case: Case, d: Path) -> tuple[list[str], dict[str, str]]:
    d.mkdir(parents=True)
    for name, text in case.files.items():
        (d / name).write_text(text)
    if case.setup:
        case.setup(d)
    args = [a.replace("{d}", str(d)) for a in case.args]
    env = dict(os.environ, HIL_CAN_DIR=str(d / "can"))
    env.update({k: v.replace("{d}", str(d)) for k, v in case.env.items()})
    return args, env


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    """Every case run once, four at a time (each is a fresh `hil` process)."""
    root = tmp_path_factory.mktemp("bad")

    def one(case: Case) -> tuple[subprocess.CompletedProcess, Path]:
        d = root / case.name
        args, env = _prepare(case, d)
        r = subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True,
                           text=True, timeout=120, cwd=REPO, env=env)
        return r, d

    with ThreadPoolExecutor(4) as pool:
        return dict(zip([c.name for c in CASES], pool.map(one, CASES), strict=True))


def test_the_table_is_large_enough():
    assert len(CASES) >= 60 and len({c.name for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_bad_input_is_refused_in_one_line(outcomes, case):
    r, d = outcomes[case.name]
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert case.needle in lines[0], lines[0]
    assert r.returncode == case.exit_status, (r.returncode, r.stderr)
    assert not (d / "o" / "frames.log").exists(), "no run started"
    assert not list(d.glob("can/**/*.sock")), "no socket left"
    assert node_processes(str(d)) == []
    if (d / "p.csv").exists() and stat.S_ISFIFO((d / "p.csv").stat().st_mode):
        assert r.returncode == 2  # it did not block on the FIFO
