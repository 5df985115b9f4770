"""Only valid frames move the loop (issue 6): a third member on the bus of a lockstep run.

The member (:class:`Intruder`) joins the run's unixcan channel once the run has started (after
the runner's start check, when frames.log grows), reads every frame (a member that stops
reading stalls the bus) and, inside a window of ticks it knows from the ``BENCH_SYNC`` frames it
sees, sends

* (a) random ids, lengths and payloads, some 29-bit, some remote frames;
* (b) random payloads on every id of the ETB bus (``BENCH_SYNC`` and ``ETB_ACTUATION``
  included): below the E2E error bucket's rate on all of them, or at one frame per genuine
  frame on one input message;
* (c) a 1 s flood (wall time, as fast as the transport takes), mixed ids, control ids included;
* (d) replays of frames it recorded earlier in the same run (valid CRC, old counter);
* the acceptance filter's kinds on the control ids (29-bit, remote, wrong length);
* a flood of forged ``ETB_STATUS`` frames; and masquerades (frames forged with the right data
  id and the next counter, which no E2E check can refuse) that the bench must report.

Each run is compared with a clean run of the same scenario (same profile, seed, duration): the
trace is identical on every column, or, where the case overwhelms an input message, the ECU
ends with the right DTC and the trace is identical up to that point. Every foreign frame is
counted in ``metrics.json``, the lockstep ticks every tick, ``bus_load_pct`` keeps its clean
value, and frames.log holds the clean run's lines unchanged (timestamps included) plus the
foreign ones. A run that shows evidence of a second sender (``second_sender_frames``) fails
(exit 1); one that exits 0 has the clean run's trace.

No timing is asserted: the intruder paces itself by the ticks it sees.
"""

from __future__ import annotations

import json
import math
import random
import threading
import time
import uuid
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest
from clihelp import assert_clean_exit, env, error_lines, start_hil, wait_running
from hilrun import run_scenario

from canlayer.dbc import SyncTick
from canlayer.e2e import protect
from canlayer.image import DEV_KEY_PATH, load_key
from canlayer.secoc import SECURED_LENGTH, MacKey, SecOcLayout, frame_fv, secure
from canlayer.transport.unixcan import UnixCanBus
from firmware.etb import ECU
from firmware.node import make_ecu
from hil.run.drivers import run_ecu_lockstep
from hil.targets import get_target

SPEC = get_target("etb").bus_spec()
SYNC = SPEC["BENCH_SYNC"]
SYNC_TICK = SyncTick(SYNC)
SENSORS, DEMAND, AUX = SPEC["ETB_SENSORS"], SPEC["THROTTLE_DEMAND"], SPEC["PLANT_AUX"]
ACT, STATUS = SPEC["ETB_ACTUATION"], SPEC["ETB_STATUS"]
SYNC_LENGTHS = (SYNC.length, SECURED_LENGTH)  # the plain sync and the secured one (SecOC)
# every COM message of the run's bus: ECU, plant and bench frames (not the UDS channel: its
# request ids are the tester's, and test_uds_fuzz.py fuzzes them)
ALL = [m for m in SPEC if m.diag_role is None]
UDS_IDS = {i for i in SPEC.diag_ids("ETB_ECU") if i is not None}


def foreign_id(rng: random.Random, lo: int = 0, hi: int = 1 << 11) -> int:
    """A random 11-bit id in ``[lo, hi)`` that is not one of the UDS channel's."""
    while (i := rng.randrange(lo, hi)) in UDS_IDS:
        pass
    return i
ECU_INPUTS = {m.frame_id for m in SPEC.received_by(["ETB_ECU"])}  # demand, sensors, aux

DURATION_S = 2.0
N_TICKS = 2000
SCENARIO = ("--profile", "sine", "--duration", str(DURATION_S), "--seed", "3")
# Ticks (as the intruder sees them) it injects in: the ECU is in RUN well before the start, and
# every foreign frame has been received and counted by both nodes long before the end.
WINDOW = (300, N_TICKS - 400)
ALPHA = 1e-6  # tail probability of the statistical bounds: a correct bench never trips them


# ------------------------------------------------------------------------------------ runs
@dataclass
class Result:
    rc: int
    stderr: str
    metrics: dict
    trace: dict[str, np.ndarray]
    log: list[tuple[str, str, str]]  # frames.log lines as (timestamp, id#data, direction)


def _load(out: Path, rc: int, stderr: str) -> Result:
    with np.load(out / "trace.npz") as z:
        trace = {k: z[k] for k in z.files}
    log = []
    for line in (out / "frames.log").read_text().splitlines():
        ts, _channel, body, *direction = line.split()
        log.append((ts, body, direction[0] if direction else ""))
    return Result(rc, stderr, json.loads((out / "metrics.json").read_text()), trace, log)


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Result:
    """The scenario without a third member, on the same transport."""
    tmp = tmp_path_factory.mktemp("clean")
    out = tmp / "o"
    p = start_hil("run", "etb", *SCENARIO, "--transport", "unix", "--channel", "hostile-clean",
                  "--no-plot", "--out", str(out), env=env(tmp))
    _, err = p.communicate(timeout=180)
    assert p.returncode == 0, err
    r = _load(out, p.returncode, err)
    m = r.metrics
    assert m["final_state"] == "RUN" and m["dtcs"] == [] and m["foreign_frames"] == 0
    assert m["frames_rejected"] == 0 and m["second_sender_frames"] == 0
    return r


