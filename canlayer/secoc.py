"""Authenticated frames: an AUTOSAR SecOC-style truncated MAC and freshness value (sender and
receiver side).

This module runs inside the ECU's control tick: integers and bytes only (the purity scan and the
width-checked mode cover it). The MAC itself is the one call out of the tick's own code: an ECU
computes it in its hardware security module (HSM, SHE), here :class:`MacKey`, which holds the
key's precomputed HMAC pads like an HSM holds a loaded key slot, and hands the message to
``hashlib``'s SHA-256 (C code, two compressions per frame).

Why: E2E (``canlayer.e2e``) protects against corruption, not against a bus member that computes
a valid CRC and the next counter (the robustness issue's masquerades). A MAC under a key that
member does not hold does, and a freshness value that only ever grows refuses every replay.

Secured frame (``SECURED_LENGTH`` = 16 bytes, CAN FD: a classic frame has no room, ETB_SENSORS
alone fills its 8 bytes)::

    bytes 0..L-1   the authentic PDU: the DBC message as without SecOC (E2E header, signals)
    bytes L..7     0 (padding, covered by the MAC)
    bytes 8..11    the freshness value, 32 bits, little-endian (sent whole)
    bytes 12..15   the MAC's first 4 bytes (truncated MAC, 32 bits)

MAC = first 4 bytes of HMAC-SHA256(key, data id (2 bytes, big-endian) || bytes 0..7 || the
freshness value (4 bytes, big-endian)): AUTOSAR's DataId || AuthenticPdu || FreshnessValue. The
data id is the message's E2E data id (unique on a bus, ``canlayer.dbc`` checks). HMAC-SHA256
stands in for CMAC-AES-128 (the standard library has HMAC-SHA256 in C and no AES; the issue
allows either).

Why the whole freshness value and not AUTOSAR profile 1's 8 low bits in a 12-byte frame: a
receiver rebuilds a truncated value from the last one it accepted, so once 256 or more frames
of a message are lost in a row (an ECU in its programming session does not read its inputs for
hundreds of milliseconds, a host stall in realtime mode overruns the RX FIFO) it can never
accept that message again without a freshness master to resynchronise it, which this bench
does not have. Sent whole, it costs 4 bytes more a frame (the next CAN FD length after 12 is
16, which also makes room for a 32-bit MAC) and the receiver is in step after any gap.

Freshness (a per-message 32-bit counter, the AUTOSAR freshness value manager's message counter):

* the sender's n-th frame carries FV n (1, 2, ...). At ``FV_MAX`` it stops sending the message
  (``exhausted``, after 49 days of a 1 ms message): a new key (a new ``secoc_key_id``
  flashed) restarts the count;
* the receiver keeps the last accepted FV (0 before the first) and accepts a frame only with a
  greater one: every replay, the last frame included, is refused, and a frame passes only with
  the key (its MAC covers its FV).

Receiver rule (``secoc_verify``): wrong length, an FV not above the last accepted one, or a wrong
MAC -> rejected (``n_mac_fail``: a replay counts there too); else accepted, the FV moves on. A
32-bit MAC lets a forged frame through with probability 2^-32 per try; each failure also fills
the message's E2E error bucket (``canlayer.com``), so a forger gets about 10 tries before the
message is invalid.
"""
# fxp: tick

from __future__ import annotations

import hashlib
import hmac

from canlayer.e2e import inc_u16
from canlayer.intwidth import I64, U16, U32

AUTH_BYTES = 8  # the authentic PDU, padded to 8 bytes
FV_BYTE = 8  # the freshness value's first byte
FV_BYTES = 4  # sent whole: 32 bits
MAC_BYTE = FV_BYTE + FV_BYTES  # 12
MAC_BYTES = 4  # truncated MAC: 32 bits
SECURED_LENGTH = MAC_BYTE + MAC_BYTES  # 16: a CAN FD data length
FV_MAX = 0xFFFFFFFF  # the freshness counter is 32 bits
KEY_BYTES = 16
_SHA256_BLOCK = 64


class MacKey:
    """One key slot of the HSM: HMAC-SHA256 with the pads precomputed (RFC 2104)."""

    __slots__ = ("_inner", "_outer")

    def __init__(self, key: bytes) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a SecOC key is {KEY_BYTES} bytes, not {len(key)}")
        padded = key + bytes(_SHA256_BLOCK - len(key))
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in padded))
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in padded))

    def mac(self, message: bytes) -> bytes:
        """The truncated MAC of ``message`` (the HSM's MAC generate)."""
        inner = self._inner.copy()
        inner.update(message)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()[:MAC_BYTES]


