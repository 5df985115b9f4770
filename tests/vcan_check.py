"""The vcan VM tier's plan and its host-side checks (``tools/vcan_vm.sh`` calls both).

    python tests/vcan_check.py plan PLAN     # the frames to inject, from the target's DBC files
    python tests/vcan_check.py check WORK    # after the VM: every check on its outputs

``plan`` writes one line per injection command, ``RUN TOOL ARGS...``: the VM runs the lockstep
scenario once per RUN on vcan0 and, once the run is ticking, each of that RUN's commands
(``cangen vcan0 ARGS -v``, whose ``-v`` line says which frame it sent; ``cansend vcan0 FRAME``).
The runs:

* ``foreign``: random ids, lengths and payloads (``cangen -I r -L r -D r``); on every id of the
  bus, frames the CAN controller's acceptance filter must drop: 29-bit (``-e``), remote
  (``-R``), wrong length (``-L``), and error frames whose class is that id (SocketCAN gives an
  error frame its class bits as id, e.g. ``CAN_ERR_RESTARTED`` = 0x100); random payloads at
  the right length on every id the ECU's COM does not receive (the sync, what the plant
  receives: they fail E2E);
* ``e2e-NAME``: random payloads at the right length on one id the ECU receives (they reach the
  E2E check and fail it: COM's error bucket may make the message invalid).

Three kinds of frame share one run, not a run each, because a run costs about a minute of
start-up in the software-emulated VM (python imports numpy and cantools there at 1/50 speed).

``check`` compares, for each injected run, against the clean run of the same scenario:

* its trace (``trace.npz``, ``np.array_equal`` per column) equals the clean one; or the run ends
  with exactly the E2E DTC of the message injected on (in LIMP if that DTC forces LIMP), and the
  trace equals the clean one before the DTC's first millisecond;
* every injected frame is counted exactly once where the rules below put it (``metrics.json``);
  the rules are written here from the DBC, not taken from the firmware's code:

  ECU: a standard frame (data or remote) of the sync's id is a rejected sync
  (``sync_rejected``); any other 29-bit, remote or error frame is
  ``rx_filtered_ecu_by_kind.format``; an id the ECU does not receive
  ``.id``; a wrong length ``.length``; the rest fails E2E (``frames_rejected``). Plant: a frame
  of a message it receives, standard, data, right length, fails E2E
  (``frames_rejected_by_plant_all``); every other one is ``rx_filtered_plant``. Frame log: a
  frame is ``foreign_frames`` unless the plant's COM accepted it or it is a standard data
  frame of a bus message the plant neither receives nor sends; every frame is logged
  (``frames_logged``), and candump saw as many frames as the plant logged;
* the injection ended while the run was still going (so every frame was read).

A random payload passes the 16-bit CRC once in 65536; a run with such a frame cannot be
predicted and is reported as inconclusive (not failed). The other checks: candump saw exactly
the frames of the clean run's ``frames.log``; they equal the unix transport's; the traces of
both are equal; ``candump -L vcan0 | cantools decode dbc/etb.dbc`` decoded every frame; and
``canplayer -I frames.log vcan0=CHANNEL`` put the unix run's log on vcan0 frame for frame; a
lockstep run with ``--flash`` (the UDS download, the reset, the new image) logs on vcan0 the
same frames as on the unix transport.
"""

from __future__ import annotations

import collections
import importlib
import json
import re
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from canlayer.dbc import BusSpec, MessageSpec  # noqa: E402
from canlayer.e2e import crc16_profile5  # noqa: E402
from hil.targets import Target, get_target  # noqa: E402

