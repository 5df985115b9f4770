"""``hil log``: tools for candump ``-L`` logs (a run's ``frames.log``, ``candump -L``,
``python -m can.logger``), read with the bus's DBC files.

* ``hil log split LOG --node NAME``: the frames whose DBC message is sent by NAME (its ``BO_``
  transmitter), as a candump ``-L`` log that ``canplayer`` and ``python -m can.player`` replay;
* ``hil log plot LOG --signals A,B``: signals decoded with cantools, one axis each, vs time.

The DBCs: ``--dbc FILE`` (repeatable), else the log's neighbouring ``bus.dbc`` (a run's own
bus), else the project's ``dbc/*.dbc``. A line that is not a candump ``-L`` frame stops the
tool with one ``error:`` line naming its line number (exit status 2); frames on ids that no DBC
describes are skipped, counted and listed once.
"""

from __future__ import annotations

import argparse
import difflib
import os
import re
import sys
import tempfile
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from matplotlib.figure import Figure

from canlayer.dbc import DbcError, dbc_dir, load_database
from hil.errors import RunError

CAN_ERR_FLAG = 0x20000000
EFF_MASK = 0x1FFFFFFF
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
MAX_SIGNALS = 8
MAX_LISTED = 20  # unknown ids listed in the summary line (the rest are counted)

# "(1234.567890) can0 123#DEADBEEF" with python-can's optional direction flag (" T"/" R")
_LINE = re.compile(r"\((\d+(?:\.\d*)?)\)\s+(\S+)\s+(\S+)(?:\s+[TR])?")
_ID = re.compile(r"[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8}")
_HEX = re.compile(r"(?:[0-9A-Fa-f]{2})*")
LINE_FORMAT = "'(SECONDS) IFACE ID#DATA' (candump -L)"


class LogError(RunError):
    """A log line that is not a candump -L frame (one line, exit status 2)."""


@dataclass(frozen=True)
class Frame:
    """One frame of a candump -L log; ``text`` is its line as written (no newline)."""

    lineno: int
    t: float
    iface: str
    can_id: int
    extended: bool
    remote: bool
    error: bool
    fd: bool
    data: bytes
    text: str


def parse_line(line: str, lineno: int, where: str = "log") -> Frame:
    """One candump -L line: classic ``ID#DATA``, remote ``ID#R[LEN]``, CAN FD
    ``ID##<flags>DATA``; ``ID`` 3 hex digits (11-bit) or 8 (29-bit, or an error frame with
    CAN_ERR_FLAG). LogError, naming ``where`` and the line, for anything else."""
    text = line.rstrip("\r\n")
    m = _LINE.fullmatch(text.strip())

    def bad(why: str) -> LogError:
        shown = text if len(text) <= 60 else text[:57] + "..."
        return LogError(f"{where}:{lineno}: {why}: {shown!r}")

    if m is None:
        raise bad(f"not a candump -L line, expected {LINE_FORMAT}")
    stamp, iface, frame = m.groups()
    ident, sep, body = frame.partition("#")
    if not sep or _ID.fullmatch(ident) is None:
        raise bad("bad frame, expected ID#DATA with a 3- or 8-digit hex ID")
    can_id = int(ident, 16)
    extended = len(ident) == 8
    error = extended and bool(can_id & CAN_ERR_FLAG)
    if extended and not error and can_id > EFF_MASK:
        raise bad(f"id {ident} has flag bits other than CAN_ERR_FLAG")
    if not extended and can_id > 0x7FF:
        raise bad(f"11-bit id {ident} above 7FF")
    fd = body.startswith("#")
    remote = False
    if fd:
        if len(body) < 2 or body[1] not in "0123456789ABCDEFabcdef":
            raise bad("CAN FD frame without its flags digit (ID##<flags>DATA)")
        hexdata = body[2:]
        if _HEX.fullmatch(hexdata) is None or len(hexdata) // 2 not in FD_LENGTHS:
            raise bad("bad CAN FD data (0-8, 12, 16, 20, 24, 32, 48 or 64 hex bytes)")
    elif body[:1] in ("R", "r"):
        if not re.fullmatch(r"[0-8]?", body[1:]):
            raise bad("bad remote frame, expected ID#R or ID#R<0-8>")
        remote, hexdata = True, ""
    else:
        hexdata = body
        if _HEX.fullmatch(hexdata) is None or len(hexdata) > 16:
            raise bad("bad data, expected 0 to 8 bytes in hex pairs")
    return Frame(lineno, float(stamp), iface, can_id & EFF_MASK if not error else can_id,
                 extended, remote, error, fd, bytes.fromhex(hexdata), text.strip())


