"""canlayer.com receive side: the per-message E2E error bucket (invalid under a sustained
rejection rate, never for an isolated error or a short burst), timeouts next to it, and the
counts COM reports."""

from __future__ import annotations

import random

import pytest
from ecubench import etb_spec

from canlayer.com import (
    E2E_ERR_DEC,
    E2E_ERR_INC,
    E2E_ERR_LIMIT,
    ComRx,
    RxMessage,
    e2e_error,
    e2e_good,
)
from canlayer.e2e import COUNTER_MASK, LOST_CAP

SPEC = etb_spec()
SENSORS = SPEC["ETB_SENSORS"]
AUX = SPEC["PLANT_AUX"]


class Stream:
    """A 1 ms ETB_SENSORS stream into a real ComRx: one frame per tick, then ``process``."""

    def __init__(self) -> None:
        self.rx = ComRx([RxMessage(SENSORS.layout, SENSORS.e2e, 10),
                         RxMessage(AUX.layout, AUX.e2e, 100)])
        self.box = self.rx["ETB_SENSORS"]
        self.tick = 0
        self.counter = 0

    def frame(self, kind: str = "good") -> None:
        """``good`` (next counter), ``repeat`` (the last counter again), ``crc`` (the next
        counter, a bit of the CRC flipped), ``none`` (no frame this tick)."""
        if kind != "none":
            if kind == "repeat":
                counter = (self.counter - 1) & COUNTER_MASK
            else:
                counter = self.counter
                self.counter = (self.counter + 1) & COUNTER_MASK
            data = SENSORS.encode([0, 0, 1392, 2703, 0], counter)
            if kind == "crc":
                data[1] ^= 0x80
            self.rx.push(SENSORS.frame_id, bytes(data))
        self.rx.process(self.tick)
        self.tick += 1

    def run(self, kinds: list[str]) -> list[bool]:
        """Feed ``kinds``; returns ``invalid`` after each tick."""
        out = []
        for k in kinds:
            self.frame(k)
            out.append(self.box.invalid)
        return out


def _warm() -> Stream:
    s = Stream()
    s.run(["good"] * 5)
    assert (s.box.err_bucket, s.box.invalid, s.box.timed_out) == (0, False, False)
    return s


def test_the_stated_constants() -> None:
    """com.py's docstring states these numbers; the tests below measure them."""
    assert (E2E_ERR_INC, E2E_ERR_DEC, E2E_ERR_LIMIT) == (3, 1, 30)
    assert 6 * E2E_ERR_INC < E2E_ERR_LIMIT  # the bench's crc-corrupt:6 / counter-repeat:6
    assert LOST_CAP == 6


def test_an_isolated_error_never_invalidates() -> None:
    s = _warm()
    for kind in ("repeat", "crc"):
        assert not any(s.run([kind] + ["good"] * 3))
    # one rejection in every four frames (25 %, the break-even rate) for a long time
    assert not any(s.run((["repeat"] + ["good"] * 3) * 500))
    assert s.box.err_bucket <= E2E_ERR_INC
    assert s.box.e2e_state.n_repeated == 501


@pytest.mark.parametrize("kind", ["repeat", "crc"])
@pytest.mark.parametrize("n", range(1, 7))
def test_bursts_of_up_to_6_never_invalidate(kind: str, n: int) -> None:
    s = _warm()
    for _ in range(20):  # each burst followed by enough good frames to drain the bucket
        assert not any(s.run([kind] * n + ["good"] * (n * E2E_ERR_INC + 1)))
    assert s.box.invalidations == 0 and s.box.err_bucket == 0
    assert s.box.e2e_state.rejected() == 20 * n  # a CRC burst of <= LOST_CAP costs its own


def test_the_longest_bursts_that_pass_and_the_first_that_do_not() -> None:
    """Counter bursts of 9 pass, 10 invalidate; CRC bursts of 8 pass (the first good frame after
    a burst longer than LOST_CAP is one more rejection), 9 invalidate."""
    for kind, longest in (("repeat", 9), ("crc", 8)):
        s = _warm()
        assert not any(s.run([kind] * longest + ["good"] * 40)), kind
        s = _warm()
        assert any(s.run([kind] * (longest + 1) + ["good"])), kind


