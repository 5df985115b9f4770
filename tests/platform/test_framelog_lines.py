"""The frame log writes exactly the lines python-can's CanutilsLogWriter writes (candump -L),
its own fast path for plain frames included."""

from __future__ import annotations

import types
from pathlib import Path

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from canlayer import framelog
from canlayer.framelog import FrameLog

_frames = st.lists(st.tuples(
    st.floats(0.0, 0.01, allow_nan=False),  # gap to the previous frame (realtime stamps)
    st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8),
    st.sampled_from(["plain", "plain", "plain", "extended", "remote", "error"]),
    st.booleans(),  # received
    st.booleans(),  # back in time (a stamp before the previous one)
), min_size=1, max_size=60)


def _msg(t: float, fid: int, data: bytes, kind: str) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=fid | (0x1000_0000 if kind == "extended" else 0),
                       data=b"" if kind == "remote" else data, dlc=len(data),
                       is_extended_id=kind == "extended", is_remote_frame=kind == "remote",
                       is_error_frame=kind == "error", check=False)


@settings(max_examples=100, deadline=None)
@given(frames=_frames, channel=st.sampled_from(["hil0", "vcan0", "3"]))
def test_lines_equal_canutils_log_writer(tmp_path_factory, frames, channel) -> None:
    d = Path(tmp_path_factory.mktemp("fl"))
    ours = FrameLog(d / "ours.log", channel, lockstep=False)
    ref = can.CanutilsLogWriter(str(d / "ref.log"), channel=channel)
    t = 1.7e9
    real_time = framelog.time
    framelog.time = types.SimpleNamespace(time=lambda: t)  # type: ignore[assignment]
    try:  # a realtime frame sent is stamped with the wall clock: here, t
        for gap, fid, data, kind, rx, back in frames:
            t = t - gap if back else t + gap
            (ours.rx if rx else ours.tx)(_msg(t, fid, data, kind), 0)
            m = _msg(t, fid, data, kind)
            m.channel, m.is_rx = channel, rx
            ref.on_message_received(m)
    finally:
        framelog.time = real_time  # type: ignore[assignment]
    ours.close()
    ref.stop()
    assert (d / "ours.log").read_text() == (d / "ref.log").read_text()