class Intruder:
    """The third member: reads every frame, remembers them by id, knows the tick from the
    syncs it sees, and sends what a case asks for (each sent frame is kept in ``sent``)."""

    def __init__(self, channel: str, proc) -> None:  # type: ignore[no-untyped-def]
        self.bus = UnixCanBus(channel=channel)
        self.proc = proc
        self.tick = -1  # the tick the last BENCH_SYNC seen named
        self.history: dict[int, list[bytes]] = defaultdict(list)
        self.sent: list[can.Message] = []

    def running(self) -> bool:
        return self.proc.poll() is None

    def step(self, timeout: float = 0.05) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None and not msg.is_extended_id and not msg.is_remote_frame:
            data = bytes(msg.data)
            self.history[msg.arbitration_id].append(data)
            if msg.arbitration_id == SYNC.frame_id and len(data) in SYNC_LENGTHS:
                self.tick = SYNC_TICK.named(data)
        return msg

    def syncs(self, start: int, stop: int) -> Iterator[int]:
        """Each tick in [start, stop) as its sync is seen (frames in between are recorded)."""
        while self.running():
            msg = self.step()
            if msg is None or msg.arbitration_id != SYNC.frame_id:
                continue
            if self.tick >= stop:
                return
            if self.tick >= start:
                yield self.tick

    def wait_for(self, frame_id: int, fresh: bool = False) -> bytes | None:
        """The next frame of ``frame_id`` (``fresh``: after what is already queued, so that a
        forgery is built on the frame the bus is at, not on a backlog)."""
        if fresh:
            while self.step(0.0) is not None:
                pass
        while self.running():
            msg = self.step()
            if msg is not None and msg.arbitration_id == frame_id and not msg.is_extended_id:
                return bytes(msg.data)
        return None

    def send(self, frame_id: int, data: bytes = b"", *, extended: bool = False,
             remote: bool = False, dlc: int | None = None) -> None:
        msg = can.Message(arbitration_id=frame_id, data=b"" if remote else data,
                          is_extended_id=extended, is_remote_frame=remote,
                          dlc=len(data) if dlc is None else dlc, is_fd=len(data) > 8,
                          check=False)
        self.bus.send(msg, timeout=10.0)
        self.sent.append(msg)

    def drain(self) -> None:
        while self.running():
            self.step()

    def close(self) -> None:
        self.bus.shutdown()


def run_attacked(tmp_path: Path, name: str, attack: Callable[[Intruder], None],
                 extra: tuple[str, ...] = ()) -> tuple[Result, Intruder]:
    out = tmp_path / "o"
    channel = f"hostile-{name}"
    p = start_hil("run", "etb", *SCENARIO, *extra, "--transport", "unix", "--channel", channel,
                  "--no-plot", "--out", str(out), env=env(tmp_path))
    try:
        kids = wait_running(p, out / "frames.log")  # started: the start check is behind us
        intr = Intruder(channel, p)
        try:
            attack(intr)
            intr.drain()
        finally:
            intr.close()
        _, err = p.communicate(timeout=180)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert_clean_exit(err, list(kids.values()), tmp_path / "can")
    return _load(out, p.returncode, err), intr


# ------------------------------------------------------------------------------ checks
def trace_equal(a: Result, b: Result, upto: int | None = None) -> bool:
    """Every column identical (rows ``[0, upto)`` only, if given)."""
    assert a.trace.keys() == b.trace.keys()
    return all(np.array_equal(a.trace[c][:upto], b.trace[c][:upto]) for c in a.trace)


def first_difference(a: Result, b: Result) -> int | None:
    rows = [np.flatnonzero(a.trace[c] != b.trace[c]) for c in a.trace]
    firsts = [int(r[0]) for r in rows if r.size]
    return min(firsts) if firsts else None


def assert_lockstep_held(r: Result) -> None:
    m = r.metrics
    assert m["lockstep_lost_at_ms"] is None and m["simulated_s"] == DURATION_S
    assert len(r.trace["t_ms"]) == N_TICKS


def assert_every_foreign_frame_counted(r: Result, n: int) -> None:
    """Both nodes receive every frame, and each foreign one ends in a count: at the ECU the
    acceptance filter, the sync check, the E2E check or an RX FIFO overrun (an overrun may drop
    a genuine frame instead, hence the slack of at most the overruns); at the plant the filter
    or the E2E check; in frames.log a foreign line."""
    m = r.metrics
    at_ecu = (m["rx_filtered_ecu"] + m["sync_rejected"] + m["frames_rejected"]
              + m["rx_fifo_overruns"])
    assert n <= at_ecu <= n + m["rx_fifo_overruns"], (at_ecu, n)
    assert m["rx_filtered_plant"] + m["frames_rejected_by_plant_all"] == n
    assert m["foreign_frames"] == n