def test_every_second_frame_repeated_invalidates_28_ms_after_the_first_rejection() -> None:
    """The campaign's stream: every second sensor frame repeats the counter, so every other
    frame is accepted and the 10 ms timeout never fires. The bucket gains 2 per pair: invalid at
    the 15th rejection, the 29th frame of the pattern."""
    s = _warm()
    invalid = s.run(["repeat", "good"] * 40)
    first = invalid.index(True)
    assert first == 28  # 0-based: the 29th frame, 28 ms after the first rejected one
    assert (first + 2) // 2 == 15  # the 15th rejection
    assert all(invalid[first:])  # stays invalid while the pattern goes on
    assert not s.box.timed_out and s.box.fresh  # ... though accepted frames keep arriving
    assert s.box.invalidations == 1


def test_every_frame_rejected_invalidates_at_the_10th() -> None:
    s = _warm()
    invalid = s.run(["repeat"] * 12)
    assert invalid.index(True) == 9
    assert s.box.err_bucket == E2E_ERR_LIMIT  # saturates at the limit


def test_invalid_clears_only_after_the_bucket_has_drained() -> None:
    s = _warm()
    s.run(["repeat", "good"] * 40)
    assert s.box.invalid and s.box.err_bucket == E2E_ERR_LIMIT - E2E_ERR_DEC
    s.run(["repeat"])
    assert s.box.err_bucket == E2E_ERR_LIMIT
    drain = E2E_ERR_LIMIT // E2E_ERR_DEC
    assert s.run(["good"] * (drain - 1)) == [True] * (drain - 1)
    assert s.box.err_bucket == E2E_ERR_DEC
    assert s.run(["repeat"]) == [True]  # a rejection before the end: still invalid
    assert s.run(["good"] * (E2E_ERR_INC + 1)) == [True] * E2E_ERR_INC + [False]
    assert s.box.err_bucket == 0 and s.box.invalidations == 1
    assert not any(s.run(["good"] * 50))


def test_replays_every_second_frame_cost_only_themselves_and_still_invalidate() -> None:
    """Old frames replayed in between: each replay is a wrong sequence, but the genuine frame
    after it is still accepted (the receiver does not follow a lone out-of-sequence counter), so
    half the frames are rejected: the bucket gains 2 per tick and is full at the 15th."""
    s = _warm()
    old = [bytes(SENSORS.encode([0, 0, 1392, 2703, 0], c)) for c in range(256)]
    rng = random.Random(3)
    ticks = 0
    while not s.box.invalid and ticks < 40:  # per tick: a replay, then the genuine frame
        s.rx.push(SENSORS.frame_id, old[(s.counter + rng.randrange(10, 200)) & COUNTER_MASK])
        s.frame("good")
        ticks += 1
    assert s.box.invalid and ticks == 15, ticks
    st = s.box.e2e_state
    assert (st.n_ok, st.n_wrong_sequence, st.n_resync) == (5 + 15, 15, 0)
    assert s.rx.resyncs() == 0 and s.rx.conflicts() == 0


def test_the_bucket_and_the_timeout_are_separate() -> None:
    s = _warm()
    s.run(["repeat"] * 5)  # 15 in the bucket
    s.run(["none"] * 10)
    assert s.box.timed_out and not s.box.invalid and s.box.err_bucket == 5 * E2E_ERR_INC
    s.run(["good"])  # any counter is fine after a timeout
    assert not s.box.timed_out and s.box.err_bucket == 5 * E2E_ERR_INC - E2E_ERR_DEC


def test_filtered_frames_do_not_fill_the_bucket_and_counts_add_up() -> None:
    s = _warm()
    for _ in range(20):
        s.rx.push(SENSORS.frame_id, b"\x00" * 7)  # wrong length: the acceptance filter
    s.run(["good"])
    assert s.box.err_bucket == 0 and s.rx.filtered_length == 20
    s.run(["crc", "good", "repeat", "good"])
    aux = s.rx["PLANT_AUX"]
    s.rx.push(AUX.frame_id, b"\x00" * AUX.length)
    s.rx.process(s.tick)
    assert aux.err_bucket == E2E_ERR_INC and aux.e2e_state.n_bad_crc == 1
    assert s.rx.rejected() == 3 == s.rx.rejected_crc() + s.rx.rejected_counter()
    assert s.rx.invalidations() == 0


def test_bucket_helpers_saturate_within_u8() -> None:
    m = RxMessage(SENSORS.layout, SENSORS.e2e, 10)
    for _ in range(1000):
        e2e_error(m)
    assert (m.err_bucket, m.invalid, m.invalidations) == (E2E_ERR_LIMIT, True, 1)
    for _ in range(1000):
        e2e_good(m)
    assert (m.err_bucket, m.invalid) == (0, False)
