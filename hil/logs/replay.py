"""``hil replay LOG --target T``: log-replay regression of a lone ECU.

A recorded candump ``-L`` log (a bench run's ``frames.log``, ``candump -L`` of a vehicle bus)
is cut into ticks; every frame of it that the ECU's DBC node does not send (the plant's, the
vehicle's, the bench's, foreign ones) is fed, tick by tick and in the recorded order, to a real
:class:`~firmware.node.EcuNode` of the target, built from its calibration as ``hil run`` builds
it (``--cal``, the target options' defaults, ``--set``; a fresh NVM). The frames the ECU sends
are compared with the recording's ECU frames, per tick and message.

Ticks. A log with the bench's lockstep trigger (``BENCH_SYNC``) is cut by it: a tick's input
is the frames up to and including its sync, its ECU frames those after the sync (the ECU ticks
when it accepts the sync, as in a lockstep run). The first sync's named tick starts the ECU's
tick count, so a log cut from the middle of a run replays too. A log without one (a realtime
run, a vehicle bus) is cut by its timestamps: tick ``floor((t - t_first) / 1 ms)``; the ECU is
fed a tick's input frames and then ticks once, every tick from the first to the last.

Comparison. By default exactly: a frame's bytes. With ``--signal-tol NAME=TOL`` (absolute, in
the DBC's physical unit; NAME a signal or MESSAGE.SIGNAL) every signal is decoded and compared
within its tolerance (0 for one not named), *except* the E2E CRC and counter and the SecOC
freshness value and MAC, which are left out unless named: a signal that differs within its
tolerance changes the CRC and the MAC, so comparing them would fail every such frame. A frame
recorded but not replayed (or the reverse) is a mismatch. The report (``replay.json``) holds
the counts, the first mismatches (tick, message, signal, recorded, replayed) and each signal's
largest absolute difference; ``replayed.log`` is the ECU's frames as a candump ``-L`` log.

Nothing in the ECU's path reads a clock: the same log and calibration give the same result.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from canlayer.dbc import SECOC_FV_SIGNAL, SECOC_MAC_SIGNAL, BusSpec, SyncTick
from canlayer.params import CalibrationError
from canlayer.timebase import TICK_S
from hil.errors import RunError
from hil.logs.tools import Frame, LogBus, find_signal, load_bus, read_frames
from hil.run.config import RunConfig

MAX_MISMATCHES = 20  # the first mismatches listed in the report
EPS = 1e-9  # a difference within the tolerance up to float rounding
BENCH_NODE = "BENCH"


@dataclass
class Tick:
    inputs: list[Frame] = field(default_factory=list)
    recorded: list[Frame] = field(default_factory=list)
    replayed: list[can.Message] = field(default_factory=list)


@dataclass
class ReplayInput:
    """What the replay needs besides the log: the target, its calibration, the tolerances."""

    target: str
    sets: dict[str, Any] = field(default_factory=dict)
    cal: dict[str, Any] = field(default_factory=dict)
    cal_file: str | None = None
    options: dict[str, str] = field(default_factory=dict)
    signal_tol: dict[str, float] = field(default_factory=dict)
    dbc: list[str] = field(default_factory=list)
    key_file: str | None = None


def parse_tol_items(items: Sequence[str]) -> dict[str, float]:
    """``--signal-tol NAME=TOL`` items (RunError: malformed)."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            tol = float(value)
        except ValueError:
            tol = math.nan
        if not sep or not name.strip() or not math.isfinite(tol) or tol < 0:
            raise RunError(f"bad --signal-tol {item!r}: NAME=TOL expected, TOL a number >= 0 "
                           "in the signal's DBC unit")
        out[name.strip()] = tol
    return out


def _ecu_messages(spec: BusSpec, node: str) -> list:
    return spec.sent_by([node])


def _protection_fields(m: Any) -> set[str]:
    """The E2E CRC and counter and the SecOC freshness value and MAC of a message."""
    out = {m.signal_names[i] for i in (m.crc_index, m.counter_index) if i is not None}
    if m.secoc is not None:
        out |= {SECOC_FV_SIGNAL, SECOC_MAC_SIGNAL}
    return out