DIAG_ID = f"{SPEC['ETB_DIAG'].frame_id:03X}#"


def _without_diag_counts(log: list[tuple[str, str, str]]) -> list[tuple[str, str, str]]:
    """ETB_DIAG reports the ECU's count of rejected frames (``RejectedFrames``): its payload is
    meant to differ when foreign frames were rejected; its place and time are not."""
    return [(t, DIAG_ID if body.startswith(DIAG_ID) else body, d) for t, body, d in log]


def assert_log_is_clean_plus_foreign(r: Result, clean: Result, sent: list[can.Message]) -> None:
    """The run's frames.log is the clean run's, line for line and timestamp for timestamp, with
    the foreign frames in between: foreign frames take no room on the modelled timeline."""
    i, foreign = 0, []
    ref = _without_diag_counts(clean.log)
    for line in _without_diag_counts(r.log):
        if i < len(ref) and line == ref[i]:
            i += 1
        else:
            foreign.append(line)
    assert i == len(ref), f"clean line {i} missing: {ref[i]}"
    assert len(foreign) == len(sent)
    assert all(d == "R" for _, _, d in foreign)


def assert_unchanged(r: Result, clean: Result, intr: Intruder) -> None:
    """The run is the clean run: exit 0, trace, log and bus load identical, all counted."""
    assert r.rc == 0, r.stderr
    assert_lockstep_held(r)
    assert trace_equal(r, clean), f"trace differs from tick {first_difference(r, clean)}"
    m = r.metrics
    assert m["final_state"] == "RUN" and m["dtcs"] == [] and m["rx_invalidations"] == 0
    assert m["second_sender_frames"] == 0
    assert_every_foreign_frame_counted(r, len(intr.sent))
    assert_log_is_clean_plus_foreign(r, clean, intr.sent)
    assert m["bus_load_pct"] == clean.metrics["bus_load_pct"]


def random_frame(rng: random.Random, m) -> bytes:  # type: ignore[no-untyped-def]
    return rng.randbytes(m.length)


# ------------------------------------------------------------------------------ (a)
def test_random_ids_lengths_and_kinds_are_filtered_and_change_nothing(tmp_path: Path,
                                                                      clean: Result) -> None:
    rng = random.Random(61)

    def attack(intr: Intruder) -> None:
        for _ in intr.syncs(*WINDOW):
            for _ in range(3):
                kind = rng.random()
                n = rng.randrange(9)
                if kind < 0.15:
                    intr.send(rng.randrange(1 << 29), rng.randbytes(n), extended=True)
                elif kind < 0.25:
                    intr.send(foreign_id(rng), remote=True, dlc=n)
                else:
                    intr.send(foreign_id(rng), rng.randbytes(n))

    r, intr = run_attacked(tmp_path, "a", attack)
    assert len(intr.sent) > 1000
    assert_unchanged(r, clean, intr)
    n_ext = sum(m.is_extended_id for m in intr.sent)
    n_rtr = sum(m.is_remote_frame for m in intr.sent)
    n_rtr_sync = sum(m.is_remote_frame and m.arbitration_id == SYNC.frame_id for m in intr.sent)
    # 29-bit and remote frames are dropped by kind, a remote sync is a refused sync
    assert r.metrics["rx_filtered_ecu_by_kind"]["format"] == n_ext + n_rtr - n_rtr_sync
    assert r.metrics["rx_filtered_plant_by_kind"]["format"] == n_ext + n_rtr


# ------------------------------------------------------------------------------ (b)
def test_random_payloads_on_every_id_below_the_bucket_rate_change_nothing(
        tmp_path: Path, clean: Result) -> None:
    """One random frame per five genuine ones on every id of the bus, the sync and the
    actuation included: each is rejected (a random frame passes the CRC 1 in 65536) and costs
    only itself; 3 per rejection against 1 per good frame keeps every error bucket below its
    limit, so nothing reaches the control, the trace or the lockstep."""
    rng = random.Random(62)

    def attack(intr: Intruder) -> None:
        for k in intr.syncs(*WINDOW):
            for i, m in enumerate(ALL):
                if (k + i) % (5 * m.cycle_ticks) == 0:
                    intr.send(m.frame_id, random_frame(rng, m))

    r, intr = run_attacked(tmp_path, "b", attack)
    assert_unchanged(r, clean, intr)
    m = r.metrics
    per_id = Counter(msg.arbitration_id for msg in intr.sent)
    assert set(per_id) == {m.frame_id for m in ALL}
    assert m["sync_rejected"] == per_id[SYNC.frame_id]  # none ticked the ECU
    assert m["tick_end_rejected"] == per_id[ACT.frame_id]  # none ended a plant tick
    assert m["frames_rejected"] == sum(per_id[i] for i in ECU_INPUTS)


@pytest.mark.parametrize("message,dtc,limp", [("ETB_SENSORS", "SENSOR_E2E", True),
                                              ("THROTTLE_DEMAND", "DEMAND_E2E", True),
                                              ("PLANT_AUX", "AUX_E2E", False)])
