"""The README's bus-tool commands, run as written on the Unix transport (the host has no AF_CAN;
the can-utils ones, candump, canplayer and cangen, run on vcan0 in ``tools/vcan_vm.sh``):

    hil run etb --transport unix --channel hil0 ... --out D
    python -m can.logger -i unixcan -c hil0 -f watch.log      # while a run is going
    cantools monitor -i unixcan -c hil0 dbc/etb.dbc           # likewise (q quits)
    python -m can.player -i unixcan -c replay D/frames.log    # into a channel of its own
    cantools decode dbc/etb.dbc < D/frames.log
    cantools decode D/bus.dbc < D/frames.log

and the VM tier's check of foreign frames, on a live unix run: frames the acceptance filter
must drop (29-bit, remote, wrong length, error frames whose class is a control id) and frames
that fail E2E leave the trace bit for bit as it was, and each is counted where it belongs.
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import importlib.util
import json
import os
import pty
import random
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import cantools
import pytest
from clihelp import REPO, assert_clean_exit, assert_log_parseable, env, hil, start_hil, wait_running

from canlayer.transport.unixcan import UnixCanBus
from hil.targets import get_target

pytestmark = pytest.mark.slow

TIMEOUT = 120
FILLER_ID = 0x7FF  # not an id of the bus: logged by the tools, told apart from the run's frames

_spec = importlib.util.spec_from_file_location("vcan_check", REPO / "tests" / "vcan_check.py")
assert _spec is not None and _spec.loader is not None
vcan_check = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(vcan_check)


def _py(*args: str) -> list[str]:
    """``python -m ...`` of this venv: ``cantools`` and the project run from the repository."""
    return [sys.executable, "-m", *args]


def _channel(stderr_line: str) -> str:
    m = re.match(r"bus: unixcan channel (\S+) \(python -m can.logger -i unixcan -c (\S+) joins "
                 r"it\)$", stderr_line.strip())
    assert m is not None and m.group(1) == m.group(2), stderr_line
    return m.group(1)


def _members(channel_dir: Path) -> int:
    return len(list(channel_dir.glob("*.sock")))


def _wait_members(channel_dir: Path, n: int, *procs: subprocess.Popen) -> None:
    t_end = time.monotonic() + TIMEOUT
    while _members(channel_dir) < n:
        for p in procs:
            assert p.poll() is None, f"{p.args} ended early: {p.communicate()}"
        assert time.monotonic() < t_end, f"{channel_dir} never had {n} members"
        time.sleep(0.02)


def _flush_readers(channel: str) -> None:
    """A member's receive queue holds at most net.unix.max_dgram_qlen datagrams and a send
    returns once the frame is queued: after this many fillers every reader on the channel has
    read everything sent before them."""
    try:
        qlen = int(Path("/proc/sys/net/unix/max_dgram_qlen").read_text())
    except (OSError, ValueError):
        qlen = 10
    with UnixCanBus(channel) as bus:
        for _ in range(qlen + 5):
            bus.send(can.Message(arbitration_id=FILLER_ID, is_extended_id=False), timeout=10)


def _frames(path: Path) -> list[can.Message]:
    return [m for m in can.LogReader(str(path)) if m.arbitration_id != FILLER_ID]


def _key(m: can.Message) -> tuple:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, bytes(m.data))


def _by_id(msgs: list[can.Message]) -> dict[int, list[bytes]]:
    out: dict[int, list[bytes]] = collections.defaultdict(list)
    for m in msgs:
        out[m.arbitration_id].append(bytes(m.data))
    return out


def _stop(p: subprocess.Popen, sig: int = signal.SIGINT) -> tuple[str, str]:
    if p.poll() is None:
        p.send_signal(sig)
    try:
        return p.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        p.kill()
        raise


# ----------------------------------------------------------------------------- a short run
@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A clean 3 s lockstep run on its own unix channel (hil-PID)."""
    d = tmp_path_factory.mktemp("short")
    out = d / "out"
    r = hil("run", "etb", "--profile", "step", "--duration", "3", "--transport", "unix",
            "--no-plot", "--out", str(out), env=env(d), timeout=TIMEOUT)
    assert r.returncode == 0, r.stderr
    _channel(r.stderr.splitlines()[0])
    return out