BENCH_NODE = "BENCH"
CAN_EFF_FLAG = 0x80000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x7FF
CAN_EFF_MASK = 0x1FFFFFFF
#: candump/cangen/cansend frame text: ID#DATA, ID#R, ID#Rn (3 hex digits standard, 8 extended
#: or error); cangen -v separates the data bytes with dots.
_FRAME = re.compile(r"([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(R[0-9A-Fa-f]?|[0-9A-Fa-f.]*)")
INJECT_GAP_MS = 1
PROBE_ID = 0x7FF  # vcan_vm.sh sends it until cantools decode is up (not an id of the bus)
N_RANDOM = 300  # frames of cangen -I r -L r -D r
N_FORMAT = 5  # frames of each 29-bit, remote and wrong-length cangen, per id
N_E2E = 100  # bad-E2E frames on one ECU-received id
N_E2E_OTHERS = 40  # bad-E2E frames on each other id


class Frame(NamedTuple):
    can_id: int  # 11 or 29 bits (an error frame: its class bits)
    extended: bool
    remote: bool
    error: bool
    data: bytes
    rtr_len: int = 0  # a remote frame's requested length (candump writes it: 080#R5)

    @property
    def token(self) -> str:
        """The frame as candump -L writes it."""
        if self.error:
            head = f"{CAN_ERR_FLAG | self.can_id:08X}"
        elif self.extended:
            head = f"{self.can_id:08X}"
        else:
            head = f"{self.can_id:03X}"
        if self.remote:
            return f"{head}#R{self.rtr_len:X}" if self.rtr_len else f"{head}#R"
        return f"{head}#{self.data.hex().upper()}"


def parse_frame(text: str) -> Frame:
    m = _FRAME.fullmatch(text)
    if m is None:
        raise ValueError(f"not a candump frame: {text!r}")
    head, body = m.groups()
    raw = int(head, 16)
    error = len(head) == 8 and bool(raw & CAN_ERR_FLAG)
    extended = len(head) == 8 and not error
    can_id = raw & (CAN_EFF_MASK if extended else CAN_SFF_MASK)
    if body[:1].upper() == "R":
        return Frame(can_id, extended, True, False, b"", int(body[1:2] or "0", 16))
    return Frame(can_id, extended, False, error, bytes.fromhex(body.replace(".", "")))


def read_frames(path: Path) -> list[Frame]:
    """The frames of a candump -L log, a frames.log or cangen -v output, in file order."""
    out = []
    for line in path.read_text().splitlines():
        for word in line.split():
            if "#" in word:
                out.append(parse_frame(word))
                break
    return out


def candump_rows(path: Path) -> list[tuple[float, str, str]]:
    """(timestamp, channel, ID#DATA) of every line of a candump -L log or frames.log."""
    rows = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0].startswith("("):
            rows.append((float(parts[0].strip("()")), parts[1], parts[2]))
    return rows


# ----------------------------------------------------------------------------- the bus
class Bus(NamedTuple):
    """What the checks need from the target's DBC files."""

    spec: BusSpec
    sync: MessageSpec  # the bench's lockstep trigger
    ecu_rx: dict[int, MessageSpec]  # what the ECU's COM receives (the sync excluded)
    plant_rx: dict[int, MessageSpec]  # what the plant's COM receives
    plant_tx: frozenset[int]  # what the plant sends (the lockstep sync included)
    e2e_dtc: dict[str, tuple[str, bool]]  # message -> (its E2E DTC, whether it forces LIMP)
    diag_rx: frozenset[int]  # the ECU's UDS request ids (physical, functional): its tester's


def bus_of(target: Target) -> Bus:
    spec = target.bus_spec()
    syncs = [m for m in spec.sent_by([BENCH_NODE]) if m.tick_end]
    ecu_rx = {m.frame_id: m for m in spec.received_by([target.ecu.node])
              if BENCH_NODE not in m.senders}
    plant_rx = {m.frame_id: m for m in spec.received_by(target.plant.nodes)}
    plant_tx = frozenset(m.frame_id for m in spec.tx_order((*target.plant.nodes, BENCH_NODE)))
    app = importlib.import_module(target.ecu.app_class.__module__)
    limp_mask = getattr(app, "LIMP_DTC_MASK", 0xFFFF)
    e2e_dtc = {}
    for bit, (name, reason, _unit) in target.ecu.dtc_info.items():
        for m in ecu_rx.values():
            if name.endswith("_E2E") and reason.startswith(f"{m.name} "):
                e2e_dtc[m.name] = (name, bool(limp_mask >> bit & 1))
    phys, _resp, func = spec.diag_ids(target.ecu.node)
    diag_rx = frozenset(i for i in (phys, func) if i is not None)
    return Bus(spec, syncs[0], ecu_rx, plant_rx, plant_tx, e2e_dtc, diag_rx)