def test_random_payloads_on_an_input_at_its_own_rate_give_its_dtc(
        tmp_path: Path, clean: Result, message: str, dtc: str, limp: bool) -> None:
    """As many random frames as genuine ones on one ECU input: half its frames are rejected,
    the error bucket fills (15 rejections) and the message is invalid. A control input gives
    its DTC and LIMP, the battery frame its DTC only; until then the rejected frames changed
    nothing (trace identical up to the DTC's tick)."""
    rng = random.Random(63)
    target = SPEC[message]

    def attack(intr: Intruder) -> None:
        for k in intr.syncs(WINDOW[0], WINDOW[0] + 40 * target.cycle_ticks):
            if k % target.cycle_ticks == 0:
                intr.send(target.frame_id, random_frame(rng, target))

    r, intr = run_attacked(tmp_path, f"b-{message}", attack)
    assert r.rc == 0, r.stderr
    assert_lockstep_held(r)
    m = r.metrics
    assert [d["dtc"] for d in m["dtcs"]] == [dtc]
    t_dtc = m["dtcs"][0]["first_ms"]
    # the bucket's limit: the 15th rejection when each random frame meets one genuine frame
    # (a few more or fewer if the intruder's frames lag or bunch up on a busy host; 10 in a row
    # fill it)
    assert 10 <= m["dtcs"][0]["freeze_value"] <= 20
    assert WINDOW[0] <= t_dtc <= WINDOW[0] + 40 * target.cycle_ticks
    assert m["final_state"] == ("LIMP" if limp else "RUN")
    if limp:
        assert m["limp_entered_ms"] == t_dtc
        assert np.all(r.trace["duty"][t_dtc:] == 0.0)
    assert trace_equal(r, clean, upto=t_dtc), first_difference(r, clean)
    assert m["second_sender_frames"] == 0
    assert_every_foreign_frame_counted(r, len(intr.sent))
    assert m["bus_load_pct"] == clean.metrics["bus_load_pct"]


# ------------------------------------------------------------------------------ (c)
FLOOD_S = 1.0  # wall time
FLOOD_MIN_TICKS = 50  # and at least this many ticks: a loaded host gets fewer frames a second


def flood(intr: Intruder, make: Callable[[], tuple[int, bytes]]) -> int:
    """From the first tick of the window on, send ``make()`` frames as fast as the transport
    takes them, for ``FLOOD_S`` of wall time and at least ``FLOOD_MIN_TICKS`` ticks; returns the
    first tick. (The run cannot outpace the flood: a member's full receive queue blocks its
    senders, so every tick of it is flooded, however slow the host.)"""
    k0 = next(intr.syncs(*WINDOW), -1)
    assert k0 >= 0
    t_end = time.monotonic() + FLOOD_S
    while (intr.running() and intr.tick < WINDOW[1]
           and (time.monotonic() < t_end or intr.tick < k0 + FLOOD_MIN_TICKS)):
        for _ in range(16):
            intr.send(*make())
        while intr.step(0.0) is not None:  # keep reading: we are a member too
            pass
    return k0


def test_a_one_second_flood_gives_limp_with_an_input_dtc_and_is_counted(
        tmp_path: Path, clean: Result) -> None:
    """1 s of wall time at the transport's pace: random frames on every id of the bus (inputs,
    sync and actuation included) and on foreign ids. The inputs' error buckets fill within
    milliseconds: LIMP with SENSOR_E2E or DEMAND_E2E. Nothing foreign ticks the ECU or ends a
    plant tick, so the lockstep runs on; before the flood the trace is the clean one."""
    rng = random.Random(64)
    ids = [m for m in ALL] + [None] * 3  # None: a foreign id
    k0 = -1

    def frame() -> tuple[int, bytes]:
        m = rng.choice(ids)
        if m is None:
            return foreign_id(rng, 0x300, 0x800), rng.randbytes(rng.randrange(9))
        return m.frame_id, random_frame(rng, m)

    def attack(intr: Intruder) -> None:
        nonlocal k0
        k0 = flood(intr, frame)

    r, intr = run_attacked(tmp_path, "c", attack)
    assert_lockstep_held(r)
    m = r.metrics
    print(f"flood: {len(intr.sent)} frames from tick {k0}; ECU filtered "
          f"{m['rx_filtered_ecu_by_kind']}, E2E-rejected {m['frames_rejected']}, syncs refused "
          f"{m['sync_rejected']}, FIFO overruns {m['rx_fifo_overruns']}; plant filtered "
          f"{m['rx_filtered_plant']}, rejected {m['frames_rejected_by_plant_all']} (tick end "
          f"{m['tick_end_rejected']}); {m['dtcs'][0]['dtc']} and LIMP at "
          f"{m['limp_entered_ms']} ms; second sender {m['second_sender_frames']}")
    assert m["final_state"] == "LIMP"
    # the flood hits PLANT_AUX too: its AUX_E2E (a DTC without LIMP) may come first, at the
    # host's pace; the LIMP is an input's E2E DTC, set at or before it
    assert {d["dtc"] for d in m["dtcs"]} <= {"SENSOR_E2E", "DEMAND_E2E", "AUX_E2E"}, m["dtcs"]
    inputs = [d["first_ms"] for d in m["dtcs"] if d["dtc"] in ("SENSOR_E2E", "DEMAND_E2E")]
    assert inputs and min(inputs) <= m["limp_entered_ms"], m["dtcs"]
    assert trace_equal(r, clean, upto=k0), first_difference(r, clean)
    assert m["limp_entered_ms"] >= k0
    assert_every_foreign_frame_counted(r, len(intr.sent))
    assert m["bus_load_pct"] == clean.metrics["bus_load_pct"]
    if m["second_sender_frames"]:  # a random frame passed the CRC inside the window
        assert r.rc == 1 and "second sender" in error_lines(r.stderr)[0]
    else:
        assert r.rc == 0, r.stderr