def resolve_tolerances(spec: BusSpec, node: str, tol: Mapping[str, float]
                       ) -> dict[tuple[str, str], float]:
    """``{(message, signal): tol}`` for the ECU's messages (RunError: a bad tolerance; an
    unknown or ambiguous name, by :func:`hil.logs.tools.find_signal`)."""
    pairs = [(m.name, s.name) for m in _ecu_messages(spec, node) for s in m.message.signals]
    out: dict[tuple[str, str], float] = {}
    for name, value in tol.items():
        if not isinstance(value, int | float) or isinstance(value, bool) \
                or not math.isfinite(value) or value < 0:
            raise RunError(f"signal tolerance {name}={value!r}: a number >= 0 expected")
        out[find_signal(name, pairs, f"the messages {node} sends",
                               "signal tolerance: ")] = float(value)
    return out


def _to_message(f: Frame) -> can.Message:
    return can.Message(timestamp=f.t, arbitration_id=f.can_id, is_extended_id=f.extended,
                       is_remote_frame=f.remote, is_error_frame=f.error, is_fd=f.fd,
                       bitrate_switch=f.fd, data=f.data)


def _line(t: float, iface: str, msg: can.Message) -> str:
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    data = bytes(msg.data).hex().upper()
    body = f"#{int(msg.bitrate_switch)}{data}" if msg.is_fd else data
    return f"({t:.6f}) {iface} {ident}#{body}"