# ----------------------------------------------------------------------------- plan
def plan(bus: Bus) -> list[tuple[str, str, str]]:
    """``(run, tool, args)`` of every injection command (see the module docstring)."""
    g = f"-g {INJECT_GAP_MS}"
    out = [("foreign", "cangen", f"{g} -I r -L r -D r -n {N_RANDOM}")]
    for m in bus.spec:
        i, n = f"{m.frame_id:03X}", m.length
        out.append(("foreign", "cangen", f"{g} -e -I {i} -L {n} -D r -n {N_FORMAT}"))
        out.append(("foreign", "cangen", f"{g} -R -I {i} -L {n} -n {N_FORMAT}"))
        for wrong in sorted({n - 1, n + 1 if n < 8 else 0}):
            out.append(("foreign", "cangen", f"{g} -I {i} -L {wrong} -D r -n {N_FORMAT}"))
        for fill in ("00", "A5"):
            out.append(("foreign", "cansend", f"{CAN_ERR_FLAG | m.frame_id:08X}#{fill * n}"))
    for m in bus.spec:
        if m.frame_id not in bus.ecu_rx:
            out.append(("foreign", "cangen",
                        f"{g} -I {m.frame_id:03X} -L {m.length} -D r -n {N_E2E_OTHERS}"))
    for m in bus.ecu_rx.values():
        out.append((f"e2e-{m.name}", "cangen",
                    f"{g} -I {m.frame_id:03X} -L {m.length} -D r -n {N_E2E}"))
    return out


# ----------------------------------------------------------------------------- expectations
class Expected(NamedTuple):
    counts: dict[str, int]  # metrics.json key (by_kind flattened) -> frames it must gain
    lucky: list[Frame]  # frames that passed the CRC by chance: the outcome is unpredictable


def _crc_ok(m: MessageSpec, data: bytes) -> bool:
    return m.e2e is not None and data[0] | data[1] << 8 == crc16_profile5(data, m.e2e.data_id)


def expected(frames: Iterable[Frame], bus: Bus) -> Expected:
    """What each injected frame must add to the run's counters (module docstring)."""
    c: collections.Counter[str] = collections.Counter()
    lucky = []
    known = {m.frame_id for m in bus.spec}
    for f in frames:
        plain = not (f.extended or f.remote or f.error)  # a standard data frame
        c["frames_logged"] += 1
        # the plant's frame log: foreign unless its COM took it (never, unless lucky) or it is
        # a data frame of a message of the bus that the plant neither receives nor sends
        unsupervised = (plain and f.can_id in known and f.can_id not in bus.plant_rx
                        and f.can_id not in bus.plant_tx)
        if not unsupervised:
            c["foreign_frames"] += 1
        # ECU
        if not (f.extended or f.error) and f.can_id == bus.sync.frame_id:
            c["sync_rejected"] += 1  # remote and wrong length too: the sync's own check
            if plain and len(f.data) == bus.sync.length and _crc_ok(bus.sync, f.data):
                lucky.append(f)
        elif not plain:
            c["rx_filtered_ecu_by_kind.format"] += 1
        elif f.can_id in bus.diag_rx:
            pass  # the UDS server's: it may answer (counted in uds.frames_sent), never filtered
        elif f.can_id not in bus.ecu_rx:
            c["rx_filtered_ecu_by_kind.id"] += 1
        elif len(f.data) != bus.ecu_rx[f.can_id].length:
            c["rx_filtered_ecu_by_kind.length"] += 1
        else:
            c["frames_rejected"] += 1
            if _crc_ok(bus.ecu_rx[f.can_id], f.data):
                lucky.append(f)
        # plant
        m = bus.plant_rx.get(f.can_id)
        if plain and m is not None and len(f.data) == m.length:
            c["frames_rejected_by_plant_all"] += 1
            if _crc_ok(m, f.data):
                lucky.append(f)
        else:
            c["rx_filtered_plant"] += 1
    return Expected(dict(c), lucky)


