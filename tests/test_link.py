"""bus.link: the router link as polled by RouterWatch, and DELETEs judged by Departures
(a fake session stands in for zenoh: no network)."""

import contextlib
import threading
import time

from viscover.bus.link import Departures, RouterWatch


class _Info:
    def __init__(self):
        self.zids = ["A"]

    def routers_zid(self):
        return list(self.zids)


class _Session:
    def __init__(self):
        self.info = _Info()


def _wait(cond, timeout=5.0):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.005)


@contextlib.contextmanager
def _watch(session, changes):
    """A running RouterWatch polling every 10 ms; stopped and joined on exit."""
    stop = threading.Event()
    w = RouterWatch(session, changes.append, stop, period=0.01)
    w.start()
    try:
        yield w
    finally:
        stop.set()
        w.join(timeout=2)


def test_a_router_restarted_between_two_polls_counts_as_an_outage():
    s, changes = _Session(), []
    with _watch(s, changes) as w:
        deps = Departures(w, settle=0.02)
        _wait(lambda: w.last_up_at > 0)
        t = time.monotonic()
        deps.deleted(7, t)          # the link's DELETE of agent 7's token...
        s.info.zids = ["B"]         # ...and the router is a new one at the next poll
        _wait(lambda: changes[-1:] == ["B"])
        assert changes == [None, "B"]
        _wait(lambda: w.last_up_at > t + 0.05)
        assert deps.confirmed() == []   # not a departure: the router went around then
        assert not deps.pending
        assert not w.steady(t)


def test_a_delete_with_the_link_up_throughout_is_a_departure():
    s, changes = _Session(), []
    with _watch(s, changes) as w:
        deps = Departures(w, settle=0.02)
        t = time.monotonic()
        deps.deleted(3, t)
        _wait(lambda: w.last_up_at > t + 0.05)
        assert deps.confirmed() == [3]
        assert w.steady(t)
        assert w.up_for() > 0.05
        assert changes == []


def test_up_for_is_zero_while_down_and_counts_from_the_return():
    s, changes = _Session(), []
    with _watch(s, changes) as w:
        s.info.zids = []
        _wait(lambda: changes == [None])
        _wait(lambda: w.last_down_at > w.last_up_at)
        assert w.up_for() == 0.0
        s.info.zids = ["A"]
        _wait(lambda: changes == [None, "A"])
        _wait(lambda: w.last_up_at > w.last_down_at)
        assert 0.0 < w.up_for() < 1.0
