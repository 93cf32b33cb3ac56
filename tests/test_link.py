"""bus.outage: the router link as a series of polls, and DELETEs judged by Departures.

Pure bookkeeping with time as an input: no network, no threads, no sleeping."""

import math

from viscover.bus.outage import SETTLE, Departures, LinkChange, LinkTracker


def test_a_router_restarted_between_two_polls_counts_as_an_outage():
    link = LinkTracker("A", 0.0)
    deps = Departures(link)
    deps.deleted(7, 1.0)                       # the link's DELETE of agent 7's token...
    assert link.poll("B", 1.05) is LinkChange.RESTARTED   # ...and a new router next poll
    assert link.poll("B", 1.0 + 3 * SETTLE) is None
    assert deps.confirmed() == []              # not a departure: the router went around then
    assert not deps.pending
    assert not link.steady(1.0)


def test_a_delete_with_the_link_up_throughout_is_a_departure():
    link = LinkTracker("A", 0.0)
    deps = Departures(link)
    deps.deleted(3, 1.0)
    link.poll("A", 1.0 + SETTLE / 2)
    assert deps.confirmed() == []              # no poll after t + settle yet: not judged
    assert deps.next_check() > 1.0 + SETTLE
    link.poll("A", 1.0 + 2 * SETTLE)
    assert deps.confirmed() == [3]
    assert link.steady(1.0) and link.up_for(2.0) == math.inf


def test_a_delete_then_the_router_going_is_the_links():
    link = LinkTracker("A", 0.0)
    deps = Departures(link)
    deps.deleted(3, 1.0)
    assert link.poll(None, 1.04) is LinkChange.DOWN
    assert link.poll("A", 2.0) is LinkChange.RETURNED   # the same router: we were cut off
    assert deps.confirmed() == []


def test_up_for_is_zero_while_down_and_counts_from_the_return():
    link = LinkTracker("A", 0.0)
    assert link.poll(None, 1.0) is LinkChange.DOWN
    assert link.up_for(1.5) == 0.0 and link.offline_for(1.5) == 0.5
    assert link.poll("A", 2.0) is LinkChange.RETURNED
    assert link.up_for(2.5) == 1.5 and link.offline_for(2.5) == 0.0


def test_routerless_links_are_always_up_and_deletes_are_departures_at_once():
    link = LinkTracker(None, 0.0, routerless=True)
    deps = Departures(link)
    assert link.up and link.up_for(0.0) == math.inf and link.poll(None, 1.0) is None
    deps.deleted(5, 0.0)
    assert deps.confirmed() == [5]