COUNTED = ("frames_logged", "foreign_frames", "sync_rejected", "rx_filtered_ecu_by_kind.format",
           "rx_filtered_ecu_by_kind.id", "rx_filtered_ecu_by_kind.length", "frames_rejected",
           "frames_rejected_by_plant_all", "rx_filtered_plant")


def metric(m: dict, key: str) -> int:
    head, _, tail = key.partition(".")
    return int(m[head][tail] if tail else m[head])


def trace_diff(a: Path, b: Path) -> dict[str, int]:
    """Column -> first differing row, for every column of two trace.npz that differs."""
    out = {}
    with np.load(a) as ta, np.load(b) as tb:
        if set(ta.files) != set(tb.files):
            return {"<columns>": 0}
        for col in ta.files:
            x, y = ta[col], tb[col]
            if x.shape != y.shape:
                out[col] = min(len(x), len(y))
            elif not np.array_equal(x, y):
                out[col] = int(np.flatnonzero(x != y)[0])
    return out


class Outcome(NamedTuple):
    problems: list[str]
    summary: str
    inconclusive: bool = False


def check_injected_run(run: Path, clean: Path, frames: list[Frame], bus: Bus,
                       target_message: str | None) -> Outcome:
    """Check one injected run against the clean run of the same scenario (module docstring).
    ``target_message``: the ECU-received message injected on with the right length (an
    ``e2e-NAME`` run), whose E2E DTC is then an allowed outcome."""
    problems = []
    m = json.loads((run / "metrics.json").read_text())
    m0 = json.loads((clean / "metrics.json").read_text())
    exp = expected(frames, bus)
    for key in COUNTED:
        want = metric(m0, key) + exp.counts.get(key, 0)
        if key in ("frames_logged", "rx_filtered_plant"):
            # the ECU's answers to what hit its UDS request ids: logged, and not the plant's
            want += m["uds"]["frames_sent"] - m0["uds"]["frames_sent"]
        if metric(m, key) != want:
            problems.append(f"{key} = {metric(m, key)}, expected {want} "
                            f"({metric(m0, key)} in the clean run + {exp.counts.get(key, 0)})")
    if m.get("error"):
        problems.append(f"the run failed: {m['error']}")
    diff = trace_diff(clean / "trace.npz", run / "trace.npz")
    dtcs = {d["dtc"]: d["first_ms"] for d in m.get("dtcs", [])}
    if not diff and not dtcs and m["final_state"] == m0["final_state"]:
        outcome = "trace == clean run's"
    elif target_message in bus.e2e_dtc and dtcs:
        dtc, limps = bus.e2e_dtc[target_message]
        want_state = "LIMP" if limps else m0["final_state"]
        outcome = f"{', '.join(sorted(dtcs))} at {min(dtcs.values())} ms, {m['final_state']}"
        if set(dtcs) != {dtc}:
            problems.append(f"DTCs {sorted(dtcs)}: expected the trace of the clean run or "
                            f"{dtc} alone")
        elif m["final_state"] != want_state:
            problems.append(f"final state {m['final_state']} with {dtc}, expected {want_state}")
        elif diff and min(diff.values()) < dtcs[dtc]:
            first = min(diff, key=diff.get)  # type: ignore[arg-type]
            problems.append(f"the trace differs from the clean run's at row {diff[first]} "
                            f"({first}), before {dtc} at {dtcs[dtc]} ms")
        else:
            outcome += f", trace == clean run's before {dtcs[dtc]} ms"
    else:
        outcome = f"trace differs {diff}, DTCs {sorted(dtcs)}, {m['final_state']}"
        problems.append(f"expected the clean run's trace: {outcome}")
    summary = (f"{len(frames)} frames injected: {outcome}; foreign_frames "
               f"{m['foreign_frames'] - m0['foreign_frames']}, rx_filtered_ecu_by_kind "
               f"{_by_kind_delta(m, m0)}, sync_rejected {m['sync_rejected']}, "
               f"frames_rejected {m['frames_rejected']} (ECU) "
               f"{m['frames_rejected_by_plant_all']} (plant), rx_filtered_plant "
               f"{m['rx_filtered_plant'] - m0['rx_filtered_plant']}")
    if exp.lucky:
        return Outcome([], f"{summary}; INCONCLUSIVE: {len(exp.lucky)} random frame(s) passed "
                           f"the CRC by chance ({', '.join(f.token for f in exp.lucky)})", True)
    return Outcome(problems, summary)