# ------------------------------------------------------------------------------ (d)
def binomial_upper(n: int, p: float, alpha: float = ALPHA) -> int:
    """The smallest b with P(Binomial(n, p) > b) < alpha."""
    tail, b = 1.0, -1
    while tail >= alpha:
        b += 1
        tail -= math.comb(n, b) * p**b * (1 - p) ** (n - b)
    return b


def test_replayed_frames_are_accepted_at_most_as_an_8_bit_counter_allows(
        tmp_path: Path, clean: Result) -> None:
    """The intruder records the bus and replays old frames (valid CRC, an old counter): one
    frame of each id per five genuine ones (below the error bucket's rate), picked at random
    from that id's history (not the last two). A replayed sync names an old tick: always
    refused. Another replay is accepted only if its counter is the next one, 1 in 256, and
    then the genuine frame with that counter is a *conflict*; a replay with the last counter
    is one too. The bench resolves each conflict against what the intruder sent, so the
    accepted replays are counted exactly; their share must fit an 8-bit counter. Any conflict
    fails the run (a second sender), and a run with no accepted replay has the clean trace."""
    rng = random.Random(65)

    def attack(intr: Intruder) -> None:
        for k in intr.syncs(*WINDOW):
            for i, m in enumerate(ALL):
                old = intr.history[m.frame_id][:-2]
                if (k + i) % (5 * m.cycle_ticks) == 0 and old:
                    intr.send(m.frame_id, rng.choice(old))

    r, intr = run_attacked(tmp_path, "d", attack)
    assert_lockstep_held(r)
    m = r.metrics
    per_id = Counter(msg.arbitration_id for msg in intr.sent)
    assert set(per_id) == {m.frame_id for m in ALL}
    assert m["sync_rejected"] == m["sync_rejected_by_kind"]["stale"] == per_id[SYNC.frame_id]
    assert_every_foreign_frame_counted(r, len(intr.sent))
    assert m["bus_load_pct"] == clean.metrics["bus_load_pct"]
    # which conflicts had accepted a replay (its CRC and counter are one the intruder sent)
    replayed = {(msg.arbitration_id, msg.data[2], msg.data[0] | msg.data[1] << 8)
                for msg in intr.sent}
    log = m["rx_conflict_log"]["ecu"] + m["rx_conflict_log"]["plant"]
    n_conflicts = m["rx_conflicts_ecu"] + m["rx_conflicts_plant"]
    assert len(log) == n_conflicts and all(e["n"] == 1 for e in log)  # every one resolved
    harmful = [e for e in log if (e["id"], e["counter"], e["accepted_crc"]) in replayed]
    accepted = len(harmful)
    resyncs = m["rx_resyncs_ecu"] + m["rx_resyncs_plant"]
    assert m["sync_duplicates"] == 0
    n_can_pass = len(intr.sent) - per_id[SYNC.frame_id]
    bound = binomial_upper(n_can_pass, 1 / 256)
    print(f"replays {len(intr.sent)} ({n_can_pass} without the syncs): {accepted} accepted "
          f"({accepted / n_can_pass:.4%}), {n_conflicts} conflicts, {resyncs} resyncs; "
          f"bound {bound}")
    assert accepted + resyncs <= bound
    assert m["final_state"] == "RUN" and m["dtcs"] == []
    if n_conflicts + resyncs == 0:
        assert r.rc == 0, r.stderr
    else:
        assert r.rc == 1 and m["second_sender_frames"] == n_conflicts + resyncs
        assert "second sender" in error_lines(r.stderr)[0]
    if accepted + resyncs == 0:  # every replay was refused: it changed nothing
        assert trace_equal(r, clean), first_difference(r, clean)
        assert_log_is_clean_plus_foreign(r, clean, intr.sent)
    elif resyncs == 0:
        # the refused ones changed nothing: identical until the tick before the first accepted
        # replay's twin showed up (the replay was used in that tick at the earliest)
        upto = min(e["tick"] for e in harmful) - 1
        assert trace_equal(r, clean, upto=upto), (first_difference(r, clean), upto)


