"""``hil log split`` and ``hil log plot`` on a real short run's ``frames.log`` and on
hand-written logs: the frames kept are exactly their sender's, python-can reads the result, and
malformed lines, unknown ids, nodes and signals give one clear line."""

from __future__ import annotations

import collections
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

from hil.cli import main as hil_main
from hil.errors import RunError
from hil.logs.tools import find_signal, load_bus, parse_line
from hil.run.config import RunConfig
from hil.run.runner import run

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("logtools") / "run"
    run(RunConfig(target="etb", profile="step", duration_s=0.3, transport="virtual",
                  out=str(out), plot=False))
    return out


def _hil(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    status = hil_main(list(args))
    cap = capsys.readouterr()
    return status, cap.out, cap.err


def _senders(dbc: Path) -> dict[int, list[str]]:
    return {m.frame_id: list(m.senders) for m in cantools.database.load_file(str(dbc)).messages}


def _one_error(status: int, err: str, needle: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert status == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err


# ---------------------------------------------------------------------------------- split
@pytest.mark.parametrize("node", ["ETB_ECU", "ETB_PLANT", "BENCH", "VEHICLE"])
def test_split_keeps_exactly_the_frames_of_one_sender(run_dir: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str],
                                                      node: str) -> None:
    """Every kept frame is of a message ``node`` transmits (bus.dbc's BO_), none of them is
    missing, the order and the lines are the log's, and python-can's candump reader (what
    ``python -m can.player`` replays with) reads it back."""
    log = run_dir / "frames.log"
    out = tmp_path / f"{node}.log"
    status, _, err = _hil(capsys, "log", "split", str(log), "--node", node, "--out", str(out))
    assert status == 0, err
    senders = _senders(run_dir / "bus.dbc")
    mine = [ln for ln in log.read_text().splitlines()
            if node in senders[int(ln.split()[2].split("#")[0], 16)]]
    kept = out.read_text().splitlines()
    assert kept == mine and kept
    msgs = list(can.io.CanutilsLogReader(str(out)))
    assert len(msgs) == len(kept)
    assert all(node in senders[m.arbitration_id] for m in msgs)  # no other sender's frame
    assert f"kept {len(kept)} of" in err and "ids no DBC describes" not in err


def test_the_splits_of_every_sender_make_up_the_log(run_dir: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    log = run_dir / "frames.log"
    every: list[str] = []
    for node in load_bus([run_dir / "bus.dbc"]).nodes:
        out = tmp_path / f"{node}.log"
        assert _hil(capsys, "log", "split", str(log), "--node", node, "--out", str(out))[0] == 0
        every += out.read_text().splitlines()
    assert collections.Counter(every) == collections.Counter(log.read_text().splitlines())


def test_split_refuses_a_frame_of_another_sender(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """A hand-written log with frames of each sender on the project's DBCs: only ETB_ECU's
    remain; remote, error and 29-bit frames on an ECU id are not the ECU's; CAN FD lines and
    python-can's direction flag are read."""
    lines = [
        "(1.000000) can0 101#010203040506",         # ETB_ACTUATION: ETB_ECU
        "(1.000100) can0 100#0102030405060708 R",   # ETB_SENSORS: ETB_PLANT
        "(1.000200) can0 080#0102030405",           # THROTTLE_DEMAND: VEHICLE
        "(1.000300) can0 010#01020304",             # BENCH_SYNC: BENCH
        "(1.000400) can0 200##10102030405060708",   # ETB_STATUS as CAN FD, BRS: ETB_ECU
        "(1.000500) can0 201#R",                    # remote request for ETB_CONTROL
        "(1.000600) can0 00000101#010203040506",    # 29-bit id 0x101: not ETB_ACTUATION
        "(1.000700) can0 20000004#0004000000000000",  # error frame
        "(1.000800) can0 121#01",                   # WINCH_VALVE (winch.dbc): WINCH_ECU
        "",
        "(1.000900) can0 7E8#0102030405060708 T",   # ETB_DIAG_RESP: ETB_ECU
    ]
    log = tmp_path / "mixed.log"
    log.write_text("\n".join(lines) + "\n")
    status, out, err = _hil(capsys, "log", "split", str(log), "--node", "ETB_ECU")
    assert status == 0, err
    assert out.splitlines() == [lines[0], lines[4], lines[10]]  # stdout: the log
    assert "1 remote frames" in err and "1 error frames" in err
    assert "1 frames on 1 ids no DBC describes left out: 0x101" in err
    assert "dbc/bench.dbc" in err and "dbc/winch.dbc" in err  # no bus.dbc beside: the project's
    (tmp_path / "ecu.log").write_text(out)
    msgs = list(can.io.CanutilsLogReader(str(tmp_path / "ecu.log")))
    assert [m.arbitration_id for m in msgs] == [0x101, 0x200, 0x7E8]
    assert msgs[1].is_fd and msgs[1].bitrate_switch


def test_unknown_ids_are_counted_listed_once_and_kept_out(run_dir: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    d = tmp_path / "r"
    d.mkdir()
    shutil.copy(run_dir / "bus.dbc", d / "bus.dbc")
    text = (run_dir / "frames.log").read_text()
    foreign = "".join(f"(9.{i:06d}) hil-1 {fid}#00{i:02d}\n"
                      for i, fid in enumerate(["7FF", "123", "7FF", "123", "123"]))
    (d / "frames.log").write_text(text + foreign)
    status, _, err = _hil(capsys, "log", "split", str(d / "frames.log"), "--node", "ETB_PLANT",
                          "--out", str(d / "plant.log"))
    assert status == 0, err
    assert "5 frames on 2 ids no DBC describes left out: 0x123, 0x7FF" in err
    assert err.count("0x7FF") == 1
    kept = (d / "plant.log").read_text().splitlines()
    assert kept and not [ln for ln in kept if ln.split()[2][:3] in ("7FF", "123")]


@pytest.mark.parametrize("line,needle", [
    ("garbage", "not a candump -L line"),
    ("100#0011", "not a candump -L line"),  # no timestamp, no interface
    ("(1.0) can0 12#00", "3- or 8-digit"),
    ("(1.0) can0 800#00", "above 7FF"),
    ("(1.0) can0 100#0", "hex pairs"),
    ("(1.0) can0 100#001122334455667788", "0 to 8 bytes"),
    ("(1.0) can0 100#GG", "hex pairs"),
    ("(x) can0 100#00", "not a candump -L line"),
    ("(1.0) can0 100##", "flags digit"),
    ("(1.0) can0 100##1001122334455667788", "CAN FD data"),
    ("(1.0) can0 100#R9", "remote"),
    ("(1.0) can0 100", "bad frame"),
])
def test_a_malformed_line_is_one_error_with_its_number(run_dir: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str],
                                                       line: str, needle: str) -> None:
    log = tmp_path / "bad.log"
    good = (run_dir / "frames.log").read_text().splitlines()[:3]
    log.write_text("\n".join([*good, line, *good]) + "\n")
    out = tmp_path / "o.log"
    for cmd in (["split", str(log), "--node", "ETB_ECU", "--out", str(out)],
                ["plot", str(log), "--signals", "Tps1Raw", "--out", str(tmp_path / "p.png")]):
        status, _, err = _hil(capsys, "log", *cmd)
        _one_error(status, err, f"{log}:4: ")
        assert needle in err
    assert not out.exists()  # nothing half-written
    assert not list(tmp_path.glob(".split-*"))


def test_bad_bytes_missing_log_unknown_node_and_bad_dbc(run_dir: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    log = run_dir / "frames.log"
    binary = tmp_path / "bin.log"
    binary.write_bytes(b"(1.0) can0 100#00\n(1.0) can0 100#\xff\xfe\n")
    _one_error(*_hil(capsys, "log", "split", str(binary), "--node", "ETB_ECU")[::2],
               f"{binary}:2: ")
    _one_error(*_hil(capsys, "log", "split", str(tmp_path / "nope.log"), "--node",
                     "ETB_ECU")[::2], "no such file")
    _one_error(*_hil(capsys, "log", "split", str(log), "--node", "ETB_ECUU")[::2],
               "unknown node 'ETB_ECUU'")
    _, _, err = _hil(capsys, "log", "split", str(log), "--node", "ETB_ECUU")
    assert "did you mean ETB_ECU" in err
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ nonsense\n")
    _one_error(*_hil(capsys, "log", "split", str(log), "--node", "ETB_ECU", "--dbc",
                     str(bad))[::2], "cannot parse DBC")
    _one_error(*_hil(capsys, "log", "split", str(log), "--node", "ETB_ECU", "--dbc",
                     str(REPO / "dbc" / "etb.dbc"), "--dbc", str(run_dir / "bus.dbc"))[::2],
               "twice")
    _one_error(*_hil(capsys, "log", "split", str(log), "--node", "ETB_ECU", "--out",
                     str(log))[::2], "is the log being read")


def test_parse_line_reads_what_candump_writes() -> None:
    f = parse_line("(1700000000.123456) vcan0 1ABCDEF0##3" + "00" * 12 + "\n", 7)
    assert (f.can_id, f.extended, f.fd, len(f.data), f.t) == (0x1ABCDEF0, True, True, 12,
                                                               1700000000.123456)
    r = parse_line("(0.5) can1 123#R4", 1)
    assert r.remote and r.data == b"" and not r.extended


def test_as_a_command_no_traceback_and_stdout_is_the_log(run_dir: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "log", "split",
                        str(run_dir / "frames.log"), "--node", "ETB_PLANT"],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() and all(ln.split()[2][:3] in ("100", "110", "080")
                                         for ln in r.stdout.splitlines())
    assert "Traceback" not in r.stderr and len(r.stderr.splitlines()) == 1


# ----------------------------------------------------------------------------------- plot
def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_plot_draws_one_axis_per_signal_with_its_unit(run_dir: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from hil.logs import tools as logtools

    figs = []
    real = logtools.plot_signals

    def spy(series, out, title):  # type: ignore[no-untyped-def]
        figs.append(series)
        return real(series, out, title)

    monkeypatch.setattr(logtools, "plot_signals", spy)
    out = tmp_path / "sig.png"
    status, _, err = _hil(capsys, "log", "plot", str(run_dir / "frames.log"), "--signals",
                          "Tps1Raw,ETB_STATUS.PositionPct,EcuState", "--out", str(out))
    assert status == 0, err
    w, h = _png_size(out)
    assert w > 800 and h > 600
    (series,) = figs
    assert [s.wanted.name for s in series] == ["ETB_SENSORS.Tps1Raw", "ETB_STATUS.PositionPct",
                                               "ETB_STATUS.EcuState"]
    assert len(series[0].t) == 300 and len(series[1].t) == 30  # 1 ms and 10 ms over 0.3 s
    assert series[0].t == sorted(series[0].t) and series[0].t[0] >= 0
    assert {s.wanted.signal.unit for s in series} >= {"count", "%"}
    assert "ETB_SENSORS.Tps1Raw 300 samples" in err


def test_plot_axes_labels(run_dir: Path, tmp_path: Path) -> None:
    from hil.logs.tools import decode_signals, plot_signals, resolve_signals

    bus = load_bus([run_dir / "bus.dbc"])
    series, counts = decode_signals(run_dir / "frames.log",
                                    resolve_signals(["Tps1Raw", "PositionPct"], bus), bus)
    assert counts["undecodable"] == 0 and not counts["unknown"]
    fig = plot_signals(series, tmp_path / "x.png", "t")
    assert [ax.get_ylabel() for ax in fig.axes] == ["Tps1Raw\n[count]", "PositionPct\n[%]"]


def test_plot_errors_name_close_signals_and_count_unknown_ids(run_dir: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]
                                                              ) -> None:
    log = run_dir / "frames.log"
    status, _, err = _hil(capsys, "log", "plot", str(log), "--signals", "Tps1Raw,Tps1Rwa")
    _one_error(status, err, "unknown signal 'Tps1Rwa'")
    assert "Tps1Raw" in err
    _one_error(*_hil(capsys, "log", "plot", str(log), "--signals", "Tps1Raw,,")[::2],
               "bad --signals")
    _one_error(*_hil(capsys, "log", "plot", str(log), "--signals", "Tps1Raw", "--out",
                     str(tmp_path / "x.jpg"))[::2], ".png")
    d = tmp_path / "r"
    d.mkdir()
    (d / "frames.log").write_text(log.read_text() + "(9.0) hil-1 7FF#00\n(9.1) hil-1 7FF#01\n"
                                  "(9.2) hil-1 100#00\n")  # a short ETB_SENSORS
    status, _, err = _hil(capsys, "log", "plot", str(d / "frames.log"), "--signals", "Tps1Raw")
    assert status == 0, err
    assert (d / "frames-signals.png").is_file()  # the default: beside the log
    assert "2 frames on 1 ids no DBC describes skipped: 0x7FF" in err
    assert "1 frames that do not decode" in err


def test_signal_names_bare_or_qualified_one_rule_for_every_tool() -> None:
    """``find_signal`` (``hil log plot --signals``, ``hil replay --signal-tol``): a bare name
    unique on the bus, or MESSAGE.SIGNAL; a bare name in several messages (SecOC's MAC is in
    every secured one) names the choices; an unknown one the close matches."""
    pairs = [("A", "SecOcMac"), ("B", "SecOcMac"), ("B", "Duty")]
    assert find_signal("Duty", pairs, "x") == ("B", "Duty")
    assert find_signal("A.SecOcMac", pairs, "x") == ("A", "SecOcMac")
    with pytest.raises(RunError, match=r"^p: signal 'SecOcMac' is in several of the bus: say "
                                       r"which \(A.SecOcMac, B.SecOcMac\)"):
        find_signal("SecOcMac", pairs, "the bus", "p: ")
    with pytest.raises(RunError, match=r"unknown signal 'Dutty' in the bus \(did you mean Duty"):
        find_signal("Dutty", pairs, "the bus")
    with pytest.raises(RunError, match="cantools dump DBC lists them"):
        find_signal("Throttle", pairs, "the bus")