def _by_kind_delta(m: dict, m0: dict) -> dict[str, int]:
    a, b = m["rx_filtered_ecu_by_kind"], m0["rx_filtered_ecu_by_kind"]
    return {k: a[k] - b[k] for k in a}


# ----------------------------------------------------------------------------- the VM's checks
def check_clean(work: Path) -> list[str]:
    """candump == frames.log (socketcan) == frames.log (unix), traces equal."""
    problems = []
    # vcan queues each frame on the sending CPU's backlog, so a reader can get two senders'
    # frames out of order; the kernel timestamp (taken at send) is causal.
    dump = [r[2] for r in sorted(candump_rows(work / "candump.log"), key=lambda r: r[0])]
    run = [r[2] for r in candump_rows(work / "run_vcan" / "frames.log")]
    unix = [r[2] for r in candump_rows(work / "run_unix" / "frames.log")]
    print(f"candump -L vcan0: {len(dump)} frames; frames.log (socketcan): {len(run)}; "
          f"frames.log (unix): {len(unix)}")
    if dump != run:
        problems.append("candump did not see exactly the frames of the run's log")
    if run != unix:
        problems.append("socketcan and unix payload sequences differ")
    diff = trace_diff(work / "run_unix" / "trace.npz", work / "run_vcan" / "trace.npz")
    if diff:
        problems.append(f"socketcan and unix traces differ: {diff}")
    if not problems:
        print("candump == frames.log (socketcan) == frames.log (unix): payloads bit-identical; "
              "trace.npz equal")
    return problems


def check_decode(work: Path, bus: Bus, dbc: Path) -> list[str]:
    """``candump -L vcan0 | cantools decode DBC`` (run live during the clean run)."""
    import cantools

    db = cantools.database.load_file(str(dbc))
    names = {m.frame_id: m.name for m in db.messages}
    assert PROBE_ID not in {m.frame_id for m in bus.spec}
    text = (work / "decoded.txt").read_text()
    heads = [(t, rest) for t, rest in re.findall(r"^\(\d+\.\d+\) vcan0 (\S+) ::(.*)$", text,
                                                  flags=re.M)
             if parse_frame(t).can_id != PROBE_ID]  # vcan_vm.sh's probes: is cantools up?
    decoded = collections.Counter()
    unknown = collections.Counter()
    for token, rest in heads:
        f = parse_frame(token)
        if f.can_id in names:
            decoded[names[f.can_id]] += 1
        elif "Unknown frame id" in rest:
            unknown[f.can_id] += 1
    dump = collections.Counter(r[2] for r in candump_rows(work / "candump.log"))
    got = collections.Counter(t for t, _ in heads)
    problems = []
    if got != dump:
        problems.append(f"cantools decode saw {sum(got.values())} frames, candump -L "
                        f"{sum(dump.values())}")
    blocks = collections.Counter(re.findall(r"^([A-Z][A-Z0-9_]*)\($", text, flags=re.M))
    if blocks != decoded:
        problems.append(f"decoded blocks {dict(blocks)} != frames of the DBC's ids "
                        f"{dict(decoded)}")
    print(f"candump -L vcan0 | cantools decode {dbc.relative_to(REPO)}: "
          f"{sum(decoded.values())} frames decoded ({', '.join(sorted(decoded))}), "
          f"{sum(unknown.values())} of ids not in it "
          f"({', '.join(f'0x{i:X}' for i in sorted(unknown))})")
    if not decoded:
        problems.append("nothing was decoded")
    return problems


