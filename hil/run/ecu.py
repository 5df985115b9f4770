"""``hil ecu TARGET``: one ECU alone on a bus, ticking in real time until it is stopped.

What a flash or workshop tool talks to when there is no HIL run: the target's firmware with
its NVM (``--nvm DIR``, kept between starts, so that what was flashed boots next time), its UDS
server and its normal frames, on 1 ms wall-clock deadlines (``hil.run.drivers.run_ecu_realtime``).
Without a plant its inputs never come, so it stays in INIT with the actuator off (a frame
that then stops gives its timeout DTC and LIMP). With a plant, flash into a running
``hil run`` instead.

It prints one line when it has booted (what it booted and why) and one when it stops; SIGINT
and SIGTERM stop it cleanly (its bus closed, its NVM consistent: every write is atomic).
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path

from canlayer.transport import TransportError, open_bus, resolve_transport
from firmware.node import make_ecu
from hil.errors import RunError
from hil.run.drivers import TaskWatchdog, run_ecu_realtime
from hil.targets import TargetError, get_target

MAX_TICKS = 24 * 3600 * 1000  # a day of 1 ms ticks, the bench's longest run
WATCHDOG_S = 1.0


def run_ecu(target_name: str, transport: str, channel: str | None, nvm: str, key: bytes,
            overrides: dict, duration_s: float | None = None, downgrades: bool = False) -> int:
    """Run the ECU until stopped (or ``duration_s``); returns the exit status."""
    try:
        target = get_target(target_name)
    except TargetError as exc:
        raise RunError(str(exc)) from None
    try:
        choice = resolve_transport(transport, channel)
    except TransportError as exc:
        raise RunError(str(exc)) from None
    if choice.channel is None:
        raise RunError("hil ecu needs --channel: the bus a flash or diagnostic tool will join")
    spec = target.bus_spec()
    try:
        node = make_ecu(target.ecu, spec, overrides, nvm_dir=str(Path(nvm) / target.name),
                        key=key, downgrades=downgrades)
    except ValueError as exc:
        raise RunError(str(exc)) from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        # CAN FD capable: an image that turns SecOC on makes the ECU's frames 16-byte FD ones
        bus = open_bus(choice.interface, choice.channel, fd=True)
    except TransportError as exc:
        raise RunError(str(exc)) from None
    boot = node.diag.info.as_dict() if node.diag is not None else {}
    why = f" ({boot['reason']})" if boot.get("reason") else ""
    print(f"ECU {target.name} on {choice.interface} {choice.channel!r}: booted "
          f"{boot.get('source')} version {boot.get('version') or '-'}{why}", flush=True)
    n = MAX_TICKS if duration_s is None else max(1, round(duration_s * 1000))
    wdg = TaskWatchdog(WATCHDOG_S, lambda _tick: stop.set())
    t0 = time.monotonic_ns()
    try:
        st = run_ecu_realtime(node, bus, stop, lambda: t0, n, wdg)
    finally:
        wdg.close()
        bus.shutdown()
    rep = node.report()
    print(f"ECU {target.name} stopped after {st.ticks} ticks: {rep['final_state']}, "
          f"{rep['resets']} resets, {rep['uds_requests']} UDS requests"
          + (f", error: {st.error}" if st.error else ""), file=sys.stderr, flush=True)
    return 1 if st.error else 0