class SecOcLayout:
    """One message's SecOC configuration: data id, authentic length, key (offline-built)."""

    __slots__ = ("data_id", "auth_length", "key")

    data_id: U16
    auth_length: int

    def __init__(self, data_id: int, auth_length: int, key: MacKey) -> None:
        if not 0 < auth_length <= AUTH_BYTES:
            raise ValueError(f"an authentic PDU of {auth_length} bytes does not fit SecOC's "
                             f"{AUTH_BYTES}")
        self.data_id = data_id
        self.auth_length = auth_length
        self.key = key

    def __repr__(self) -> str:
        return f"SecOcLayout(data_id={self.data_id:#06x}, auth_length={self.auth_length})"


def _mac_input(frame: bytes | bytearray, fv: U32, data_id: U16) -> bytes:
    return (bytes(((data_id >> 8) & 0xFF, data_id & 0xFF)) + bytes(frame[:AUTH_BYTES])
            + fv.to_bytes(FV_BYTES, "big"))


def secure(authentic: bytes | bytearray, fv: U32, layout: SecOcLayout) -> bytearray:
    """The secured frame of ``authentic`` (``auth_length`` bytes) under freshness ``fv``."""
    frame = bytearray(SECURED_LENGTH)
    frame[:len(authentic)] = authentic
    frame[FV_BYTE:MAC_BYTE] = fv.to_bytes(FV_BYTES, "little")
    frame[MAC_BYTE:] = layout.key.mac(_mac_input(frame, fv, layout.data_id))
    return frame


def frame_fv(frame: bytes | bytearray) -> U32:
    """The freshness value a secured frame carries."""
    return int.from_bytes(frame[FV_BYTE:MAC_BYTE], "little")


class SecOcTx:
    """Sender state of one secured message: the last freshness value sent."""

    __slots__ = ("fv", "exhausted")

    fv: U32
    exhausted: bool

    def __init__(self) -> None:
        self.fv = 0
        self.exhausted = False

    def next_fv(self) -> I64:
        """The freshness value of the next frame (-1: the counter is used up, send nothing)."""
        if self.fv >= FV_MAX:
            self.exhausted = True
            return -1
        self.fv += 1
        return self.fv


class SecOcRxState:
    """Receiver state of one secured message: the last accepted FV and the outcome counts
    (saturating u16, as the E2E ones)."""

    __slots__ = ("last_fv", "n_ok", "n_mac_fail")

    last_fv: U32
    n_ok: U16
    n_mac_fail: U16

    def __init__(self) -> None:
        self.last_fv = 0
        self.n_ok = 0
        self.n_mac_fail = 0

    def __repr__(self) -> str:
        return (f"SecOcRxState(last_fv={self.last_fv}, n_ok={self.n_ok}, "
                f"n_mac_fail={self.n_mac_fail})")


def secoc_verify(state: SecOcRxState, frame: bytes | bytearray, layout: SecOcLayout) -> bool:
    """Check one received secured frame and update ``state``; True: the authentic PDU (bytes
    0..auth_length-1) may go on to the E2E check."""
    if len(frame) != SECURED_LENGTH:
        state.n_mac_fail = inc_u16(state.n_mac_fail)
        return False
    fv: U32 = frame_fv(frame)
    if fv <= state.last_fv or layout.key.mac(_mac_input(frame, fv, layout.data_id)) != bytes(
            frame[MAC_BYTE:]):
        state.n_mac_fail = inc_u16(state.n_mac_fail)
        return False
    state.last_fv = fv
    state.n_ok = inc_u16(state.n_ok)
    return True


def derive_key(project_key: bytes, key_id: int, ecu: str) -> bytes:
    """The SecOC key of one ECU's messages (offline, at boot): the project key (the one the
    images are tagged with) through HMAC-SHA256 with the key generation and the ECU's name
    (``etb``, ``winch``, ``bench`` for the bench's own frames), cut to ``KEY_BYTES``."""
    info = f"hil-bench SecOC key {key_id} {ecu}".encode()
    return hmac.digest(project_key, info, "sha256")[:KEY_BYTES]


__all__ = [
    "AUTH_BYTES", "FV_BYTE", "FV_BYTES", "FV_MAX", "KEY_BYTES", "MAC_BYTE", "MAC_BYTES",
    "SECURED_LENGTH", "MacKey", "SecOcLayout", "SecOcRxState", "SecOcTx", "derive_key",
    "frame_fv", "secure", "secoc_verify",
]