def read_frames(path: Path) -> Iterator[Frame]:
    """Every frame of the log at ``path``, in order (blank lines skipped). RunError if the
    file cannot be read, LogError at the first malformed line."""
    try:
        if not path.is_file():
            raise RunError(f"log {path}: " + ("not a regular file" if path.exists()
                                              else "no such file"))
        f = path.open("rb")
    except OSError as exc:
        raise RunError(f"cannot read log {path}: {exc.strerror or exc}") from None
    with f:
        for lineno, raw in enumerate(f, 1):
            try:
                line = raw.decode("ascii")
            except UnicodeDecodeError:
                raise LogError(f"{path}:{lineno}: not a candump -L line (bytes that are not "
                               "ASCII)") from None
            if line.strip():
                yield parse_line(line, lineno, str(path))


# ----------------------------------------------------------------------------------- DBCs
@dataclass
class LogBus:
    """The messages of the DBCs a log is read with: by ``(id, extended)``, with the nodes."""

    paths: list[Path]
    by_key: dict  # (frame_id, is_extended) -> cantools Message
    nodes: list[str]

    @property
    def shown(self) -> str:
        return ", ".join(str(p) for p in self.paths)


def default_dbcs(log: Path) -> list[Path]:
    """The log's neighbouring ``bus.dbc`` (a run's folder), else the project's DBC files."""
    beside = log.parent / "bus.dbc"
    if beside.is_file():
        return [beside]
    found = sorted(dbc_dir().glob("*.dbc"))
    if not found:
        raise RunError(f"no DBC: {log.parent}/bus.dbc does not exist and {dbc_dir()} has no "
                       "*.dbc (give --dbc FILE)")
    return found


def load_bus(paths: Sequence[Path]) -> LogBus:
    """Parse the DBCs (one DbcError line for a bad one); a message id in two of them is
    refused by name."""
    by_key: dict = {}
    nodes: list[str] = []
    for p in paths:
        db = load_database(p)
        for n in db.nodes:
            if n.name not in nodes:
                nodes.append(n.name)
        for m in db.messages:
            key = (m.frame_id, bool(m.is_extended_frame))
            if key in by_key:
                other, where = by_key[key]
                raise DbcError(f"message id 0x{m.frame_id:X} twice: {other.name} ({where}) and "
                               f"{m.name} ({p})")
            by_key[key] = (m, p)
            for s in m.senders:
                if s not in nodes:
                    nodes.append(s)
    return LogBus(list(paths), {k: m for k, (m, _) in by_key.items()}, nodes)


def _bus_for(args: argparse.Namespace) -> LogBus:
    paths = [Path(p) for p in args.dbc] if args.dbc else default_dbcs(Path(args.log))
    return load_bus(paths)


def _ids_shown(ids: Counter) -> str:
    shown = [f"0x{i:X}" for i in sorted(ids)[:MAX_LISTED]]
    more = len(ids) - MAX_LISTED
    return ", ".join(shown) + (f" and {more} more" if more > 0 else "")


def _close(word: str, choices: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, choices, n=5, cutoff=0.5)
    return f" (did you mean {', '.join(close)}?)" if close else ""


# ---------------------------------------------------------------------------------- split
@dataclass
class SplitResult:
    frames: int = 0
    kept: int = 0
    other_senders: int = 0
    remote: int = 0
    errors: int = 0
    unknown: Counter | None = None


def split_log(log: Path, node: str, bus: LogBus, out: IO[str]) -> SplitResult:
    """Write to ``out`` the lines of ``log`` whose frame's DBC message ``node`` sends (its
    ``BO_`` transmitter). Remote frames (a request by whoever wants the data) and error frames
    are never a sender's own; frames on ids no DBC describes are counted in ``unknown``."""
    if node not in bus.nodes:
        raise RunError(f"unknown node {node!r} in {bus.shown}{_close(node, bus.nodes)}; "
                       f"its nodes: {', '.join(bus.nodes)}")
    r = SplitResult(unknown=Counter())
    keys = {k for k, m in bus.by_key.items() if node in m.senders}
    for f in read_frames(log):
        r.frames += 1
        if f.error:
            r.errors += 1
            continue
        key = (f.can_id, f.extended)
        if key not in bus.by_key:
            r.unknown[f.can_id] += 1
        elif f.remote:
            r.remote += 1
        elif key in keys:
            out.write(f.text + "\n")
            r.kept += 1
        else:
            r.other_senders += 1
    return r


