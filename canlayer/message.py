"""``can.Message`` on the bench's per-frame paths, built by position instead of by keyword.

python-can's ``Message.__init__`` has 13 parameters; a call by keyword pays for matching each
name it passes (about 1.2 us with all of them on this host), a call by position about half.
The frames are the same objects either way. The order is python-can 4.x's,
``MESSAGE_PARAMS``; ``tests/platform/test_transport.py`` checks it against the installed
python-can, so a release that changes it fails there, not on the bus.
"""

from __future__ import annotations

import can

MESSAGE_PARAMS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                  "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch",
                  "error_state_indicator", "check")


def data_frame(arbitration_id: int, data: bytearray) -> can.Message:
    """``can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)``: an
    11-bit data frame (timestamp 0, no channel, ``dlc`` the data's length, ``is_rx`` True)."""
    return can.Message(0.0, arbitration_id, False, False, False, None, None, data)


def fd_frame(arbitration_id: int, data: bytearray) -> can.Message:
    """The same as a CAN FD frame with bit-rate switch (``is_fd``, ``bitrate_switch``): a bus
    configured for CAN FD carries every frame so."""
    return can.Message(0.0, arbitration_id, False, False, False, None, None, data, True, True,
                       True)