def check_canplayer(work: Path) -> list[str]:
    """``canplayer -I run_unix/frames.log vcan0=CHANNEL`` as candump saw it."""
    log = work / "run_unix" / "frames.log"
    sent = [r[2] for r in candump_rows(log)]
    seen = candump_rows(work / "replay.log")
    print(f"canplayer -I {log.relative_to(work)} vcan0={candump_rows(log)[0][1]}: "
          f"{len(sent)} frames in the log, candump -L vcan0 saw {len(seen)}")
    problems = []
    if [r[2] for r in seen] != sent:
        problems.append("canplayer's replay on vcan0 is not the log's frames in order")
    if {r[1] for r in seen} != {"vcan0"}:
        problems.append("the replay was not on vcan0")
    return problems


def check_injections(work: Path, bus: Bus) -> tuple[list[str], int]:
    problems = []
    n_inconclusive = 0
    runs = sorted(p for p in (work / "inj").iterdir() if p.is_dir())
    if not runs:
        return ["no injected runs"], 0
    for d in runs:
        name = d.name
        frames = read_frames(d / "injected.txt") if (d / "injected.txt").exists() else []
        pre = []
        if (d / "inject.err").exists() and (d / "inject.err").read_text().strip():
            pre.append(f"injection errors: {(d / 'inject.err').read_text().strip()}")
        if not (d / "while_running").exists():
            pre.append("the run was not going any more when the injection ended")
        if not frames:
            pre.append("nothing was injected")
        if not (d / "metrics.json").exists():
            pre.append("no metrics.json")
        if pre:
            problems += [f"{name}: {p}" for p in pre]
            print(f"  {name}: FAILED: {'; '.join(pre)}")
            continue
        target = name[4:] if name.startswith("e2e-") else None
        try:
            out = check_injected_run(d, work / "inj_clean", frames, bus, target)
            dump = candump_rows(d / "candump.log")
        except (OSError, ValueError, KeyError) as exc:
            problems.append(f"{name}: {type(exc).__name__}: {exc}")
            print(f"  {name}: FAILED: {type(exc).__name__}: {exc}")
            continue
        logged = json.loads((d / "metrics.json").read_text())["frames_logged"]
        if len(dump) != logged:
            out.problems.append(f"candump saw {len(dump)} frames, the plant logged {logged}")
        missing = collections.Counter(f.token for f in frames) - collections.Counter(
            r[2] for r in dump)
        if missing:
            out.problems.append(f"candump did not see {sum(missing.values())} injected frames")
        n_inconclusive += out.inconclusive
        print(f"  {name}: {out.summary}")
        for p in out.problems:
            print(f"    FAILED: {p}")
        problems += [f"{name}: {p}" for p in out.problems]
    return problems, n_inconclusive


def check_system(work: Path) -> list[str]:
    """The etb+winch run on CAN FD over vcan0 against the same run on the unix transport: each
    member's trace equal, the frame logs equal line for line but the channel, every frame FD."""
    vcan, unix = work / "sys_vcan", work / "sys_unix"
    problems = []
    for member in ("etb", "winch"):
        diff = trace_diff(vcan / member / "trace.npz", unix / member / "trace.npz")
        if diff:
            problems.append(f"etb+winch on vcan0: {member}'s trace differs from unix: {diff}")
    a, b = ([line.split()[2] for line in (d / "frames.log").read_text().splitlines()]
            for d in (vcan, unix))  # ID##FLAGSDATA, an FD frame's candump -L word
    if a != b:
        problems.append(f"etb+winch: vcan0's frames.log ({len(a)} frames) differs from unix's "
                        f"({len(b)})")
    if not a or not all("##" in w for w in a):
        problems.append("etb+winch on vcan0: not every frame of frames.log is CAN FD")
    return problems


