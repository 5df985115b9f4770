"""What a receiver saw that only a second sender explains: the log of E2E conflicts.

A *conflict* (``canlayer.e2e``) is a CRC-valid frame with the counter of the last accepted frame
of its message but other content. The receiver cannot tell which of the two is genuine: its
sender's counter may be stuck, or a replayed or forged frame was accepted first and the genuine
one comes now. The bench knows what its plant sent, so it can tell; this log gives it what it
needs: per conflict the tick, the message, the counter and both CRC fields.

Not tick code: the node adapters poll it after a tick (ECU) or a frame (plant). Bounded: the
first ``CONFLICT_LOG_MAX`` entries are kept; the counts in the COM states stay exact.
"""

from __future__ import annotations

from canlayer.com import ComRx

CONFLICT_LOG_MAX = 64


class ConflictLog:
    """Entries ``{tick, message, id, counter, accepted_crc, conflicting_crc, n}`` (``n`` > 1:
    that many conflicts of the message since the last poll, the last one's CRC logged)."""

    def __init__(self, rx: ComRx) -> None:
        self.rx = rx
        self._seen = {m.layout.frame_id: 0 for m in rx.by_id.values()}
        self.entries: list[dict] = []

    def poll(self, tick: int) -> None:
        for m in self.rx.by_id.values():
            st = m.e2e_state
            fid = m.layout.frame_id
            n = st.n_conflict - self._seen[fid]
            if n:
                self._seen[fid] = st.n_conflict
                if len(self.entries) < CONFLICT_LOG_MAX:
                    self.entries.append({
                        "tick": tick, "message": m.layout.name, "id": fid,
                        "counter": st.last_counter, "accepted_crc": st.last_crc,
                        "conflicting_crc": st.conflict_crc, "n": n})