class Replay:
    """One replay: the log cut into ticks, the ECU built and fed, the comparison."""

    def __init__(self, log: Path, inp: ReplayInput) -> None:
        from hil.targets import TargetError, get_target

        self.log = log
        self.inp = inp
        try:
            self.target = get_target(inp.target)
        except TargetError as exc:
            raise RunError(str(exc)) from None
        self.node = self.target.ecu.node
        self.cfg = RunConfig(target=inp.target, sets=dict(inp.sets), cal=dict(inp.cal),
                             cal_file=inp.cal_file, options=dict(inp.options),
                             key_file=inp.key_file)
        try:
            self.spec = self.cfg.bus_spec()  # the ECU's bus (secured if its calibration says)
        except CalibrationError as exc:
            raise RunError(f"--set {exc}" if inp.sets else f"calibration: {exc}") from None
        dbcs = [Path(p) for p in inp.dbc] if inp.dbc else self._default_dbcs()
        self.bus: LogBus = load_bus(dbcs)
        self.tol = resolve_tolerances(self.spec, self.node, inp.signal_tol)

    def _default_dbcs(self) -> list[Path]:
        beside = self.log.parent / "bus.dbc"
        return [beside] if beside.is_file() else self.target.dbc_paths()

    # ------------------------------------------------------------------ cutting
    def _is_ecu(self, f: Frame) -> bool:
        if f.remote or f.error:
            return False
        m = self.bus.by_key.get((f.can_id, f.extended))
        return m is not None and self.node in m.senders

    def cut(self) -> tuple[list[Tick], dict]:
        """The log's frames as ticks, and what was seen (counts, the unknown ids)."""
        frames = list(read_frames(self.log))
        syncs = [m for m in self.spec.sent_by([BENCH_NODE]) if m.tick_end]
        sync_id = syncs[0].frame_id if syncs else None
        is_sync = [f.can_id == sync_id and not f.extended and not f.remote and not f.error
                   for f in frames]
        by_sync = any(is_sync)
        unknown: Counter = Counter()
        n_ecu = n_in = 0
        ticks: list[Tick] = []
        first_tick = 0
        if by_sync:
            first = frames[is_sync.index(True)]
            if len(first.data) == syncs[0].length:
                first_tick = SyncTick(syncs[0]).named(first.data)
            k = 0
            ticks.append(Tick())
            for f, sync in zip(frames, is_sync, strict=True):
                if (f.can_id, f.extended) not in self.bus.by_key and not f.error:
                    unknown[f.can_id] += 1
                if self._is_ecu(f):
                    n_ecu += 1
                    ticks[max(k - 1, 0)].recorded.append(f)
                    continue
                n_in += 1
                ticks[k].inputs.append(f)
                if sync:
                    k += 1
                    ticks.append(Tick())
        else:
            t0 = frames[0].t if frames else 0.0
            for f in frames:
                if (f.can_id, f.extended) not in self.bus.by_key and not f.error:
                    unknown[f.can_id] += 1
                k = max(0, math.floor((f.t - t0) / TICK_S + 1e-6))
                while len(ticks) <= k:
                    ticks.append(Tick())
                if self._is_ecu(f):
                    n_ecu += 1
                    ticks[k].recorded.append(f)
                else:
                    n_in += 1
                    ticks[k].inputs.append(f)
        if not frames:
            raise RunError(f"log {self.log}: no frames")
        if n_ecu == 0:
            raise RunError(f"log {self.log}: no frame of {self.node} (the ECU's DBC node, in "
                           f"{self.bus.shown}): nothing to compare the replay with (a log cut "
                           f"of the ECU's frames? replay the whole bus's log)")
        if n_in == 0:
            raise RunError(f"log {self.log}: only {self.node}'s frames, no input frame to "
                           "replay into the ECU (a log cut to the ECU's frames?)")
        while ticks and not ticks[-1].inputs and not ticks[-1].recorded:
            ticks.pop()
        info = {"frames": len(frames), "ecu_frames": n_ecu, "input_frames": n_in,
                "unknown": unknown, "cut": "sync" if by_sync else "timestamp",
                "first_tick": first_tick, "fd": any(f.fd for t in ticks for f in t.recorded)}
        return ticks, info

    # ------------------------------------------------------------------ feeding
    def feed(self, ticks: list[Tick], info: dict) -> Any:
        from firmware.node import make_ecu

        t = self.target
        with tempfile.TemporaryDirectory(prefix="hil-replay-nvm-") as nvm:
            try:
                ecu = make_ecu(t.ecu, self.spec, self.cfg.calibration_overrides(t),
                               fd=info["fd"], nvm_dir=str(Path(nvm) / t.name),
                               key=self.cfg.key())
            except CalibrationError as exc:
                raise RunError(f"--set {exc}" if self.inp.sets else f"calibration: {exc}") \
                    from None
            ecu.executive.tick_count = info["first_tick"]
            by_sync = info["cut"] == "sync"
            for tick in ticks:
                for f in tick.inputs:
                    if ecu.on_frame(_to_message(f)) and by_sync:
                        tick.replayed.extend(ecu.tick())
                if not by_sync:
                    tick.replayed.extend(ecu.tick())
            return ecu

    # ------------------------------------------------------------------ comparing
    def compare(self, ticks: list[Tick], info: dict) -> dict:
        by_id = self.spec.by_id
        with_tol = bool(self.tol)
        compared = equal = missing = extra = 0
        first: list[dict] = []
        per_message: Counter = Counter()
        max_diff: dict[str, float] = {}
        excluded: set[str] = set()
        names: dict[tuple[str, str], str] = {}

        def note(k: int, msg: str, sig: str | None, rec: Any, rep: Any) -> None:
            if len(first) < MAX_MISMATCHES:
                first.append({"tick": k, "message": msg, "signal": sig, "recorded": rec,
                              "replayed": rep})

        for k0, tick in enumerate(ticks):
            k = k0 + info["first_tick"]
            rec_by: dict[tuple[int, bool], list[bytes]] = {}
            rep_by: dict[tuple[int, bool], list[bytes]] = {}
            for f in tick.recorded:
                rec_by.setdefault((f.can_id, f.extended), []).append(f.data)
            for m in tick.replayed:
                rep_by.setdefault((m.arbitration_id, m.is_extended_id), []).append(
                    bytes(m.data))
            for key in dict.fromkeys([*rec_by, *rep_by]):
                spec = by_id.get(key[0]) if not key[1] else None
                mname = spec.name if spec is not None else f"0x{key[0]:X}"
                a_list, b_list = rec_by.get(key, []), rep_by.get(key, [])
                for i in range(max(len(a_list), len(b_list))):
                    compared += 1
                    if i >= len(b_list):
                        missing += 1
                        per_message[mname] += 1
                        note(k, mname, None, a_list[i].hex().upper(), None)
                        continue
                    if i >= len(a_list):
                        extra += 1
                        per_message[mname] += 1
                        note(k, mname, None, None, b_list[i].hex().upper())
                        continue
                    a, b = a_list[i], b_list[i]
                    ok = self._pair(k, spec, mname, a, b, with_tol, max_diff, excluded,
                                    names, note)
                    if ok:
                        equal += 1
                    else:
                        per_message[mname] += 1
        mismatches = compared - equal
        summary: dict[str, Any] = {
            "replay_ok": mismatches == 0,
            "replay_frames_compared": compared,
            "replay_frames_equal": equal,
            "replay_mismatches": mismatches,
            "replay_missing": missing,
            "replay_extra": extra,
            "replay_ticks": len(ticks),
            "replay_input_frames": info["input_frames"],
            "replay_recorded_ecu_frames": info["ecu_frames"],
            "replay_replayed_ecu_frames": sum(len(t.replayed) for t in ticks),
            "replay_unknown_id_frames": sum(info["unknown"].values()),
        }
        for key, v in sorted(max_diff.items()):
            summary[f"replay_max_diff_{key}"] = v
        return {"summary": summary, "first_mismatches": first,
                "mismatches_by_message": dict(sorted(per_message.items())),
                "max_abs_diff": dict(sorted(max_diff.items())),
                "excluded_fields": sorted(excluded)}

    def _pair(self, k: int, spec: Any, mname: str, a: bytes, b: bytes, with_tol: bool,
              max_diff: dict[str, float], excluded: set[str],
              names: dict[tuple[str, str], str], note: Any) -> bool:
        same_bytes = a == b
        if spec is None:
            if not same_bytes:
                note(k, mname, None, a.hex().upper(), b.hex().upper())
            return same_bytes
        try:
            va = spec.message.decode(a, decode_choices=False)
            vb = spec.message.decode(b, decode_choices=False)
        except Exception:  # noqa: BLE001 - cantools raises several types for a bad payload
            if not same_bytes:
                note(k, mname, None, a.hex().upper(), b.hex().upper())
            return same_bytes
        prot = _protection_fields(spec)
        ok = True
        for s, x in va.items():
            y = vb.get(s)
            if not isinstance(x, int | float) or not isinstance(y, int | float):
                continue
            d = abs(float(x) - float(y))
            key = names.get((spec.name, s))
            if key is None:
                key = names[(spec.name, s)] = self._diff_key(spec.name, s)
            if s not in prot:
                max_diff[key] = max(max_diff.get(key, 0.0), d)
            if with_tol:
                tol = self.tol.get((spec.name, s))
                if s in prot and tol is None:
                    excluded.add(f"{spec.name}.{s}")
                    continue
                if d > (tol or 0.0) + EPS:
                    ok = False
                    note(k, mname, s, x, y)
            elif not same_bytes and d > 0:
                note(k, mname, s, x, y)
        if not with_tol:
            if not same_bytes and all(va.get(s) == vb.get(s) for s in va):
                note(k, mname, None, a.hex().upper(), b.hex().upper())  # e.g. padding bits
            return same_bytes
        return ok

    def _diff_key(self, message: str, signal: str) -> str:
        """A signal's key in the summary: its name, MESSAGE_SIGNAL if two of the ECU's
        messages have a signal of that name."""
        n = sum(1 for m in _ecu_messages(self.spec, self.node)
                if any(s.name == signal for s in m.message.signals))
        return signal if n <= 1 else f"{message}_{signal}"

    # ------------------------------------------------------------------ all of it
    def run(self, out: Path | None) -> dict:
        ticks, info = self.cut()
        ecu = self.feed(ticks, info)
        result = self.compare(ticks, info)
        rep = ecu.report()
        unknown = info["unknown"]
        result = {
            "log": str(self.log), "target": self.target.name, "node": self.node,
            "dbc": [str(p) for p in self.bus.paths], "cut": info["cut"],
            "first_tick": info["first_tick"], "frames": info["frames"],
            "comparison": "signals within tolerance" if self.tol else "exact (bytes)",
            "signal_tol": {f"{a}.{b}": v for (a, b), v in sorted(self.tol.items())},
            "sets": self.inp.sets, "cal_file": self.inp.cal_file,
            **result,
            "unknown_ids": {f"0x{i:X}": n for i, n in sorted(unknown.items())},
            "ecu": {"final_state": rep["final_state"], "ticks": rep["ticks"],
                    "sync_rejected": rep["sync_rejected"], "dtcs": rep["dtcs"],
                    "frames_rejected_crc": rep["rejected_crc"],
                    "frames_rejected_counter": rep["rejected_counter"]},
        }
        result["summary"]["replay_final_state"] = rep["final_state"]
        result["summary"]["replay_sync_rejected"] = rep["sync_rejected"]
        if out is not None:
            write_outputs(out, result, ticks, info)
        return result


