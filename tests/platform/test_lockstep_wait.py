"""The lockstep wait polls before it blocks, across processes only (hil.run.drivers)."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from canlayer.transport.unixcan import UnixCanBus
from hil.run.drivers import LOCKSTEP_POLL_NS, _polls, _recv_polling


@pytest.fixture(autouse=True)
def can_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("HIL_CAN_DIR", str(tmp_path / "c"))
    return tmp_path / "c"


def test_only_a_bus_between_processes_is_polled() -> None:
    with can.Bus(interface="virtual", channel="poll-test") as v, UnixCanBus("hil0") as u:
        assert not _polls(v)  # threads of one process: a polling thread holds the GIL
        assert _polls(u)


def test_a_frame_is_taken_while_polling_and_the_wait_still_ends() -> None:
    with UnixCanBus("hil0") as a, UnixCanBus("hil0") as b:
        a.send(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False), timeout=1)
        m = _recv_polling(b, 1.0, LOCKSTEP_POLL_NS)
        assert m is not None and m.arbitration_id == 0x10
        assert _recv_polling(b, 0.05, 1_000) is None  # polled, then blocked until the timeout
        assert _recv_polling(b, 0.0, 0) is None