def test_cantools_decode_reads_the_frame_log(short_run: Path) -> None:
    """``cantools decode dbc/etb.dbc < D/frames.log`` decodes every throttle frame and names the
    bench's sync unknown; with the run's merged ``D/bus.dbc`` every frame decodes."""
    log = short_run / "frames.log"
    lines = assert_log_parseable(log, 1000)
    ids = collections.Counter(int(ln.split()[2].split("#")[0], 16) for ln in lines)
    bench = get_target("etb").bus_spec()["BENCH_SYNC"]
    for dbc, every_frame in ((REPO / "dbc" / "etb.dbc", False), (short_run / "bus.dbc", True)):
        names = {m.frame_id: m.name for m in cantools.database.load_file(str(dbc)).messages}
        with log.open() as stdin:
            r = subprocess.run(_py("cantools", "decode", str(dbc)), stdin=stdin, cwd=REPO,
                               capture_output=True, text=True, timeout=TIMEOUT)
        assert r.returncode == 0, r.stderr
        heads = re.findall(r"^(\(\d+\.\d{6}\) \S+ \S+(?: [TR])?) ::(.*)$", r.stdout, flags=re.M)
        assert [h for h, _ in heads] == lines  # one result per frame, in order
        blocks = collections.Counter(re.findall(r"^([A-Z][A-Z0-9_]*)\($", r.stdout, flags=re.M))
        assert blocks == {names[i]: n for i, n in ids.items() if i in names}
        unknown = collections.Counter(int(re.search(r"Unknown frame id (\d+)", rest).group(1))
                                      for _, rest in heads if "Unknown frame id" in rest)
        assert unknown == {i: n for i, n in ids.items() if i not in names}
        assert not unknown if every_frame else set(unknown) == {bench.frame_id}
        assert "Tps1Raw: " in r.stdout and "EcuState: RUN" in r.stdout
    assert ids[bench.frame_id] == 3000  # one sync per tick


def test_player_replays_a_log_into_a_channel_of_its_own(short_run: Path, tmp_path: Path) -> None:
    """``python -m can.player -i unixcan -c replay D/frames.log`` with ``can.logger`` listening on
    that channel: the logger gets every frame of the log, in order, at the log's pace (a replay
    into a live run's channel would carry valid CRCs and, after one rejected frame per stream,
    counters in sequence: see the README)."""
    got = tmp_path / "got.log"
    e = env(tmp_path)
    with _sigint_reaches_children():
        _replay(short_run, got, tmp_path, e)
    log = short_run / "frames.log"
    sent, replayed = _frames(log), _frames(got)
    assert [_key(m) for m in replayed] == [_key(m) for m in sent]
    assert {m.channel for m in replayed} == {"replay"}
    # the player waits for each frame's offset in the log, so the replay cannot be faster
    span_log = sent[-1].timestamp - sent[0].timestamp
    assert replayed[-1].timestamp - replayed[0].timestamp >= 0.9 * span_log