def write_outputs(out: Path, result: dict, ticks: list[Tick], info: dict) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "replay.json").write_text(json.dumps(result, indent=2) + "\n")
        iface = next((f.iface for t in ticks for f in (*t.recorded, *t.inputs)), "can0")
        t_last = 0.0
        with (out / "replayed.log").open("w", encoding="ascii") as f:
            for tick in ticks:
                stamps = [r.t for r in tick.recorded]
                base = max([*(x.t for x in tick.inputs), t_last])
                for i, m in enumerate(tick.replayed):
                    t = stamps[i] if i < len(stamps) else base + (i + 1) * 1e-6
                    t_last = t = max(t, t_last)
                    f.write(_line(t, iface, m) + "\n")
    except OSError as exc:
        raise RunError(f"cannot write {out}: {exc.strerror or exc}") from None


def replay(log: str | Path, inp: ReplayInput, out: str | Path | None = None) -> dict:
    """Replay ``log`` into a lone ECU of ``inp.target``; the report (RunError: bad input)."""
    return Replay(Path(log), inp).run(Path(out) if out is not None else None)


# ---------------------------------------------------------------------------------- CLI
def cmd_replay(args: argparse.Namespace) -> int:
    from hil.calfile import cal_option
    from hil.run.config import parse_sets
    from hil.targets import TargetError, get_target

    try:
        target = get_target(args.target)
    except TargetError as exc:
        raise RunError(str(exc)) from None
    cal = cal_option(args.cal, target)
    inp = ReplayInput(target=target.name, sets=parse_sets(args.sets), cal=cal,
                      cal_file=args.cal, signal_tol=parse_tol_items(args.signal_tol),
                      dbc=list(args.dbc), key_file=args.key_file)
    if not str(args.out).strip():
        raise RunError("bad --out '': an output directory expected")
    r = replay(args.log, inp, args.out)
    print_report(r, Path(args.out), sys.stdout)
    return 0 if r["summary"]["replay_ok"] else 1


