"""``hil run TARGET --flash IMAGE@T``: the flash tool inside a lockstep run, frame for frame
repeatable.

``hil flash`` joins a run on wall time: which tick its frames reach the ECU in depends on the
host, so two runs flashed the same way differ. Here the tool is part of the bench: the same
programming sequence (``hil.tester.flash.program``: udsoncan's client) runs in a thread of the plant
process, over a connection whose ISO-TP is driven by the plant's tick loop
(``firmware.common.isotp.IsoTpServer`` in the tester's role: it receives on the ECU's response
id and sends on its request id). In each tick the plant hands the tester what the ECU sent,
lets the thread run until it waits for the bus again, and sends the tester's frames before
its own (the sync last). No clock decides anything, so the run's frames repeat bit for bit.

The thread waits for the ECU within wall-clock timeouts (udsoncan's), made long here
(``CLIENT_TIMEOUT_S``): the ECU answers within ticks, so a timeout means a stall, and the run
fails with the step it was in.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Sequence
from typing import Any

import can
from udsoncan.client import Client
from udsoncan.connections import BaseConnection

from canlayer.image import read_header
from canlayer.message import data_frame
from firmware.common.isotp import MESSAGE_MAX_BYTES, IsoTpServer
from firmware.common.seedkey import secret_words
from hil.targets import Target
from hil.tester.diag import UdsFailed, UdsLink, client_config
from hil.tester.flash import program

CLIENT_TIMEOUT_S = 30.0  # a request's final answer (the ECU answers within ticks)
HANDOFF_TIMEOUT_S = 30.0  # the tester thread takes this long to wait for the bus again: hung


class _TickConnection(BaseConnection):
    """udsoncan's connection over the tick-driven ISO-TP of :class:`LockstepTester`."""

    def __init__(self, tester: LockstepTester) -> None:
        super().__init__(name="hil.lockstep-tester")
        self.tester = tester
        self.rx: queue.Queue[bytes] = queue.Queue()
        self.opened = False

    def open(self) -> _TickConnection:
        self.opened = True
        return self

    def close(self) -> None:
        self.opened = False

    def is_open(self) -> bool:
        return self.opened

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        if not self.tester.isotp.send(bytes(payload)):
            raise UdsFailed("hil run --flash", "send", "the tester's ISO-TP is still busy")

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        try:
            return self.rx.get_nowait()
        except queue.Empty:
            pass
        self.tester.idle.set()  # the plant may tick on
        try:
            return self.rx.get(timeout=timeout)
        except queue.Empty:
            return None

    def empty_rxqueue(self) -> None:
        while not self.rx.empty():
            self.rx.get_nowait()


class LockstepTester:
    """The flash of ``blob`` into ``target``'s ECU, starting at tick ``start_tick``."""

    def __init__(self, target: Target, blob: bytes, key: bytes, start_tick: int) -> None:
        self.target = target
        self.blob = blob
        self.version = read_header(blob).version_text
        self.secret = secret_words(key, target.name)
        self.start_tick = start_tick
        req, resp, _func = target.bus_spec().diag_ids(target.ecu.node)
        self.resp_id = resp
        self.isotp = IsoTpServer(resp, req, None, MESSAGE_MAX_BYTES)
        self.idle = threading.Event()
        self.conn = _TickConnection(self)
        self.thread: threading.Thread | None = None
        self.result: dict[str, Any] | None = None
        self.error: str | None = None
        self.done = False

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        client = Client(self.conn, config=client_config(self.target, CLIENT_TIMEOUT_S))
        client.set_config("p2_timeout", CLIENT_TIMEOUT_S)
        client.set_config("p2_star_timeout", CLIENT_TIMEOUT_S)
        try:
            with client:
                link = UdsLink(client, self.target, "hil run --flash", CLIENT_TIMEOUT_S)
                self.result = program(link, self.blob, self.secret)
            if self.result["version"] != self.version:
                self.error = (f"the ECU booted version {self.result['version']}, the image is "
                              f"{self.version}")
        except UdsFailed as exc:
            self.error = str(exc)
        except Exception as exc:  # noqa: BLE001 - reported in the run's metrics, never lost
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.done = True
            self.idle.set()

    def _handoff(self) -> None:
        """Let the tester thread run until it waits for the bus again (or is done)."""
        if not self.idle.wait(HANDOFF_TIMEOUT_S):
            self.error = f"the flash tool did not wait for the bus within {HANDOFF_TIMEOUT_S} s"
            self.done = True

    # ------------------------------------------------------------------ the plant's side
    def frames(self, k: int) -> list[can.Message]:
        """The tester's frames of tick ``k`` (before the plant's own)."""
        if k == self.start_tick:
            self.idle.clear()
            self.thread = threading.Thread(target=self._run, name="lockstep-tester",
                                           daemon=True)
            self.thread.start()
            self._handoff()
        if self.thread is None or self.done and not self.isotp.tx_busy:
            return []
        out = self.isotp.tick()
        answer = self.isotp.take_request()
        if answer is not None and not self.done:
            self.idle.clear()
            self.conn.rx.put(answer[0])
            self._handoff()
        return [data_frame(fid, data) for fid, data in out]

    def on_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id == self.resp_id and not msg.is_extended_id:
            self.isotp.on_frame(msg.arbitration_id, bytes(msg.data))

    def report(self) -> dict[str, Any]:
        return {"start_ms": self.start_tick, "image_version": self.version,
                "result": self.result, "error": self.error if self.done else
                (self.error or "the run ended before the flash did")}


class TesterPlant:
    """A plant node with the lockstep tester's frames merged in (before the plant's, the
    sync last); everything else is the plant's."""

    def __init__(self, node: Any, tester: LockstepTester) -> None:
        self._node = node
        self.tester = tester

    def __getattr__(self, name: str) -> Any:
        return getattr(self._node, name)

    def tx_frames(self, k: int) -> Sequence[can.Message]:
        return [*self.tester.frames(k), *self._node.tx_frames(k)]

    def on_frame(self, msg: can.Message, k: int) -> bool:
        self.tester.on_frame(msg)
        return self._node.on_frame(msg, k)