# ------------------------------------------------------------------------------ filter
def test_29_bit_remote_and_wrong_length_frames_on_the_control_ids_are_counted_by_kind(
        tmp_path: Path, clean: Result) -> None:
    """The controller's acceptance filter: a 29-bit frame with the sensor (demand, sync) id, a
    remote frame and a frame of the wrong length on them are dropped before any check and
    counted by kind; for the sync they are refused syncs."""
    rng = random.Random(66)
    control = (SENSORS, DEMAND)

    def attack(intr: Intruder) -> None:
        for k in intr.syncs(*WINDOW):
            m = (SENSORS, DEMAND, SYNC)[k % 3]
            kind = (k // 3) % 3
            if kind == 0:
                intr.send(m.frame_id, random_frame(rng, m), extended=True)
            elif kind == 1:
                intr.send(m.frame_id, remote=True, dlc=m.length)
            else:
                n = rng.choice([x for x in range(9) if x != m.length])
                intr.send(m.frame_id, rng.randbytes(n))

    r, intr = run_attacked(tmp_path, "kinds", attack)
    assert_unchanged(r, clean, intr)

    def count(ids, pred) -> int:  # type: ignore[no-untyped-def]
        return sum(msg.arbitration_id in ids and pred(msg) for msg in intr.sent)

    ext = count({m.frame_id for m in (*control, SYNC)}, lambda x: x.is_extended_id)
    rtr_in = count({m.frame_id for m in control}, lambda x: x.is_remote_frame)
    short_in = count({m.frame_id for m in control},
                     lambda x: not x.is_extended_id and not x.is_remote_frame)
    bad_sync = count({SYNC.frame_id}, lambda x: not x.is_extended_id)
    m = r.metrics
    assert m["rx_filtered_ecu_by_kind"] == {"id": 0, "format": ext + rtr_in, "length": short_in}
    assert m["sync_rejected"] == m["sync_rejected_by_kind"]["filtered"] == bad_sync
    assert m["frames_rejected"] == 0  # none reached the E2E check
    assert m["rx_filtered_plant_by_kind"] == {  # the plant receives none of these ids
        "id": short_in + count({SYNC.frame_id}, lambda x: not x.is_extended_id
                               and not x.is_remote_frame),
        "format": ext + rtr_in + count({SYNC.frame_id}, lambda x: x.is_remote_frame),
        "length": 0}
    assert min(ext, rtr_in, short_in, bad_sync) > 50


# ------------------------------------------------------------------------------ plant side
def test_a_flood_of_forged_status_frames_puts_nothing_into_the_trace(tmp_path: Path,
                                                                     clean: Result) -> None:
    """The plant records the ECU's state (``ecu_state``) and reference from ETB_STATUS: only
    from frames its E2E check accepts. 1 s of random ETB_STATUS frames at the transport's pace
    leaves every column of the trace as in the clean run."""
    rng = random.Random(67)

    def frame() -> tuple[int, bytes]:
        data = bytearray(random_frame(rng, STATUS))
        data[3] = (data[3] & ~0x7) | rng.choice([3, 4, 5, 6, 7])  # made-up states
        return STATUS.frame_id, bytes(data)

    def attack(intr: Intruder) -> None:
        flood(intr, frame)

    r, intr = run_attacked(tmp_path, "status", attack)
    print(f"forged ETB_STATUS: {len(intr.sent)} frames")
    assert len(intr.sent) >= FLOOD_MIN_TICKS
    assert_unchanged(r, clean, intr)
    assert set(np.unique(r.trace["ecu_state"])) <= {0.0, 1.0}
    assert r.metrics["frames_rejected_by_plant_all"] == len(intr.sent)


def test_masquerades_that_pass_e2e_are_reported_and_fail_the_run(tmp_path: Path,
                                                                 clean: Result) -> None:
    """What E2E cannot refuse: frames forged with the message's data id and the next counter
    (a sender that knows the DBC). A forged ETB_SENSORS is accepted by the ECU, a forged
    ETB_STATUS by the plant (the trace shows its made-up state), a forged next BENCH_SYNC ticks
    the ECU early. Each leaves evidence, the genuine frame that follows (a conflict: the same
    counter, other content; a second sync for the tick just run), and the run fails with one
    error line instead of passing as a clean run."""
    forged_state = 5
    k_sensors = -1

    def forge(m, data: bytes, **changes: int) -> bytes:  # type: ignore[no-untyped-def]
        values = list(m.layout.unpack(data))
        for name, v in changes.items():
            values[m.layout.index(name)] = v
        return bytes(m.encode(values, (data[2] + 1) & 0xFF))

    def attack(intr: Intruder) -> None:
        nonlocal k_sensors
        k = next(intr.syncs(*WINDOW), -1)
        assert k >= 0
        data = intr.wait_for(SENSORS.frame_id, fresh=True)
        assert data is not None
        intr.send(SENSORS.frame_id, forge(SENSORS, data, Tps1Raw=4000))
        k_sensors = intr.tick
        next(intr.syncs(k + 300, WINDOW[1]), None)
        data = intr.wait_for(STATUS.frame_id, fresh=True)
        assert data is not None
        intr.send(STATUS.frame_id, forge(STATUS, data, EcuState=forged_state))
        next(intr.syncs(k + 600, WINDOW[1]), None)
        intr.wait_for(ACT.frame_id, fresh=True)  # the ECU has run the tick: forge the next sync
        t = intr.tick + 1
        intr.send(SYNC.frame_id, bytes(SYNC.encode(SYNC_TICK.values(t), t & 0xFF)))

    r, intr = run_attacked(tmp_path, "masquerade", attack)
    assert len(intr.sent) == 3
    assert r.rc == 1
    lines = error_lines(r.stderr)
    assert len(lines) == 1 and "second sender" in lines[0], r.stderr
    assert_lockstep_held(r)
    m = r.metrics
    assert m["second_sender_frames"] == 3
    assert (m["rx_conflicts_ecu"], m["rx_conflicts_plant"], m["sync_duplicates"]) == (1, 1, 1)
    assert [e["message"] for e in m["rx_conflict_log"]["ecu"]] == ["ETB_SENSORS"]
    assert [e["message"] for e in m["rx_conflict_log"]["plant"]] == ["ETB_STATUS"]
    assert forged_state in r.trace["ecu_state"]  # accepted: no E2E check can refuse it
    assert trace_equal(r, clean, upto=k_sensors)
    # the accepted forgery is on the timeline, the genuine frame it displaced is foreign
    assert m["foreign_frames"] == len(intr.sent)


def test_a_stream_of_foreign_frames_does_not_keep_a_dead_lockstep_alive() -> None:
    """The ECU's lockstep guard (no accepted BENCH_SYNC for ``LOCKSTEP_GUARD_S``) runs on every
    frame, not only when the bus is silent: a third member that keeps sending must not hide a
    plant that has stopped. No plant here at all, only the member: the ECU driver must end,
    with the lockstep lost at tick 0."""
    node = make_ecu(ECU, SPEC)
    channel = f"guard-{uuid.uuid4().hex}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    member = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()
    result = {}
    worker = threading.Thread(
        target=lambda: result.update(st=run_ecu_lockstep(node, ecu_bus, stop, lambda: 0, 100)),
        daemon=True)
    worker.start()
    rng = random.Random(68)
    give_up = time.monotonic() + 60.0  # a backstop for the broken case, not a timing bound
    try:
        while worker.is_alive() and time.monotonic() < give_up:
            member.send(can.Message(arbitration_id=SENSORS.frame_id, data=rng.randbytes(8),
                                    is_extended_id=False))
            time.sleep(0.002)  # far more often than the driver's 0.1 s receive slices
    finally:
        stop.set()
        worker.join(timeout=10.0)
        ecu_bus.shutdown()
        member.shutdown()
    st = result["st"]
    assert st.error is not None and "no accepted BENCH_SYNC" in st.error, st.error
    assert (st.lockstep_lost_at_tick, st.ticks) == (0, 0)
    assert len(node.rx.fifo) + node.rx.fifo_overruns > 100  # it did receive the stream


def test_the_bench_s_own_frame_faults_are_not_a_second_sender(tmp_path: Path) -> None:
    """The plant's own faults make the ECU resynchronise (a CRC burst longer than LOST_CAP) and
    see conflicts (a repeated counter with new data): the plant's shadow of the ECU's receive
    sees the same, so nothing is left to blame on a second sender and the run passes."""
    m, _ = run_scenario(tmp_path / "f", profile="sine", duration_s=1.6, seed=3,
                        faults=["crc-corrupt:8@0.5", "counter-repeat:3@1.1"])
    assert m["error"] is None and m["final_state"] == "RUN" and m["dtcs"] == []
    assert (m["rx_resyncs_ecu"], m["rx_conflicts_ecu"]) == (1, 3)
    assert (m["rx_resyncs_explained"], m["rx_conflicts_explained"]) == (1, 3)
    assert m["second_sender_frames"] == 0


def test_the_intruder_sees_what_a_member_sees() -> None:
    """The test's own premise: the tick a sync names is the one the plant sends it for."""
    for k in (0, 1, 255, 256, 1999, 65535):
        data = SYNC.encode(SYNC_TICK.values(k), k & 0xFF)
        assert SYNC_TICK.named(bytes(data)) == k


# ------------------------------------------------------------------------------ SecOC
SECOC = ("--set", "secoc=on", "--can-fd", "2")
# the secured bus as the run has it (the development key, key id 0): the intruder knows every
# layout, counter and freshness value on it, not the key
SEC_SPEC = SPEC.secured(load_key(DEV_KEY_PATH), 0)
WRONG_KEY = MacKey(bytes(range(16)))


@pytest.fixture(scope="module")
def clean_secoc(tmp_path_factory: pytest.TempPathFactory) -> Result:
    """The scenario with authenticated frames, without a third member."""
    tmp = tmp_path_factory.mktemp("clean-secoc")
    out = tmp / "o"
    p = start_hil("run", "etb", *SCENARIO, *SECOC, "--transport", "unix", "--channel",
                  "hostile-clean-secoc", "--no-plot", "--out", str(out), env=env(tmp))
    _, err = p.communicate(timeout=180)
    assert p.returncode == 0, err
    r = _load(out, p.returncode, err)
    m = r.metrics
    assert m["secoc"] and m["final_state"] == "RUN" and m["frames_rejected"] == 0
    assert all(len(body.split("##")[1]) == 1 + 2 * 16 for _, body, _ in r.log)  # 16-byte FD
    return r


def test_secoc_changes_no_control_value(clean: Result, clean_secoc: Result) -> None:
    """Authentication costs bytes on the bus, nothing in the loop: the trace is the plain
    run's, column for column."""
    assert trace_equal(clean_secoc, clean), first_difference(clean_secoc, clean)


def forged_secured(m, data: bytes, **changes: int) -> bytes:  # type: ignore[no-untyped-def]
    """What a member without the key sends best: the frame after ``data`` (a genuine one it
    saw), its values changed, the next E2E counter and the next freshness value, a MAC under
    another key."""
    values = list(m.layout.unpack(data[:m.layout.length]))
    for name, v in changes.items():
        values[m.layout.index(name)] = v
    fv = frame_fv(data) + 1  # the next freshness value
    authentic = m.layout.pack([0 if i in (m.crc_index, m.counter_index) else v
                               for i, v in enumerate(values)])
    protect(authentic, (data[2] + 1) & 0xFF, m.e2e)
    forged = SecOcLayout(m.secoc.data_id, m.secoc.auth_length, WRONG_KEY)
    return bytes(secure(authentic, fv, forged))


def test_with_secoc_crafted_frames_with_valid_crc_and_next_counter_are_all_rejected(
        tmp_path: Path, clean_secoc: Result) -> None:
    """The masquerades of the E2E test above, on a secured bus: a member that knows the DBC,
    the data ids and every counter and freshness value, but not the key, forges the next frame
    (valid CRC, next alive counter, next freshness value) of every authenticated message, once
    per five of its cycles, the three of the masquerade test (sensor, state, sync) among them.
    Every one is refused by its MAC and counted; the run is the clean secured run, exit 0, no
    second sender."""
    def attack(intr: Intruder) -> None:
        for k in intr.syncs(*WINDOW):
            for i, m in enumerate(SEC_SPEC):
                last = intr.history[m.frame_id]
                if m.secoc is None or not last or (k + i) % (5 * m.cycle_ticks):
                    continue
                if m is SEC_SPEC["BENCH_SYNC"]:
                    # the next tick's sync, named right, so only its MAC can refuse it
                    v = SYNC_TICK.values(intr.tick + 1)
                    intr.send(m.frame_id, forged_secured(m, last[-1], SyncTickHigh=v[
                        m.layout.index("SyncTickHigh")]))
                elif m.name == "ETB_SENSORS":
                    intr.send(m.frame_id, forged_secured(m, last[-1], Tps1Raw=4000))
                elif m.name == "ETB_STATUS":
                    intr.send(m.frame_id, forged_secured(m, last[-1], EcuState=5))
                else:
                    intr.send(m.frame_id, forged_secured(m, last[-1]))

    r, intr = run_attacked(tmp_path, "secoc-forged", attack, SECOC)
    per_id = Counter(msg.arbitration_id for msg in intr.sent)
    assert set(per_id) == {m.frame_id for m in SEC_SPEC if m.secoc is not None}
    assert min(per_id.values()) >= 2
    m = r.metrics
    n_sync = per_id[SYNC.frame_id]
    assert m["sync_rejected"] == m["sync_rejected_by_kind"]["mac"] + m[
        "sync_rejected_by_kind"]["stale"] == n_sync
    assert m["frames_rejected"] == m["frames_rejected_mac"]  # no E2E check saw a forgery
    assert 5 not in r.trace["ecu_state"]
    assert_unchanged(r, clean_secoc, intr)


def test_with_secoc_replayed_frames_are_all_rejected(tmp_path: Path,
                                                      clean_secoc: Result) -> None:
    """The replay attack above on a secured bus: old frames (valid CRC and MAC for their own
    freshness value), the last one included, one of each id per five of its cycles. The
    freshness value a receiver rebuilds is always past the last accepted one, so no replay is
    accepted (the E2E-only bus lets about 1 in 256 through); the run is the clean one."""
    rng = random.Random(65)

    def attack(intr: Intruder) -> None:
        for k in intr.syncs(*WINDOW):
            for i, m in enumerate(SEC_SPEC):
                old = intr.history[m.frame_id]
                if m.secoc is not None and (k + i) % (5 * m.cycle_ticks) == 0 and old:
                    intr.send(m.frame_id, old[-1] if k % 2 else rng.choice(old))

    r, intr = run_attacked(tmp_path, "secoc-replay", attack, SECOC)
    m = r.metrics
    per_id = Counter(msg.arbitration_id for msg in intr.sent)
    assert len(per_id) == len([x for x in SEC_SPEC if x.secoc is not None])
    assert m["frames_rejected"] == m["frames_rejected_mac"] > 0
    assert m["rx_conflicts_ecu"] == m["rx_conflicts_plant"] == m["rx_resyncs_ecu"] == 0
    assert_unchanged(r, clean_secoc, intr)
