"""A tick-level UDS tester for an in-process ECU: requests as ISO-TP frames into
``EcuNode.on_frame``, one ``EcuNode.tick`` at a time, the answers reassembled from the ECU's
frames. No clock: a test counts ticks, so S3, the lockout delay and the erase's 0x78 are
checked exactly and fast. (The ECU's ISO-TP against a real can-isotp tester, and udsoncan
against the server, are tests of their own: test_isotp.py, test_flash.py.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can

from canlayer.image import DEV_KEY_PATH, build_image, load_key
from firmware.common.seedkey import key_for_seed, secret_words
from firmware.node import EcuNode, make_ecu
from hil.targets import get_target

PAD = 0xCC
KEY = load_key(DEV_KEY_PATH)


def frames_of(payload: bytes) -> list[bytes]:
    """ISO 15765-2 frames of one message, padded: a single frame, or the first frame and
    the consecutive frames (sent after the ECU's flow control)."""
    if len(payload) <= 7:
        return [bytes((len(payload),)) + payload + bytes((PAD,)) * (7 - len(payload))]
    n = len(payload)
    out = [bytes((0x10 | (n >> 8), n & 0xFF)) + payload[:6]]
    sn = 1
    for i in range(6, n, 7):
        chunk = payload[i:i + 7]
        out.append(bytes((0x20 | sn,)) + chunk + bytes((PAD,)) * (7 - len(chunk)))
        sn = (sn + 1) & 0x0F
    return out


@dataclass
class UdsTester:
    """Talks to ``node`` on its UDS channel; ``ticks`` counts the ECU ticks it ran."""

    node: EcuNode
    ticks: int = 0
    answers: list[bytes] = field(default_factory=list)  # every complete answer, in order
    # one ECU tick and its frames (default: node.tick(); a bench with a plant side gives its
    # own, which also sends the ECU's inputs)
    step: Callable[[], list[can.Message]] | None = None

    def __post_init__(self) -> None:
        self.req_id, self.resp_id, self.func_id = self.node.spec.diag_ids(
            self.node.definition.node)
        self._rx = bytearray()
        self._rx_len = 0
        self._fc: bytes | None = None

    def frame(self, can_id: int, data: bytes) -> None:
        self.node.on_frame(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def tick(self, n: int = 1) -> None:
        """Run ``n`` ECU ticks, reassembling its answers (and answering its first frames)."""
        for _ in range(n):
            for msg in (self.step() if self.step is not None else self.node.tick()):
                if msg.arbitration_id == self.resp_id:
                    self._take(bytes(msg.data))
            self.ticks += 1

    def _take(self, data: bytes) -> None:
        kind = data[0] >> 4
        if kind == 0:
            self.answers.append(data[1:1 + (data[0] & 0x0F)])
        elif kind == 1:
            self._rx_len = ((data[0] & 0x0F) << 8) | data[1]
            self._rx = bytearray(data[2:8])
            self.frame(self.req_id, bytes((0x30, 0, 0)) + bytes((PAD,)) * 5)  # CTS, BS 0
        elif kind == 2:
            self._rx += data[1:8]
            if len(self._rx) >= self._rx_len:
                self.answers.append(bytes(self._rx[:self._rx_len]))
        elif kind == 3:
            self._fc = data

    def send(self, payload: bytes, functional: bool = False, check: bool = True) -> bool:
        """Send one request; False if the ECU refused its first frame (flow control not
        clear-to-send: overflow), which ``check`` turns into a test failure."""
        frames = frames_of(payload)
        can_id = self.func_id if functional else self.req_id
        self.frame(can_id, frames[0])
        if len(frames) == 1:
            return True
        self._fc = None
        for _ in range(50):  # the ECU answers a first frame with its flow control
            self.tick()
            if self._fc is not None:
                break
        if self._fc is None or self._fc[0] != 0x30:
            assert not check, f"flow control {self._fc!r}"
            return False
        for f in frames[1:]:  # BS 0 and STmin 0 from our ECU: all at once
            self.frame(can_id, f)
        return True

    def ask(self, payload: bytes, functional: bool = False, max_ticks: int = 100,
            pending: bool = False) -> bytes | None:
        """Send a request and tick until its final answer (not 0x78 pending, unless
        ``pending``); None if none came within ``max_ticks`` (a suppressed answer)."""
        first = len(self.answers)
        self.send(payload, functional)
        for _ in range(max_ticks):
            self.tick()
            for a in self.answers[first:]:
                if pending or not (len(a) == 3 and a[0] == 0x7F and a[2] == 0x78):
                    return a
        return None

    # ------------------------------------------------------------------ sequences
    def unlock(self, key_bytes: bytes = KEY) -> None:
        """Extended, then programming session, then security access."""
        assert self.ask(b"\x10\x03")[:2] == b"\x50\x03"
        assert self.ask(b"\x10\x02")[:2] == b"\x50\x02"
        self.security(key_bytes)

    def security(self, key_bytes: bytes = KEY) -> None:
        """Seed and key (27 01, 27 02) in the session the ECU is in."""
        seed = self.ask(b"\x27\x01")
        assert seed[:2] == b"\x67\x01", seed
        key = key_for_seed(int.from_bytes(seed[2:6], "big"),
                           secret_words(key_bytes, self.node.definition.target))
        assert self.ask(b"\x27\x02" + key.to_bytes(4, "big")) == b"\x67\x02"

    def erase(self) -> bytes:
        return self.ask(b"\x31\x01\xff\x00", max_ticks=3000)

    def download(self, image: bytes, block: int = 256) -> list[bytes]:
        """0x34, the 0x36 blocks, 0x37; returns every answer."""
        out = [self.ask(b"\x34\x00\x44" + bytes(4) + len(image).to_bytes(4, "big"))]
        counter = 1
        for i in range(0, len(image), block):
            out.append(self.ask(bytes((0x36, counter)) + image[i:i + block]))
            counter = (counter + 1) & 0xFF
        out.append(self.ask(b"\x37"))
        return out


def ecu_with_nvm(tmp_path: Path, target: str = "etb", **kw: object) -> EcuNode:
    t = get_target(target)
    return make_ecu(t.ecu, t.bus_spec(), nvm_dir=str(tmp_path / "nvm" / target), key=KEY,
                    **kw)  # type: ignore[arg-type]


def image_for(target: str, values: dict | None = None,
              version: tuple[int, int, int] = (1, 0, 0), key: bytes = KEY) -> bytes:
    t = get_target(target)
    return build_image(t.ecu.params, target, values or {}, version, key)
