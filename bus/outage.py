"""The router link and its outages: one set of rules and constants for every core.

Measured with zenoh 1.10: when the router goes (killed, or the link cut for longer than
the lease), a client session deletes every remote liveliness token locally at once, and
whether the router list is already empty when such a DELETE is seen is a race (seen both
ways). So a DELETE cannot be judged on arrival: :class:`Departures` holds it until the
link has been seen up *after* it (then the agent really left) or down around it (then it
was the link, and nobody left). A restarted router has a new id; after a cut-off link it
is the same one (so a router configuration must not pin ``id``: a restarted router would
look like a cut-off link, and every agent would rejoin as a newcomer).

Pure bookkeeping: the drivers poll the router (``session.info.routers_zid()``) and feed
the result as :class:`bus.events.LinkPoll` events, always right before a timer event, so
a check "was the link up after t + settle" always has a fresh poll to look at. The
in-memory bus has no router: its :class:`LinkTracker` is always up.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Hashable

__all__ = ["POLL_PERIOD", "SETTLE", "STEADY_LINK", "RESEND_AFTER", "RESEND_EVERY",
           "RECONCILE_AFTER", "RETRY_EVERY", "LinkChange", "LinkTracker", "Departures"]

#: Seconds between two polls of the router link by a driver's watcher thread.
POLL_PERIOD = 0.05
#: The race between a liveliness DELETE and the router list (seconds either side).
SETTLE = 0.15
#: Seconds the link must have been up before a discovery query or a liveliness
#: reconciliation: clients retry every 0.2-1 s after a restart, so by then the others
#: are back and their queryables and tokens are declared again.
STEADY_LINK = 2.0
#: Back on a restarted router: first resend of the open tick after this many seconds
#: (clients need a moment to redeclare), then every RESEND_EVERY until it completes.
RESEND_AFTER = 1.0
RESEND_EVERY = 2.0
#: After an outage, whoever has no liveliness token this many seconds after the link
#: came back is gone (asked through a link steady for STEADY_LINK).
RECONCILE_AFTER = 3.0
#: A reconciliation or discovery asked through a link that broke meanwhile is asked
#: again this many seconds later.
RETRY_EVERY = 0.5


class LinkChange(enum.Enum):
    """What a poll of the router link says happened."""

    DOWN = "down"            # no router any more
    RESTARTED = "restarted"  # a router again, with a new id: everybody was cut off
    RETURNED = "returned"    # the same router again: only this client was cut off


class LinkTracker:
    """The router link as seen by a series of polls.

    ``last_up_at`` / ``last_down_at``: the times of the latest polls that found a router
    / found none (-inf: never). ``routerless=True`` (the in-memory bus): always up.
    """

    def __init__(self, zid: str | None = None, now: float = 0.0, *, routerless: bool = False):
        self.routerless = routerless
        self.zid = zid
        self.known_zid = zid          # the router of the run before an outage
        self.last_up_at = now if (zid is not None or routerless) else -math.inf
        self.last_down_at = -math.inf if (zid is not None or routerless) else now
        self.offline_since: float | None = None if (zid is not None or routerless) else now

    @property
    def up(self) -> bool:
        return self.routerless or self.zid is not None

    def poll(self, zid: str | None, now: float) -> LinkChange | None:
        """Record a poll; returns the change it shows, if any."""
        if self.routerless:
            return None
        change = None
        if zid is not None and self.zid is not None and zid != self.zid:
            # a router restarted between two polls: it was down, even if no poll saw it
            self.last_down_at = now
            self.offline_since = now
            self.zid = None
        if zid is None:
            self.last_down_at = now
            if self.zid is not None:
                change = LinkChange.DOWN
                self.offline_since = now
        else:
            self.last_up_at = now
            if self.zid is None:
                change = (LinkChange.RETURNED if zid == self.known_zid else
                          LinkChange.RESTARTED)
                self.offline_since = None
            self.known_zid = zid
        self.zid = zid
        return change

    def up_for(self, now: float) -> float:
        """Seconds the router has been up without a break (0 while it is down)."""
        if self.routerless:
            return math.inf
        if self.zid is None or self.last_down_at >= self.last_up_at:
            return 0.0
        if self.last_down_at == -math.inf:
            return math.inf
        return now - self.last_down_at

    def steady(self, since: float) -> bool:
        """No poll since ``since - SETTLE`` found the router missing: what was asked of
        the bus since then went through one unbroken link."""
        return self.routerless or self.last_down_at < since - SETTLE

    def offline_for(self, now: float) -> float:
        """Seconds without a router (0 while linked)."""
        return 0.0 if self.offline_since is None else now - self.offline_since


class Departures:
    """Liveliness DELETEs that become departures once the link is known to be up.

    A DELETE seen at time t is a departure once a poll after ``t + SETTLE`` found the
    router and no poll since ``t - SETTLE`` found none; if one did, the router went
    around then and the DELETE was the link's. An agent that really dies during an
    outage is found by the reconciliation made once the router is back."""

    def __init__(self, link: LinkTracker):
        self.link = link
        self.pending: dict[Hashable, float] = {}

    def deleted(self, key: Hashable, at: float) -> None:
        self.pending.setdefault(key, at)

    def returned(self, key: Hashable) -> None:
        self.pending.pop(key, None)

    def next_check(self) -> float | None:
        """When a pending DELETE can next be judged (for the core's deadline)."""
        if not self.pending:
            return None
        return min(self.pending.values()) + SETTLE + 1e-6

    def confirmed(self) -> list:
        """Pending DELETEs that are departures now (the link's ones are discarded)."""
        if self.link.routerless:
            out = list(self.pending)
            self.pending.clear()
            return out
        up, down = self.link.last_up_at, self.link.last_down_at
        out = []
        for k, t in list(self.pending.items()):
            if down > t - SETTLE:
                del self.pending[k]  # the router went around then: the link's DELETE
            elif up > t + SETTLE:
                del self.pending[k]
                out.append(k)
        return out