def print_report(r: dict, out: Path, stream: Any) -> None:
    s = r["summary"]
    print(f"replay of {r['log']} into a lone {r['node']} ({r['target']}): {s['replay_ticks']} "
          f"ticks (cut by {'BENCH_SYNC' if r['cut'] == 'sync' else 'timestamps'}), "
          f"{s['replay_input_frames']} input frames fed, {r['comparison']}", file=stream)
    print(f"frames compared {s['replay_frames_compared']}, equal {s['replay_frames_equal']}, "
          f"mismatches {s['replay_mismatches']} ({s['replay_missing']} recorded but not "
          f"replayed, {s['replay_extra']} replayed but not recorded)", file=stream)
    if r["excluded_fields"]:
        print(f"left out of the comparison (E2E/SecOC fields: a signal within tolerance "
              f"changes them): {', '.join(r['excluded_fields'])}", file=stream)
    if s["replay_unknown_id_frames"]:
        print(f"{s['replay_unknown_id_frames']} frames on ids no DBC describes (fed to the ECU, "
              f"not compared): {', '.join(r['unknown_ids'])}", file=stream)
    for m in r["first_mismatches"][:10]:
        sig = f".{m['signal']}" if m["signal"] else ""
        print(f"  tick {m['tick']}: {m['message']}{sig} recorded {m['recorded']} replayed "
              f"{m['replayed']}", file=stream)
    diffs = {k: v for k, v in r["max_abs_diff"].items() if v}
    if diffs:
        print("max abs difference: " + ", ".join(f"{k} {v:.6g}" for k, v in diffs.items()),
              file=stream)
    print(f"{'all frames within' if s['replay_ok'] else 'MISMATCH'}; results in {out}/ "
          "(replay.json, replayed.log)", file=stream)
