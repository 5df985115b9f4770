"""Fuzzing the ECU's UDS channel: 10,000 random and mutated requests and raw ISO-TP frame
sequences while the throttle ECU runs its control loop on a frame bench (``EcuBench``).

In the default and extended sessions (every request but programming-session entry and
resets) the fuzz must not touch the 1 ms task: the actuation frame of every tick is
bit-identical to a run without a tester, the task never fails, the ECU stays in RUN. Then
2,000 more with everything allowed (programming entry, resets): no exception, the ECU still
answers, and the NVM, holding a flashed image, is byte for byte unchanged: without the key no
request can unlock, erase or write it.
"""

from __future__ import annotations

import random
from pathlib import Path

import can
from ecubench import EcuBench
from test_uds_server import flash
from udsbench import UdsTester, ecu_with_nvm, image_for

from firmware.common import uds_defs as d
from firmware.common.states import STATE_RUN

N_SAFE = 10_000
N_ANY = 2_000
SEEDS = (1, 2)

VALID = [
    b"\x10\x01", b"\x10\x03", b"\x10\x81", b"\x3e\x00", b"\x3e\x80",
    b"\x22\xf1\x89", b"\x22\xfd\x01\xfd\x02", b"\x22\xf2\x00", b"\x22\xfd\x05",
    b"\x19\x01\xff", b"\x19\x02\xff", b"\x19\x0a", b"\x19\x04\x10\x03\x00\x01",
    b"\x14\xff\xff\xff", b"\x27\x01", b"\x27\x02\x12\x34\x56\x78", b"\x28\x00\x01",
    b"\x28\x03\x01", b"\x85\x01", b"\x85\x02", b"\x31\x01\xff\x00",
    b"\x31\x01\x02\x02\x00\x00\x00\x00", b"\x31\x01\xff\x01",
    b"\x34\x00\x44\x00\x00\x00\x00\x00\x00\x01\x00", b"\x36\x01" + bytes(64), b"\x37",
]
UNSAFE_PREFIXES = (b"\x10\x02", b"\x10\x82", b"\x11")  # leave the default control running


def mutate(rng: random.Random, req: bytes) -> bytes:
    b = bytearray(req)
    for _ in range(rng.randrange(4)):
        op = rng.randrange(5)
        if op == 0 and b:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif op == 1 and len(b) > 1:
            del b[rng.randrange(1, len(b)):]
        elif op == 2:
            b += rng.randbytes(rng.randrange(1, 20))
        elif op == 3:
            b[0:1] = bytes((rng.randrange(256),))
        else:
            b += rng.randbytes(rng.choice((6, 7, 8, 100, 255, 257, 300)))
    return bytes(b) or b"\x00"


def raw_frames(rng: random.Random, t: UdsTester) -> list[tuple[int, bytes]]:
    """An ISO-TP frame sequence that no correct tester sends: stray CFs and FCs, FFs that
    stop, lengths that lie, short DLCs, the functional id with multi-frame PCIs."""
    out = []
    for _ in range(rng.randrange(1, 6)):
        can_id = rng.choice((t.req_id, t.req_id, t.func_id))
        pci = rng.choice((0x00, 0x07, 0x08, 0x0F, 0x10, 0x1F, 0x20, 0x2F, 0x30, 0x31, 0x32,
                          0x3F, 0x40, 0xF0, rng.randrange(256)))
        out.append((can_id, bytes((pci,)) + rng.randbytes(rng.randrange(8))))
    return out


def allowed(req: bytes, anything: bool) -> bool:
    return anything or not req.startswith(UNSAFE_PREFIXES)


def fuzz(t: UdsTester, rng: random.Random, n: int, anything: bool) -> None:
    for _ in range(n):
        if rng.random() < 0.3:
            for can_id, data in raw_frames(rng, t):
                t.frame(can_id, data)
            t.tick(rng.randrange(1, 4))
            continue
        req = mutate(rng, rng.choice(VALID)) if rng.random() < 0.8 else rng.choice(VALID)
        if not allowed(req, anything):
            continue
        if t.send(req, functional=rng.random() < 0.1 and len(req) <= 7, check=False):
            t.tick(rng.randrange(1, 4))


def nvm_bytes(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(root.iterdir()) if p.name != "boots"}


def flashed_ecu(root: Path):  # type: ignore[no-untyped-def]
    """An ECU with a flashed image, rebooted into it."""
    node = ecu_with_nvm(root)
    setup = UdsTester(node)
    assert flash(setup, image_for("etb", {}, (1, 0, 0))) == b"\x71\x01\xff\x01\x00"
    setup.ask(b"\x11\x01")
    setup.tick(2)
    return node


def test_fuzz_never_touches_the_control_or_the_image(tmp_path: Path) -> None:
    # two ECUs through the same set-up (deterministic: the same state), one of them fuzzed
    node, ref_node = flashed_ecu(tmp_path / "fuzzed"), flashed_ecu(tmp_path / "ref")
    nvm = tmp_path / "fuzzed" / "nvm" / "etb"
    before = nvm_bytes(nvm)
    bench, ref = EcuBench(node=node), EcuBench(node=ref_node)
    act_id = bench.spec["ETB_ACTUATION"].frame_id
    actuation: list[bytes] = []
    expected: list[bytes] = []

    def step() -> list[can.Message]:
        pct = 60.0 if len(actuation) // 500 % 2 else 20.0  # steps every 0.5 s: the loop works
        out = bench.step(30.0, pct)
        actuation.append(next(bytes(m.data) for m in out if m.arbitration_id == act_id))
        expected.append(next(bytes(m.data) for m in ref.step(30.0, pct)
                             if m.arbitration_id == act_id))
        return out

    t = UdsTester(node, step=step)
    t.tick(40)
    assert node.app.ecu_state == ref_node.app.ecu_state == STATE_RUN
    for seed in SEEDS:
        fuzz(t, random.Random(seed), N_SAFE // len(SEEDS), anything=False)
    assert node.diag.requests > N_SAFE // 2
    assert len(actuation) > N_SAFE and actuation == expected, "the fuzz changed the control"
    assert node.executive.task_errors == 0 and node.app.ecu_state == STATE_RUN
    assert not node.programming and node.resets == 1  # the one reset of the set-up

    t = UdsTester(node)
    fuzz(t, random.Random(99), N_ANY, anything=True)
    assert node.executive.task_errors == 0
    t.tick(d.S3_MS + 10)  # any session falls back to default
    t.tick(2)
    assert t.ask(b"\x3e\x00") == b"\x7e\x00"
    assert nvm_bytes(nvm) == before, "the fuzz changed the NVM"
    assert t.ask(b"\x22\xf1\x89") == b"\x62\xf1\x891.0.0"