def check_flash(work: Path) -> list[str]:
    """``hil run etb --flash IMAGE@S`` on vcan0 against the same run on the unix transport:
    the flash went through on both (the image's version booted after the reset), the traces
    are equal (the new gains act the same after the reset), and the frame logs, UDS frames
    included, are equal line for line but the channel."""
    vcan, unix = work / "flash_vcan", work / "flash_unix"
    problems = []
    for d in (vcan, unix):
        m = json.loads((d / "metrics.json").read_text())
        flash, boot = m.get("flash") or {}, m.get("boot") or {}
        if flash.get("error") or boot.get("version") != flash.get("image_version"):
            problems.append(f"--flash in {d.name}: {flash.get('error')} (booted "
                            f"{boot.get('version')}, image {flash.get('image_version')})")
    diff = trace_diff(vcan / "trace.npz", unix / "trace.npz")
    if diff:
        problems.append(f"--flash on vcan0: the trace differs from unix's: {diff}")
    a, b = ([" ".join(line.split()[i] for i in (0, 2))
             for line in (d / "frames.log").read_text().splitlines()] for d in (vcan, unix))
    if a != b:
        problems.append(f"--flash: vcan0's frames.log ({len(a)} frames) differs from unix's "
                        f"({len(b)})")
    if not any("7E0#" in w for w in a):
        problems.append("--flash on vcan0: no UDS request in frames.log")
    # the run's bus is secured (SecOC): every COM frame 16 bytes of CAN FD, the UDS ones classic
    m = json.loads((vcan / "metrics.json").read_text())
    com = [w.split()[1] for w in a if not w.split()[1].startswith(("7E0#", "7E8#", "7DF#"))]
    if not m.get("secoc") or not com or any(
            "##" not in f or len(f.split("##")[1]) != 1 + 2 * 16 for f in com):
        problems.append(f"--flash with SecOC on vcan0: secoc={m.get('secoc')}, not every one of "
                        f"{len(com)} COM frames a 16-byte CAN FD frame")
    rejected = (m.get("frames_rejected"), m.get("frames_rejected_by_plant_all"))
    if any(rejected):
        problems.append(f"--flash with SecOC on vcan0: frames rejected (ECU, plant) {rejected}")
    return problems


def check_all(work: Path, target: str = "etb") -> int:
    bus = bus_of(get_target(target))
    problems: list[str] = []
    n_inconclusive = 0
    checks = (("clean run", lambda: check_clean(work)),
              ("decode", lambda: check_decode(work, bus, REPO / "dbc" / "etb.dbc")),
              ("canplayer", lambda: check_canplayer(work)),
              ("etb+winch on CAN FD", lambda: check_system(work)),
              ("flash in a lockstep run", lambda: check_flash(work)))
    for name, check in checks:
        try:
            problems += check()
        except (OSError, ValueError, KeyError, IndexError) as exc:  # a missing or bad output
            problems.append(f"{name}: {type(exc).__name__}: {exc}")
    print("--- foreign frames injected with cangen/cansend during lockstep runs on vcan0")
    try:
        inj, n_inconclusive = check_injections(work, bus)
        problems += inj
    except (OSError, ValueError, KeyError, IndexError) as exc:
        problems.append(f"injections: {type(exc).__name__}: {exc}")
    for p in problems:
        print(f"MISMATCH: {p}")
    if n_inconclusive:
        print(f"note: {n_inconclusive} run(s) inconclusive (a random payload passed the CRC)")
    return 1 if problems else 0


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "plan":
        lines = [" ".join(row) for row in plan(bus_of(get_target("etb")))]
        Path(argv[1]).write_text("\n".join(lines) + "\n")
        return 0
    if len(argv) == 2 and argv[0] == "check":
        return check_all(Path(argv[1]))
    print(__doc__.split("\n\n")[1], file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
