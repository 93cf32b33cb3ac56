"""The client's link to its router, which zenoh-python reports only when asked.

Measured with zenoh 1.10: when the router goes (killed, or the link cut for longer than
the lease), the session deletes every remote liveliness token locally at once. Whether
``session.info.routers_zid()`` is already empty when such a DELETE reaches a callback is
a race (seen both ways), so a DELETE cannot be judged on arrival. :class:`Departures`
holds it until :class:`RouterWatch` has seen the link up *after* it (then the agent
really left) or down (then it was the link, and nobody left). A restarted router has a
new id; after a cut-off link it is the same one. (So a router configuration must not
pin ``id``: a restarted router would look like a cut-off link, and every agent would
rejoin as a newcomer - safe, but a needless restart of the run's knowledge.)
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Hashable

import zenoh

__all__ = ["router_zid", "RouterWatch", "Departures"]


def router_zid(session: zenoh.Session) -> str | None:
    """The id of the router this client is connected to, or None."""
    try:
        zids = [str(z) for z in session.info.routers_zid()]
    except (zenoh.ZError, RuntimeError):  # the session is closing ("already borrowed")
        return None
    return zids[0] if zids else None


class RouterWatch(threading.Thread):
    """Polls the router link every ``period`` seconds; calls ``on_change(zid or None)``.

    ``last_up_at`` / ``last_down_at``: monotonic times of the latest polls that found a
    router / found none."""

    def __init__(self, session: zenoh.Session, on_change: Callable[[str | None], None],
                 stop: threading.Event, period: float = 0.05):
        super().__init__(name="router-watch", daemon=True)
        self.session = session
        self.on_change = on_change
        self.stop_event = stop
        self.period = period
        self.initial = router_zid(session)
        self.last_up_at = time.monotonic() if self.initial else -1.0
        self.last_down_at = -1.0 if self.initial else time.monotonic()

    def run(self) -> None:
        last = self.initial
        while not self.stop_event.wait(self.period):
            try:
                now = [str(z) for z in self.session.info.routers_zid()]
            except (zenoh.ZError, RuntimeError):
                continue  # closing, or busy: ask again next period
            zid = now[0] if now else None
            if zid is not None and last is not None and zid != last:
                # a router restarted between two polls: it was down, even if no poll saw it
                self.last_down_at = time.monotonic()
                self.on_change(None)
                last = None
            if zid is None:
                self.last_down_at = time.monotonic()
            else:
                self.last_up_at = time.monotonic()
            if zid != last:
                self.on_change(zid)
                last = zid

    def up_for(self) -> float:
        """Seconds the router has been up without a break (0 while it is down)."""
        if self.last_down_at >= self.last_up_at:
            return 0.0
        if self.last_down_at < 0:
            return math.inf
        return time.monotonic() - self.last_down_at

    def steady(self, since: float, settle: float = 0.15) -> bool:
        """No poll since ``since - settle`` found the router missing: what was asked of
        the bus since then (a liveliness query, say) went through one unbroken link."""
        return self.last_down_at < since - settle

    def tokens(self, key_exprs, *, min_up: float, timeout: float = 2.0) -> set[str] | None:
        """The liveliness tokens under ``key_exprs``, asked through a link that has been
        up ``min_up`` seconds and stayed unbroken throughout; None otherwise (a query
        through a broken link answers nobody, at once, which reads as everybody gone)."""
        if self.up_for() < min_up:
            return None
        began = time.monotonic()
        there = set()
        for key in key_exprs:
            for reply in self.session.liveliness().get(key, timeout=timeout):
                if reply.ok is not None:
                    there.add(str(reply.ok.key_expr))
        return there if self.steady(began) else None


class Departures:
    """Liveliness DELETEs that become departures once the link is known to be up.

    A DELETE (stamped with its arrival time t in the callback) is a departure once a poll
    after t + settle found the router and no poll since t - settle found none; if one
    did, the router went around then and the DELETE was the link's. ``settle`` covers the
    race between a DELETE and the router list. An agent that really dies during an outage
    is found by the liveliness query the daemons make once the router is back.
    Used from the daemon's main loop only."""

    def __init__(self, watch: RouterWatch, settle: float = 0.15):
        self.watch = watch
        self.settle = settle
        self.pending: dict[Hashable, float] = {}

    def deleted(self, key: Hashable, at: float) -> None:
        self.pending.setdefault(key, at)

    def returned(self, key: Hashable) -> None:
        self.pending.pop(key, None)

    def confirmed(self) -> list:
        """Pending DELETEs that are departures now (the link's ones are discarded)."""
        up, down = self.watch.last_up_at, self.watch.last_down_at
        out = []
        for k, t in list(self.pending.items()):
            if down > t - self.settle:
                del self.pending[k]  # the router went around then: the link's DELETE
            elif up > t + self.settle:
                del self.pending[k]
                out.append(k)
        return out