def cmd_split(args: argparse.Namespace) -> int:
    log = Path(args.log)
    bus = _bus_for(args)
    out_path = Path(args.out) if args.out else None
    if out_path is not None:
        if out_path.exists() and log.exists() and out_path.resolve() == log.resolve():
            raise RunError(f"--out {out_path} is the log being read")
        if out_path.is_dir():
            raise RunError(f"--out {out_path} is a directory: a file name expected")
        parent = out_path.parent
        if not parent.is_dir():
            raise RunError(f"--out {out_path}: no directory {parent}")
    # the lines go to a temporary file first: a malformed line found late leaves no half log
    tmp_dir = out_path.parent if out_path is not None else None
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=".split-", suffix=".log", dir=tmp_dir)
    except OSError as exc:
        raise RunError(f"cannot write --out {out_path}: {exc.strerror or exc}") from None
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "w", encoding="ascii") as f:
            r = split_log(log, args.node, bus, f)
        if out_path is not None:
            os.replace(tmp, out_path)
        else:
            with tmp.open() as f:
                for chunk in iter(lambda: f.read(1 << 16), ""):
                    sys.stdout.write(chunk)
            sys.stdout.flush()
    finally:
        tmp.unlink(missing_ok=True)
    assert r.unknown is not None
    parts = [f"kept {r.kept} of {r.frames} frames: those {args.node} sends ({bus.shown})",
             f"{r.other_senders} of other senders left out"]
    if r.remote:
        parts.append(f"{r.remote} remote frames left out")
    if r.errors:
        parts.append(f"{r.errors} error frames left out")
    if r.unknown:
        parts.append(f"{sum(r.unknown.values())} frames on {len(r.unknown)} ids no DBC "
                     f"describes left out: {_ids_shown(r.unknown)}")
    where = f"; wrote {out_path}" if out_path is not None else ""
    print("; ".join(parts) + where, file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------------- plot
@dataclass
class Wanted:
    message: object  # cantools Message
    signal: object  # cantools Signal

    @property
    def name(self) -> str:
        return f"{self.message.name}.{self.signal.name}"  # type: ignore[attr-defined]


def find_signal(name: str, pairs: Sequence[tuple[str, str]], where: str,
                prefix: str = "") -> tuple[str, str]:
    """``SIGNAL`` or ``MESSAGE.SIGNAL`` -> its ``(message, signal)`` among ``pairs``, the one
    rule of every tool that takes signal names (RunError, starting with ``prefix``: an
    ambiguous bare name, with the choices; an unknown one, with the close matches)."""
    if name in {f"{m}.{s}" for m, s in pairs}:
        m, _, s = name.partition(".")
        return m, s
    found = [(m, s) for m, s in pairs if s == name]
    if len(found) > 1:
        raise RunError(f"{prefix}signal {name!r} is in several of {where}: say which "
                       f"({', '.join(f'{m}.{s}' for m, s in found)})")
    if not found:
        choices = [s for _, s in pairs] + [f"{m}.{s}" for m, s in pairs]
        hint = _close(name, choices) or " (cantools dump DBC lists them)"
        raise RunError(f"{prefix}unknown signal {name!r} in {where}{hint}")
    return found[0]


def resolve_signals(names: Sequence[str], bus: LogBus) -> list[Wanted]:
    """``SIGNAL`` or ``MESSAGE.SIGNAL`` -> the DBC's message and signal (:func:`find_signal`)."""
    wanted = {(m.name, s.name): Wanted(m, s) for m in bus.by_key.values() for s in m.signals}
    pairs = list(wanted)
    return [wanted[find_signal(name, pairs, f"the messages of {bus.shown}")] for name in names]


@dataclass
class Series:
    wanted: Wanted
    t: list[float]
    v: list[float]


def decode_signals(log: Path, wanted: Sequence[Wanted], bus: LogBus
                   ) -> tuple[list[Series], dict]:
    """Each wanted signal's ``(t, value)`` over the log (t from the log's first frame), and
    the counts of what was skipped: ``unknown`` (Counter of ids), ``undecodable``, ``frames``."""
    series = [Series(w, [], []) for w in wanted]
    by_key: dict = {}
    for s in series:
        m = s.wanted.message
        by_key.setdefault((m.frame_id, bool(m.is_extended_frame)), []).append(s)  # type: ignore[attr-defined]
    unknown: Counter = Counter()
    undecodable = frames = 0
    t0 = None
    for f in read_frames(log):
        frames += 1
        if t0 is None:
            t0 = f.t
        if f.error or f.remote:
            continue
        key = (f.can_id, f.extended)
        if key not in bus.by_key:
            unknown[f.can_id] += 1
            continue
        targets = by_key.get(key)
        if not targets:
            continue
        try:
            values = targets[0].wanted.message.decode(f.data, decode_choices=False)  # type: ignore[attr-defined]
        except Exception:  # noqa: BLE001 - cantools raises several types for a bad payload
            undecodable += 1
            continue
        for s in targets:
            v = values.get(s.wanted.signal.name)  # type: ignore[attr-defined]
            if isinstance(v, int | float):
                s.t.append(f.t - t0)
                s.v.append(float(v))
    return series, {"unknown": unknown, "undecodable": undecodable, "frames": frames}


def plot_signals(series: Sequence[Series], out: Path, title: str) -> Figure:
    """One axis per signal, shared time axis; a value table's labels on the y ticks."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from hil.plotting import bin_rows_for, draw_line, envelope_indices

    n = len(series)
    fig = Figure(figsize=(12.0, 1.2 + 2.4 * n), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    colours = ("C0", "C1", "C2", "C3", "C4", "C5", "C6", "C7")
    for i, (ax, s) in enumerate(zip(axes, series, strict=True)):
        sig = s.wanted.signal
        unit = sig.unit or ""  # type: ignore[attr-defined]
        ax.set_title(s.wanted.name, loc="left", fontsize=10)
        ax.set_ylabel(f"{sig.name}\n[{unit}]" if unit else sig.name)  # type: ignore[attr-defined]
        ax.grid(True, alpha=0.3)
        if not s.t:
            ax.text(0.5, 0.5, f"no {s.wanted.message.name} frames in the log",  # type: ignore[attr-defined]
                    transform=ax.transAxes, ha="center", va="center", color="0.4")
            continue
        t, v = np.asarray(s.t), np.asarray(s.v)
        rows = bin_rows_for(len(t))
        if rows == 1:
            ax.plot(t, v, drawstyle="steps-post", color=colours[i % 8], lw=1.0)
        else:
            idx = envelope_indices(v, rows)
            draw_line(ax, t[idx], v[idx], rows, sig.name, color=colours[i % 8], lw=0.8)  # type: ignore[attr-defined]
        choices = sig.choices or {}  # type: ignore[attr-defined]
        if choices and len(choices) <= 12:
            ticks = sorted(int(k) for k in choices)
            ax.set_yticks(ticks, [f"{choices[k]} ({k})" for k in ticks])
        lo, hi = float(v.min()), float(v.max())
        ax.set_title(f"{len(t)} samples, {lo:.6g} .. {hi:.6g} {unit}".rstrip(), loc="right",
                     fontsize=8, color="0.3")
    axes[-1].set_xlabel("time [s] from the log's first frame")
    fig.suptitle(title, fontsize=11)
    fig.savefig(out, dpi=90)
    return fig


def cmd_plot(args: argparse.Namespace) -> int:
    log = Path(args.log)
    names = [s.strip() for s in args.signals.split(",")]
    if not all(names):
        raise RunError(f"bad --signals {args.signals!r}: names separated by commas expected "
                       "(SIGNAL or MESSAGE.SIGNAL)")
    if len(names) > MAX_SIGNALS:
        raise RunError(f"--signals: {len(names)} signals, at most {MAX_SIGNALS} on one plot")
    bus = _bus_for(args)
    wanted = resolve_signals(names, bus)
    out = Path(args.out) if args.out else log.with_name(f"{log.stem}-signals.png")
    if out.suffix.lower() != ".png":
        raise RunError(f"--out {out}: a .png file expected")
    if out.is_dir() or not out.parent.is_dir():
        raise RunError(f"--out {out}: " + ("is a directory" if out.is_dir()
                                           else f"no directory {out.parent}"))
    series, counts = decode_signals(log, wanted, bus)
    title = f"{log} ({counts['frames']} frames; {', '.join(str(p.name) for p in bus.paths)})"
    try:
        plot_signals(series, out, title)
    except OSError as exc:
        raise RunError(f"cannot write {out}: {exc.strerror or exc}") from None
    parts = [f"wrote {out}: " + ", ".join(f"{s.wanted.name} {len(s.t)} samples" for s in series)]
    unknown = counts["unknown"]
    if unknown:
        parts.append(f"{sum(unknown.values())} frames on {len(unknown)} ids no DBC describes "
                     f"skipped: {_ids_shown(unknown)}")
    if counts["undecodable"]:
        parts.append(f"{counts['undecodable']} frames that do not decode (wrong length) skipped")
    print("; ".join(parts), file=sys.stderr)
    for s in series:
        if not s.t:
            print(f"note: no {s.wanted.message.name} frame in the log: {s.wanted.name} "  # type: ignore[attr-defined]
                  "is empty", file=sys.stderr)
    return 0


def cmd_log(args: argparse.Namespace) -> int:
    return cmd_split(args) if args.log_cmd == "split" else cmd_plot(args)
