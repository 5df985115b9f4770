"""CAN bus load: frame lengths in bits, load planned by the DBC, load measured from a capture.

Frame length of a classic CAN data frame with ``n`` data bytes, inter-frame space included
(REFERENCE §7; Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability
analysis: refuted, revisited and revised", Real-Time Systems 35, 2007, eq. 1 — who count the
3-bit intermission as part of the frame as here):

11-bit identifier (base format)::

    SOF 1 + ID 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 8n + CRC 15
      = 34 + 8n bits exposed to bit stuffing
    + CRC delimiter 1 + ACK slot 1 + ACK delimiter 1 + EOF 7 + intermission 3 = 13 fixed bits
    nominal (no stuffing):  47 + 8n                      (n = 8: 111 bits)
    worst case stuffing:    + floor((34 + 8n - 1) / 4)   -> 55 + 10n  (n = 8: 135 bits)

29-bit identifier (extended format): the 11-bit base id is followed by SRR 1, IDE 1, 18 more id
bits, then RTR 1, r1 1, r0 1::

    SOF 1 + ID 11 + SRR 1 + IDE 1 + ID 18 + RTR 1 + r1 1 + r0 1 + DLC 4 + data 8n + CRC 15
      = 54 + 8n stuffed bits, + 13 fixed bits
    nominal:     67 + 8n                               (n = 8: 131 bits)
    worst case:  + floor((54 + 8n - 1) / 4)  -> 80 + 10n  (n = 8: 160 bits)

The worst-case stuff count ``floor((g - 1) / 4)`` is that of Davis et al.: after the first five
equal bits every further four bits can force a stuff bit. Real traffic stuffs less; the worst
case is what a schedulability budget must assume, the nominal figure is the lower bound.

``bus_load_from_frames`` mirrors can-utils ``canbusload``: bits per fixed window (1 s by default)
divided by the bitrate, reported per window, as mean and as max.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Sequence
from itertools import pairwise
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from canlayer.dbc import BusSpec

CAN_BITRATE_DEFAULT = 1_000_000
BENCH_NODE = "BENCH"  # its frames (the lockstep sync) exist only in lockstep mode

_STUFFED_BASE = 34  # SOF .. CRC without data, 11-bit id
_STUFFED_EXT = 54  # SOF .. CRC without data, 29-bit id
_FIXED_TAIL = 13  # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission
_MAX_CLASSIC_DLC = 8


@functools.cache  # pure, and called for every frame of a run's log
def frame_bits(dlc: int, worst_case: bool, extended: bool = False) -> int:
    """Bits one classic CAN data frame of ``dlc`` bytes occupies, inter-frame space included.

    11-bit id: ``47 + 8*dlc`` nominal, ``55 + 10*dlc`` with worst-case stuffing; 29-bit id:
    ``67 + 8*dlc`` / ``80 + 10*dlc`` (derivation in the module docstring).
    """
    if dlc < 0 or dlc > _MAX_CLASSIC_DLC:
        raise ValueError(f"classic CAN dlc must be 0..8, got {dlc}")
    stuffed = (_STUFFED_EXT if extended else _STUFFED_BASE) + 8 * dlc
    bits = stuffed + _FIXED_TAIL
    if worst_case:
        bits += (stuffed - 1) // 4
    return bits


# CAN FD (ISO 11898-1:2015), base format, bit-rate switch on. Arbitration phase at the nominal
# rate: SOF 1 + ID 11 + RRS 1 + IDE 1 + FDF 1 + res 1 + BRS 1 = 17 bits (29-bit id: + SRR 1 +
# 18 id bits = 36). Data phase, from the BRS sample point to the CRC delimiter: ESI 1 + DLC 4 +
# data 8n, then the stuff count 4 (3 bits + parity) and CRC 17 (n <= 16) or 21 (n > 16) with
# their fixed stuff bits, one before the stuff count and one after every 4 bits:
# ceil((4 + crc) / 4). Back at the nominal rate: CRC delimiter 1 + ACK 1 + ACK delimiter 1 +
# EOF 7 + intermission 3 = 13. Dynamic stuffing covers SOF .. data; its worst case
# floor((g - 1) / 4) of those g bits is split by phase: floor((arb - 1) / 4) at the nominal
# rate, the rest at the data rate.
_FD_ARB_BASE = 17
_FD_ARB_EXT = 36
_FD_HEAD_DATA = 5  # ESI + DLC
_FD_TAIL_NOMINAL = 13
FD_DATA_BITRATE_DEFAULT = 5_000_000  # 1 / 5 Mbit/s: a common automotive CAN FD setting


@functools.cache
def fd_frame_bits(dlc: int, worst_case: bool, data_ratio: float, extended: bool = False
                  ) -> float:
    """Time one CAN FD data frame (bit-rate switch on) of ``dlc`` <= 64 bytes occupies, in bits
    of the nominal rate: the arbitration and tail bits, plus the data phase's bits divided by
    ``data_ratio`` (data bit rate / nominal bit rate; derivation beside the constants)."""
    if dlc < 0 or dlc > 64:
        raise ValueError(f"CAN FD dlc must be 0..64 bytes, got {dlc}")
    if data_ratio < 1.0:
        raise ValueError(f"the data phase is at least as fast as arbitration, got {data_ratio}")
    arb = _FD_ARB_EXT if extended else _FD_ARB_BASE
    crc = 17 if dlc <= 16 else 21
    data = _FD_HEAD_DATA + 8 * dlc + 4 + crc + -(-(4 + crc) // 4)
    nominal = arb + _FD_TAIL_NOMINAL
    if worst_case:
        stuff_arb = (arb - 1) // 4
        stuff_all = (arb + _FD_HEAD_DATA + 8 * dlc - 1) // 4
        nominal += stuff_arb
        data += stuff_all - stuff_arb
    return nominal + data / data_ratio


def frame_cost_bits(dlc: int, worst_case: bool, extended: bool = False,
                    fd_data_ratio: float | None = None) -> float:
    """Nominal-rate bits of a classic frame (``fd_data_ratio`` None) or a CAN FD one."""
    if fd_data_ratio is None:
        return frame_bits(dlc, worst_case, extended)
    return fd_frame_bits(dlc, worst_case, fd_data_ratio, extended)


def bus_load_from_dbc(
    spec: BusSpec,
    bitrate: int = CAN_BITRATE_DEFAULT,
    lockstep: bool = True,
    worst_case: bool = True,
    fd_data_bitrate: int | None = None,
) -> dict[str, Any]:
    """Planned load of every cyclic message of the bus ``spec`` (``GenMsgCycleTime`` > 0).

    The bench's frames (``BENCH_SYNC``) only exist in lockstep mode, so they are counted only
    when ``lockstep``.
    Messages without a cycle time are event-driven and left out (listed in ``not_cyclic``).
    ``fd_data_bitrate``: every frame is CAN FD with bit-rate switch, its data phase at that
    rate (None: classic CAN).
    Returns ``{"rows": [...], "total_pct", "bits_per_s", "bitrate", "worst_case", "lockstep",
    "not_cyclic", "fd_data_bitrate"}``; each row has ``name, id, dlc, cycle_ms, bits,
    frames_per_s, load_pct``.
    """
    ratio = None if fd_data_bitrate is None else fd_data_bitrate / bitrate
    rows: list[dict[str, Any]] = []
    not_cyclic: list[str] = []
    for m in spec:
        if BENCH_NODE in m.senders and not lockstep:
            continue
        if not m.cycle_ms:
            not_cyclic.append(m.name)
            continue
        bits = frame_cost_bits(m.length, worst_case, False, ratio)  # 11-bit ids only
        frames_per_s = 1000.0 / m.cycle_ms
        rows.append(
            {
                "name": m.name,
                "id": m.frame_id,
                "dlc": m.length,
                "cycle_ms": m.cycle_ms,
                "bits": bits,
                "frames_per_s": frames_per_s,
                "load_pct": 100.0 * bits * frames_per_s / bitrate,
            }
        )
    bits_per_s = sum(r["bits"] * r["frames_per_s"] for r in rows)
    return {
        "rows": rows,
        "total_pct": 100.0 * bits_per_s / bitrate,
        "bits_per_s": bits_per_s,
        "bitrate": bitrate,
        "worst_case": worst_case,
        "lockstep": lockstep,
        "not_cyclic": not_cyclic,
        "fd_data_bitrate": fd_data_bitrate,
    }


def _as_flags(extended: bool | Sequence[bool], n: int) -> Sequence[bool]:
    if isinstance(extended, bool):
        return [extended] * n
    if len(extended) != n:
        raise ValueError("extended flags and timestamps differ in length")
    return extended


def bus_load_from_frames(
    timestamps_s: Sequence[float],
    dlcs: Sequence[int],
    bitrate: int = CAN_BITRATE_DEFAULT,
    window_s: float = 1.0,
    worst_case: bool = True,
    extended: bool | Sequence[bool] = False,
    t_end_s: float | None = None,
) -> dict[str, Any]:
    """Measured load of a capture, per ``window_s`` window (can-utils ``canbusload`` style).

    Windows start at the first timestamp; a frame counts in the window its timestamp falls in.
    The capture is taken to end at ``t_end_s``, by default the last timestamp plus the largest gap
    between consecutive frames (for periodic traffic: when the next frame was due at the latest),
    so that 1000 frames at 1 kHz fill exactly one 1 s window. Only complete windows are reported,
    so a trailing partial window does not dilute the mean; a capture shorter than one window gives
    one window normalised by its actual length. Returns ``{"windows_pct": [...], "mean_pct",
    "max_pct", "n_windows", "n_frames", "bits_total", "window_s", "bitrate"}``.
    """
    n = len(timestamps_s)
    if n != len(dlcs):
        raise ValueError("timestamps and dlcs differ in length")
    if window_s <= 0:
        raise ValueError("window_s must be positive")
    if n == 0:
        return _window_result([], 0, 0, window_s, bitrate)
    flags = _as_flags(extended, n)
    t0 = min(timestamps_s)
    if t_end_s is None:
        t_end_s = _default_end(timestamps_s)
    span = t_end_s - t0
    tol = 1e-6 * window_s  # float timestamps: k * 0.001 summed up does not hit 1.0 exactly
    n_windows = int((span + tol) // window_s)
    bits_per_window = [0] * max(n_windows, 1)
    bits_total = 0
    for t, dlc, ext in zip(timestamps_s, dlcs, flags, strict=True):
        k = int((t - t0 + tol) // window_s)
        if n_windows and k >= n_windows:
            continue  # beyond the last complete window
        b = frame_bits(dlc, worst_case, ext)
        bits_per_window[0 if not n_windows else k] += b
        bits_total += b
    if n_windows:
        pcts = [100.0 * b / (bitrate * window_s) for b in bits_per_window]
    else:
        duration = span if span > 0 else window_s
        pcts = [100.0 * bits_per_window[0] / (bitrate * duration)]
    return _window_result(pcts, n, bits_total, window_s, bitrate)


class BusLoadMeter:
    """:func:`bus_load_from_frames` fed one frame at a time, in constant memory per window
    (a frame log of any length keeps only bit counts per window, not its timestamps).

    Frames must come in time order (a lockstep log's modelled timeline, a realtime log's
    clock); ``result()`` equals ``bus_load_from_frames`` of the same frames.
    """

    def __init__(self, bitrate: int = CAN_BITRATE_DEFAULT, window_s: float = 1.0,
                 worst_case: bool = True) -> None:
        self.bitrate = bitrate
        self.window_s = window_s
        self.worst_case = worst_case
        self.tol = 1e-6 * window_s
        self.t0: float | None = None
        self.last = 0.0
        self.max_gap = 0.0
        self.n = 0
        self.bits: dict[int, int] = {}

    def add(self, t: float, dlc: int, extended: bool = False) -> None:
        self.add_bits(t, frame_bits(dlc, self.worst_case, extended))

    def add_bits(self, t: float, bits: int) -> None:
        """:meth:`add` of a frame whose ``frame_bits`` the caller has (a frame log caches them
        per length)."""
        t0 = self.t0
        last = self.last
        if t0 is None:
            self.t0 = t0 = t
        elif t - last > self.max_gap:
            self.max_gap = t - last
        if t > last:  # max(last, t), the first on a tie, as max() gives it
            self.last = t
        k = int((t - t0 + self.tol) // self.window_s)
        b = self.bits
        b[k] = b.get(k, 0) + bits
        self.n += 1

    def result(self) -> dict[str, Any]:
        if self.t0 is None:
            return _window_result([], 0, 0, self.window_s, self.bitrate)
        span = self.last + self.max_gap - self.t0
        n_windows = int((span + self.tol) // self.window_s)
        if n_windows:
            per = [self.bits.get(k, 0) for k in range(n_windows)]
            pcts = [100.0 * b / (self.bitrate * self.window_s) for b in per]
            total = sum(per)
        else:
            total = sum(self.bits.values())
            duration = span if span > 0 else self.window_s
            pcts = [100.0 * total / (self.bitrate * duration)]
        return _window_result(pcts, self.n, total, self.window_s, self.bitrate)


def _default_end(timestamps_s: Sequence[float]) -> float:
    """Last timestamp plus the largest inter-frame gap (see :func:`bus_load_from_frames`)."""
    ts = sorted(timestamps_s)
    gap = max((b - a for a, b in pairwise(ts)), default=0.0)
    return ts[-1] + gap


def _window_result(
    pcts: list[float], n_frames: int, bits_total: int, window_s: float, bitrate: int
) -> dict[str, Any]:
    return {
        "windows_pct": pcts,
        "mean_pct": sum(pcts) / len(pcts) if pcts else 0.0,
        "max_pct": max(pcts) if pcts else 0.0,
        "n_windows": len(pcts),
        "n_frames": n_frames,
        "bits_total": bits_total,
        "window_s": window_s,
        "bitrate": bitrate,
    }


def bus_load_from_messages(
    messages: Iterable[Any],
    bitrate: int = CAN_BITRATE_DEFAULT,
    window_s: float = 1.0,
    worst_case: bool = True,
) -> dict[str, Any]:
    """:func:`bus_load_from_frames` for ``can.Message`` objects (e.g. from ``can.LogReader``)."""
    msgs = list(messages)
    return bus_load_from_frames(
        [m.timestamp for m in msgs],
        [m.dlc for m in msgs],
        bitrate=bitrate,
        window_s=window_s,
        worst_case=worst_case,
        extended=[bool(m.is_extended_id) for m in msgs],
    )