def _replay(short_run: Path, got: Path, tmp_path: Path, e: dict[str, str]) -> None:
    logger = subprocess.Popen(_py("can.logger", "-i", "unixcan", "-c", "replay", "-f", str(got)),
                              cwd=REPO, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
    try:
        channel_dir = tmp_path / "can" / "replay"
        _wait_members(channel_dir, 1, logger)
        log = short_run / "frames.log"
        p = subprocess.run(_py("can.player", "-i", "unixcan", "-c", "replay", str(log)),
                           cwd=REPO, env=e, capture_output=True, text=True, timeout=TIMEOUT)
        assert p.returncode == 0, p.stderr
        _flush_readers(str(channel_dir))
    finally:
        _, err = _stop(logger)
    assert logger.returncode == 0, err
    assert_clean_exit(err, [], tmp_path / "can")


# ----------------------------------------------------------------------------- a watched run
class _Pty:
    """A terminal for cantools monitor: a 60 x 200 pty whose output is collected."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", 60, 200, 0, 0))
        self.out = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if ready:
                try:
                    chunk = os.read(self.master, 65536)
                except OSError:  # EIO: the last process on the slave side closed it
                    return
                if not chunk:
                    return
                self.out += chunk

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def resize(self, rows: int, cols: int, pid: int) -> None:
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
        os.kill(pid, signal.SIGWINCH)  # the monitor has no controlling terminal to get it from

    @staticmethod
    def screen(raw: bytes) -> str:
        """A full repaint as text: each cursor move to a row starts a line, the other escape
        sequences (colours, charset, erase) go."""
        raw = re.sub(rb"\x1b\[\d+(;\d+)?[Hd]", b"\n", raw)
        raw = re.sub(rb"\x1b\[[0-9;?]*[ -/]*[@-~]|\x1b[()][0-9A-Za-z]|\x1b[=>78MDEc]", b"", raw)
        return raw.decode("utf-8", "replace")

    def repaint(self, rows: int, cols: int, pid: int, until: list[str]) -> str:
        """Resize the terminal, which makes curses clear it and paint everything again (a
        running screen is sent as differences only), and return the last full paint once it
        shows every string of ``until``."""
        mark = len(self.out)
        self.resize(rows, cols, pid)
        t_end = time.monotonic() + TIMEOUT
        while time.monotonic() < t_end:
            tail = bytes(self.out[mark:])
            clear = tail.rfind(b"\x1b[2J")
            if clear >= 0:
                text = self.screen(tail[clear:])
                if all(u in text for u in until):
                    return text
            time.sleep(0.1)
        shown = self.screen(bytes(self.out[mark:]))
        raise AssertionError(f"no full repaint showing {until}: {shown}")


@pytest.fixture(scope="module")
def watched_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    """A realtime run on channel hil0 that python-can's logger and cantools monitor join once the
    run has printed its bus line (its check for other members is behind it)."""
    with _sigint_reaches_children():
        yield _watched_run(tmp_path_factory.mktemp("watched"))


@contextlib.contextmanager
def _sigint_reaches_children() -> Iterator[None]:
    """A shell starting pytest in the background makes it ignore SIGINT, and children inherit
    that: the logger would not stop on SIGINT. A handler here is reset to the default in them."""
    previous = signal.getsignal(signal.SIGINT)
    if previous == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if previous == signal.SIG_IGN:
            signal.signal(signal.SIGINT, previous)


def _watched_run(d: Path) -> dict:
    e = env(d)
    out = d / "out"
    # realtime: a lockstep run goes as fast as its slowest reader, and python readers on a
    # loaded machine can fall behind it for longer than a send may wait (SEND_TIMEOUT_S)
    run = start_hil("run", "etb", "--mode", "realtime", "--transport", "unix", "--channel",
                    "hil0", "--duration", "4", "--no-plot", "--out", str(out), env=e)
    assert run.stderr is not None
    channel = _channel(run.stderr.readline())
    stderr: list[str] = []
    drain = threading.Thread(target=lambda: stderr.extend(run.stderr), daemon=True)
    drain.start()
    term = _Pty()
    tools = []
    try:
        logger = subprocess.Popen(_py("can.logger", "-i", "unixcan", "-c", channel, "-f",
                                      str(d / "watch.log")), cwd=REPO, env=e,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        tools.append(logger)
        monitor = subprocess.Popen(_py("cantools", "monitor", "-i", "unixcan", "-c", channel,
                                       "dbc/etb.dbc"), cwd=REPO, env=dict(e, TERM="xterm"),
                                   stdin=term.slave, stdout=term.slave, stderr=term.slave,
                                   start_new_session=True)
        tools.append(monitor)
        run.wait(timeout=TIMEOUT)
        drain.join(timeout=5)
        assert run.stdout is not None
        stdout = run.stdout.read()
        assert run.returncode == 0, (f"logger pid {logger.pid}, monitor pid {monitor.pid}: "
                                     + "".join(stderr))
        for p in tools:
            assert p.poll() is None, f"{p.args} ended during the run"
        _flush_readers(str(d / "can" / channel))
        names = [f"{m.name}(" for m in cantools.database.load_file(
            str(REPO / "dbc" / "etb.dbc")).messages if m.cycle_time]  # not the UDS channel
        screen = term.repaint(61, 200, monitor.pid, names)
        os.write(term.master, b"q")  # the monitor's key to quit
        monitor.wait(timeout=TIMEOUT)
        _, logger_err = _stop(logger)
    finally:
        for p in [*tools, run]:
            if p.poll() is None:
                p.kill()
                p.wait()
        term.close()
    return {"out": out, "dir": d, "channel": channel, "watch": d / "watch.log",
            "logger_rc": logger.returncode, "logger_err": logger_err,
            "monitor_rc": monitor.returncode, "screen": screen, "run_stdout": stdout}


def test_logger_joins_a_live_run(watched_run: dict) -> None:
    """``python -m can.logger -i unixcan -c hil0 -f watch.log`` while the run goes: from the
    moment each sender saw it join, it has every frame that sender put on the bus."""
    assert watched_run["logger_rc"] == 0, watched_run["logger_err"]
    lines = assert_log_parseable(watched_run["watch"], 1000)
    assert {ln.split()[1] for ln in lines} == {"hil0"}
    logged = _by_id(_frames(watched_run["watch"]))
    run = _by_id(_frames(watched_run["out"] / "frames.log"))
    etb = cantools.database.load_file(str(REPO / "dbc" / "etb.dbc"))
    # realtime: no sync; and no UDS frames without a tester
    assert set(logged) == set(run) == {m.frame_id for m in etb.messages if m.cycle_time}
    m = json.loads((watched_run["out"] / "metrics.json").read_text())
    dropped = m["tx_dropped_ecu"] + m["tx_dropped_plant"]
    missing = 0
    for fid, seq in logged.items():
        if not dropped:
            assert seq == run[fid][len(run[fid]) - len(seq):], f"0x{fid:X}: not a suffix"
            continue
        # A loaded host: a member that fell MEMBER_QUEUE_FRAMES behind lost its oldest frames
        # (a realtime sender never waits), each counted in tx_dropped. What it has is then the
        # run's frames in order, with at most that many gaps.
        it = iter(run[fid])
        assert all(any(x == y for y in it) for x in seq), f"0x{fid:X}: frames out of order"
        first = run[fid].index(seq[0])
        missing += len(run[fid]) - first - len(seq)
    assert missing <= dropped, (missing, dropped)
    assert_clean_exit(watched_run["logger_err"], [], watched_run["dir"] / "can")


def test_cantools_monitor_shows_the_runs_messages(watched_run: dict) -> None:
    """``cantools monitor -i unixcan -c hil0 dbc/etb.dbc`` in a terminal: after the run its
    screen shows every cyclic message of etb.dbc decoded (the UDS channel is silent without a
    tester), with the values of frames of this very run, and it quits on q."""
    assert watched_run["monitor_rc"] == 0
    screen = watched_run["screen"]
    db = cantools.database.load_file(str(REPO / "dbc" / "etb.dbc"))
    for m in db.messages:
        assert (f"{m.name}(" in screen) == bool(m.cycle_time), m.name
    shown = re.findall(r"ETB_SENSORS\(\s*SensorsCrc: (\d+),\s*SensorsCounter: (\d+),\s*"
                       r"Tps1Raw: (\d+) count", screen)
    assert shown, screen[-2000:]
    sensors = db.get_message_by_name("ETB_SENSORS")
    in_log = {(v["SensorsCrc"], v["SensorsCounter"], v["Tps1Raw"])
              for m in _frames(watched_run["out"] / "frames.log")
              if m.arbitration_id == sensors.frame_id
              for v in [sensors.decode(m.data, decode_choices=False)]}
    assert {tuple(int(x) for x in s) for s in shown} <= in_log
    assert re.search(r"EcuState: (INIT|RUN|LIMP)\b", screen)  # its value table, decoded


# ----------------------------------------------------------------------------- foreign frames
def _foreign_frames(rng: random.Random) -> list[vcan_check.Frame]:
    """What the VM tier's ``format`` run injects with cangen and cansend, a few random ids, and
    bad-CRC frames on ids where they cannot fill an error bucket (none on THROTTLE_DEMAND, five on
    ETB_SENSORS: 15 < E2E_ERR_LIMIT even back to back)."""
    bus = vcan_check.bus_of(get_target("etb"))
    out = []
    for m in bus.spec:
        i, n = m.frame_id, m.length
        for _ in range(3):
            out.append(vcan_check.Frame(i, True, False, False, rng.randbytes(n)))
            out.append(vcan_check.Frame(i, False, True, False, b""))
            out.append(vcan_check.Frame(i, False, False, False, rng.randbytes(n - 1)))
            out.append(vcan_check.Frame(i, False, False, True, rng.randbytes(n)))
        if i not in bus.ecu_rx:
            out += [vcan_check.Frame(i, False, False, False, rng.randbytes(n)) for _ in range(5)]
    out += [vcan_check.Frame(bus.spec["ETB_SENSORS"].frame_id, False, False, False,
                             rng.randbytes(8)) for _ in range(5)]
    known = {m.frame_id for m in bus.spec}
    out += [vcan_check.Frame(i, False, False, False, rng.randbytes(rng.randrange(9)))
            for i in rng.sample(sorted(set(range(0x800)) - known), 20)]
    rng.shuffle(out)
    return out


def _message(f: vcan_check.Frame) -> can.Message:
    return can.Message(arbitration_id=f.can_id, is_extended_id=f.extended,
                       is_remote_frame=f.remote, is_error_frame=f.error,
                       dlc=len(f.data) if not f.remote else 3, data=None if f.remote else f.data)


def test_foreign_frames_in_a_live_run_leave_the_trace_alone_and_are_counted(
        short_run: Path, tmp_path: Path) -> None:
    """Frames injected into a live lockstep run (the VM tier's check, on the unix transport):
    the trace equals the clean run's column for column, and metrics.json counts every frame
    where the acceptance filter, the E2E check and the frame log put it."""
    bus = vcan_check.bus_of(get_target("etb"))
    frames = _foreign_frames(random.Random(6))
    out = tmp_path / "out"
    p = start_hil("run", "etb", "--profile", "step", "--duration", "3", "--transport", "unix",
                  "--no-plot", "--out", str(out), env=env(tmp_path))
    assert p.stderr is not None
    channel = _channel(p.stderr.readline())
    wait_running(p, out / "frames.log")
    with UnixCanBus(str(tmp_path / "can" / channel)) as injector:
        for f in frames:
            injector.send(_message(f), timeout=10)
    assert p.poll() is None, "the run ended before the injection did"
    _, err = p.communicate(timeout=TIMEOUT)
    assert p.returncode == 0, err
    result = vcan_check.check_injected_run(out, short_run, frames, bus, None)
    assert not result.inconclusive and result.problems == [], result
    # the check sees a frame that was not counted
    fewer = vcan_check.check_injected_run(out, short_run, frames[1:], bus, None)
    assert fewer.problems
