"""Flashing over real processes on the Unix transport: ``hil flash`` (udsoncan on can-isotp)
into a running lockstep ``hil run``, and into ``hil ecu`` processes killed at every step of
the sequence and restarted.

* Into a running HIL: an image with a slower position loop (pos_bandwidth_hz 4 instead of 10)
  flashed mid-run; the throttle's H-bridge is off while programming; after the reset the run
  goes on, the staircase's steps rise as slowly as in a run started with that calibration and
  twice as slowly as before; the read-back version and CRC are the file's.
* Interrupted: the ECU process is SIGKILLed after each step (every service, during the erase,
  after the first, a middle and the last TransferData block); restarted on the same NVM it boots
  the image that was valid (the old one, or the new one once the commit went through), says
  so, and takes a fresh flash.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from udsbench import image_for

from canlayer.image import read_header
from hil.tester.diag import connect
from hil.tester.flash import flash
from tests.clihelp import REPO, hil

pytestmark = pytest.mark.slow

TIMEOUT = 120
SLOW = {"pos_bandwidth_hz": 4.0}  # the default is 10 Hz


def _rise_times_ms(trace: Path, ticks: list[int]) -> dict[int, int]:
    """10-90 % rise time of each staircase step starting at one of ``ticks``."""
    with np.load(trace) as t:
        sp, pos = t["setpoint_pct"], t["pos_pct"]
    out = {}
    for k in ticks:
        a, b = sp[k - 1], sp[k]
        seg = (pos[k:k + 400] - a) * np.sign(b - a)
        lo, hi = np.flatnonzero(seg >= 0.1 * abs(b - a)), np.flatnonzero(seg >= 0.9 * abs(b - a))
        out[k] = int(hi[0] - lo[0])
    return out


def _steps(trace: Path) -> list[int]:
    with np.load(trace) as t:
        sp = t["setpoint_pct"]
    return [int(k) + 1 for k in np.flatnonzero(np.abs(np.diff(sp)) > 1)]


def test_flash_into_a_running_lockstep_hil(tmp_path: Path) -> None:
    image = tmp_path / "slow.bin"
    blob = image_for("etb", SLOW, (1, 3, 0))
    image.write_bytes(blob)
    out = tmp_path / "run"
    run = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "run", "etb", "--profile", "staircase", "--duration",
         "30", "--transport", "unix", "--channel", "flashme", "--out", str(out), "--no-plot"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert run.stderr is not None
        for line in run.stderr:  # progress lines: flash once 5 simulated seconds are done
            if "/ 30.00 s simulated" in line and float(line.split("/")[0]) >= 5.0:
                break
        r = hil("flash", "--target", "etb", "--image", str(image), "--transport", "unix",
                "--channel", "flashme", timeout=TIMEOUT)
        assert r.returncode == 0, r.stderr
        header = read_header(blob)
        assert f"version 1.3.0, CRC 0x{header.payload_crc:08x}" in r.stdout, r.stdout
        run.communicate(timeout=TIMEOUT)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["error"] is None and m["second_sender_frames"] == 0
    assert m["boot"]["version"] == "1.3.0" and m["uds"]["resets"] == 1
    with np.load(out / "trace.npz") as t:
        hbridge, state = t["hbridge"], t["ecu_state"]
    reset = int(np.flatnonzero((state[1:] == 0) & (state[:-1] == 1))[0]) + 1  # RUN -> INIT
    off = np.flatnonzero(hbridge[1000:reset] == 0) + 1000
    assert len(off) > 300, "the H-bridge stayed on while programming"  # the erase alone: 400
    steps = _steps(out / "trace.npz")
    before = [k for k in steps if 1000 < k < off[0] - 500]
    after = [k for k in steps if k > reset + 1000]
    assert len(before) >= 3 and len(after) >= 10
    ref = tmp_path / "ref"
    r = hil("run", "etb", "--profile", "staircase", "--duration", "30", "--no-plot", "--out",
            str(ref), "--set", "pos_bandwidth_hz=4", timeout=TIMEOUT)
    assert r.returncode == 0, r.stderr
    flashed = _rise_times_ms(out / "trace.npz", after)
    slow_ref = _rise_times_ms(ref / "trace.npz", after)
    fast = _rise_times_ms(out / "trace.npz", before)
    # the median over the steps: single steps differ by the friction the online estimator
    # had learnt by then (the flashed ECU started it anew at its reset)
    median = {name: float(np.median(list(v.values())))
              for name, v in (("flashed", flashed), ("ref", slow_ref), ("before", fast))}
    assert median["flashed"] > 1.7 * median["before"], median
    assert abs(median["flashed"] - median["ref"]) <= 0.15 * median["ref"], median


def test_a_flash_inside_a_lockstep_run_repeats_frame_for_frame(tmp_path: Path) -> None:
    """``hil run --flash IMAGE@S``: the bench's flash tool in the plant's tick loop. Two runs
    on ``virtual`` and one on ``unix`` log the same frames, byte for byte."""
    image = tmp_path / "slow.bin"
    image.write_bytes(image_for("etb", SLOW, (1, 3, 0)))
    logs = []
    for i, transport in enumerate(("virtual", "virtual", "unix")):
        out = tmp_path / f"run{i}"
        r = hil("run", "etb", "--profile", "staircase", "--duration", "3", "--flash",
                f"{image}@1.0", "--transport", transport, "--channel", "same", "--out",
                str(out), "--no-plot", timeout=TIMEOUT)
        assert r.returncode == 0, r.stderr
        m = json.loads((out / "metrics.json").read_text())
        assert m["flash"]["error"] is None and m["flash"]["result"]["version"] == "1.3.0"
        assert m["boot"]["version"] == "1.3.0" and m["uds"]["resets"] == 1
        logs.append((out / "frames.log").read_bytes())
    assert b" 7E0#" in logs[0] and b" 7E8#" in logs[0]
    assert logs[0] == logs[1] == logs[2]


# ----------------------------------------------------------------------------- interrupted
class Ecu:
    """A ``hil ecu`` process on ``channel`` with its NVM in ``nvm`` (downgrades allowed, so
    that each round can start from the old image again)."""

    def __init__(self, nvm: Path, channel: str) -> None:
        self.p = subprocess.Popen(
            [sys.executable, "-m", "hil.cli", "ecu", "--target", "etb", "--channel", channel,
             "--nvm", str(nvm), "--allow-downgrade"], cwd=REPO, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
        assert self.p.stdout is not None
        self.boot_line = self.p.stdout.readline()  # printed once booted and on the bus
        assert "booted" in self.boot_line, self.p.stderr.read() if self.p.stderr else ""

    def kill(self) -> None:
        self.p.send_signal(signal.SIGKILL)
        self.p.wait(timeout=10)
        for f in (self.p.stdout, self.p.stderr):
            if f is not None:
                f.close()


def _ask(link, payload: bytes) -> bytes:  # type: ignore[no-untyped-def]
    """Send a raw request, return the final answer (after any 0x78)."""
    conn = link.client.conn
    conn.send(payload)
    while True:
        answer = conn.wait_frame(timeout=3.0, exception=True)
        if not (len(answer) == 3 and answer[0] == 0x7F and answer[2] == 0x78):
            return answer


def _steps_of(image: bytes, block: int) -> list[tuple[str, bytes, bool]]:
    """``(name, request, wait for its final answer)`` of the whole sequence, blocks of
    ``block`` bytes (``unlock``: 27 01 and 27 02)."""
    steps = [("10 03", b"\x10\x03", True), ("85 02", b"\x85\x02", True),
             ("28 03 01", b"\x28\x03\x01", True), ("10 02", b"\x10\x02", True),
             ("27", b"unlock", True), ("erase started", b"\x31\x01\xff\x00", False),
             ("erase", b"\x31\x01\xff\x00", True),
             ("34", b"\x34\x00\x44" + bytes(4) + len(image).to_bytes(4, "big"), True)]
    blocks = [image[i:i + block] for i in range(0, len(image), block)]
    for n, data in enumerate(blocks, start=1):
        steps.append((f"36 block {n}/{len(blocks)}", bytes((0x36, n & 0xFF)) + data, True))
    steps += [("37", b"\x37", True),
              ("31 0202", b"\x31\x01\x02\x02" + zlib.crc32(image).to_bytes(4, "big"), True),
              ("31 FF01", b"\x31\x01\xff\x01", True), ("11 01", b"\x11\x01", True)]
    return steps


def _unlock(link, key: bytes) -> None:  # type: ignore[no-untyped-def]
    from firmware.common.seedkey import key_for_seed, secret_words

    seed = _ask(link, b"\x27\x01")
    assert seed[:2] == b"\x67\x01", seed
    k = key_for_seed(int.from_bytes(seed[2:6], "big"), secret_words(key, "etb"))
    assert _ask(link, b"\x27\x02" + k.to_bytes(4, "big")) == b"\x67\x02"


def test_interrupted_flashing_never_leaves_a_half_active_image(tmp_path: Path) -> None:
    from canlayer.image import DEV_KEY_PATH, load_key

    key = load_key(DEV_KEY_PATH)
    nvm, channel = tmp_path / "nvm", "killme"
    old, new = tmp_path / "old.bin", tmp_path / "new.bin"
    old.write_bytes(image_for("etb", {}, (1, 0, 0)))
    new_blob = image_for("etb", SLOW, (2, 0, 0))
    new.write_bytes(new_blob)
    ecu = Ecu(nvm, channel)
    try:
        assert flash("etb", old, transport="unix", channel=channel).version == "1.0.0"
        steps = _steps_of(new_blob, 64)  # 7 blocks: first, middle and last killed after
        kill_after = [i for i, (name, _, _) in enumerate(steps)
                      if not name.startswith("36") or name.split()[2] in ("1/7", "4/7", "7/7")]
        committed = next(i for i, (name, _, _) in enumerate(steps) if name == "31 FF01")
        for stop in kill_after:
            expect = "2.0.0" if stop >= committed else "1.0.0"
            # the sequence up to step `stop`, then the power goes
            with connect("etb", "unix", channel, timeout_s=10) as link:
                for i, (name, req, final) in enumerate(steps[:stop + 1]):
                    if not final and i != stop:
                        continue  # a kill point inside a step, not a step of its own
                    if req == b"unlock":
                        _unlock(link, key)
                    elif final:
                        answer = _ask(link, req)
                        assert answer[0] == req[0] + 0x40, (name, answer)
                    else:
                        link.client.conn.send(req)
                        assert link.client.conn.wait_frame(timeout=3.0) == b"\x7f\x31\x78"
                        time.sleep(0.05)  # inside the erase's 400 ms
            ecu.kill()
            ecu = Ecu(nvm, channel)
            with connect("etb", "unix", channel, timeout_s=10) as link:
                version = _ask(link, b"\x22\xf1\x89")
                source = _ask(link, b"\x22\xfd\x04")
            assert version == b"\x62\xf1\x89" + expect.encode(), (steps[stop][0], version)
            assert source.startswith(b"\x62\xfd\x04bank "), (steps[stop][0], source)
            # a fresh flash is accepted; then the old image again for the next round
            assert flash("etb", new, transport="unix", channel=channel).version == "2.0.0"
            assert flash("etb", old, transport="unix", channel=channel).version == "1.0.0"
    finally:
        ecu.kill()
