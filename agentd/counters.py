"""An agent's traffic counters: what it sent and received, per peer, as it reports them.

Position messages are counted per peer (sent and received, messages and bytes);
discovery queries, their replies and dropped messages in totals. The counters are
cumulative and go out as ``protocol.messages.Stats`` every ten ticks and on exit, so
they land in the MCAP, where ``viscover commload`` checks them against the raw traffic.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

from viscover.protocol import messages as m

__all__ = ["Counters"]


@dataclass
class Counters:
    per_peer: dict = field(default_factory=lambda: defaultdict(lambda: [0, 0, 0, 0]))
    sent_msgs: int = 0
    sent_bytes: int = 0
    recv_msgs: int = 0
    recv_bytes: int = 0
    queries: int = 0
    query_replies: int = 0
    dropped: int = 0
    extra_msgs: int = 0    # exact, lu: bisector pieces and views sent
    extra_bytes: int = 0
    uncertified_cells: int = 0   # cells computed that the agent's knowledge did not certify
    tick_timeouts: int = 0       # lockstep ticks that went on without a contact's position
    shrunk: int = 0              # uncertified commands shortened to what knowledge justifies
    held: int = 0                # uncertified commands that held still

    def sent(self, peer: int | None, nbytes: int, count: int = 1) -> None:
        self.sent_msgs += count
        self.sent_bytes += nbytes * count
        if peer is not None:
            c = self.per_peer[peer]
            c[0] += count
            c[1] += nbytes * count

    def received(self, peer: int | None, nbytes: int) -> None:
        self.recv_msgs += 1
        self.recv_bytes += nbytes
        if peer is not None:
            c = self.per_peer[peer]
            c[2] += 1
            c[3] += nbytes

    def extra(self, nbytes: int) -> None:
        self.sent_msgs += 1
        self.sent_bytes += nbytes
        self.extra_msgs += 1
        self.extra_bytes += nbytes

    def drop(self) -> None:
        self.dropped += 1

    def snapshot(self, sender: int, tick: int, stamp_ns: int, *,
                 unauthenticated: int = 0) -> m.Stats:
        """The counters as a Stats message; ``unauthenticated``: how many of the dropped
        messages had no valid tag (the codec counts them)."""
        return m.Stats(unauthenticated=unauthenticated,
            sender=sender, tick=tick, stamp_ns=stamp_ns, sent_msgs=self.sent_msgs,
            sent_bytes=self.sent_bytes, recv_msgs=self.recv_msgs, recv_bytes=self.recv_bytes,
            queries=self.queries, query_replies=self.query_replies, dropped=self.dropped,
            extra_msgs=self.extra_msgs, extra_bytes=self.extra_bytes,
            uncertified_cells=self.uncertified_cells, tick_timeouts=self.tick_timeouts,
            shrunk=self.shrunk, held=self.held,
            per_peer={str(k): m.PeerCount(sent_msgs=v[0], sent_bytes=v[1], recv_msgs=v[2],
                                          recv_bytes=v[3]) for k, v in sorted(self.per_peer.items())})
