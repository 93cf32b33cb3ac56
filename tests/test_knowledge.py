"""The completeness radii of agentd.knowledge against the true positions of a swarm.

An oracle plays the lockstep exchange for a randomly moving swarm (steps bounded by the
max_step each tick carries, messages sometimes lost, queries answered by everyone in the
radius) and checks the claim the certificate rests on: every agent an agent does not
know at tick t is at least C_k away in its sector k. The supports are made up from the
true positions (half the distance to the nearest agent per sector, like a Voronoi cell);
the claim must hold whatever they are.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from viscover.agentd.knowledge import SECTORS, Knowledge, sector_of


def _supports(P: np.ndarray, i: int, cap: float) -> np.ndarray:
    b = np.full(SECTORS, cap)
    for j in range(len(P)):
        if j != i:
            rel = P[j] - P[i]
            k = sector_of(rel)
            b[k] = min(b[k], 0.5 * float(np.hypot(*rel)))
    # a cell's reach in a sector also depends on its neighbours' sectors
    return np.maximum(b, 0.5 * np.minimum(np.roll(b, 1), np.roll(b, -1)))


def _check_claim(know: Knowledge, P: np.ndarray, i: int) -> int:
    """Assert the completeness claim for agent i; returns how many unknowns it bounded."""
    checked = 0
    for j in range(len(P)):
        if j == i or j in know.current:
            continue
        rel = P[j] - P[i]
        d = float(np.hypot(*rel))
        c = float(know.completeness[sector_of(rel)])
        assert d >= c - 1e-9, f"agent {j} unknown to {i} at {d:.4f} < C = {c:.4f}"
        checked += 1
    return checked


@pytest.mark.parametrize("seed,loss,sensing_range", [(0, 0.0, None), (1, 0.1, None),
                                                     (2, 0.05, 2.5), (3, 0.2, None)])
def test_completeness_claim_holds_on_a_random_swarm(seed, loss, sensing_range):
    rng = np.random.default_rng(seed)
    n, ticks = 24, 60
    P = rng.uniform(0, 10, size=(n, 2))
    know = [Knowledge(sensing_range=sensing_range) for _ in range(n)]
    velocity = rng.normal(size=(n, 2))
    max_step = 0.0
    # a cell's reach is <= r; one that reaches the range circle needs everybody within 2r
    # known, which only a query at that very tick can give (nobody talks beyond 2r), so
    # keep these cells inside it to test the certificate's savings
    cap = 3.0 if sensing_range is None else min(3.0, 0.8 * sensing_range)
    queries = certified_ticks = bounded = 0
    for t in range(ticks):
        contacts = [know[i].begin_tick(t, P[i], max_step) for i in range(n)]
        if loss == 0.0:
            # the exchange rule is symmetric: i is j's contact iff j is i's
            for i in range(n):
                for j in contacts[i]:
                    assert i in contacts[j]
        for i in range(n):
            # i hears whoever sent to it (j sends to its own contacts), unless lost;
            # after a loss the two sides' partner lists may differ, as on a real bus
            for j in range(n):
                if i in contacts[j] and rng.random() >= loss:
                    know[i].record(j, P[j], know[j].announce, know[i].announce)
            know[i].settle()
            bounded += _check_claim(know[i], P, i)
            support = _supports(P, i, cap=cap)
            if know[i].certified(support):
                certified_ticks += 1
            else:
                radius = know[i].query_radius(support, max_step)
                for j in range(n):
                    if j != i and np.hypot(*(P[j] - P[i])) <= radius:
                        know[i].record(j, P[j], know[j].announce, know[i].announce)
                        # the replier learns the querier too (agentd's "learned" event)
                        know[j].record(i, P[i], know[i].announce, know[j].announce)
                know[i].after_query(radius)
                queries += 1
                bounded += _check_claim(know[i], P, i)
                assert know[i].certified(support)
        # move: bounded steps, the bound is what worldsim sends with the next tick
        velocity = 0.8 * velocity + 0.2 * rng.normal(size=(n, 2))
        speed = rng.uniform(0.02, 0.15)
        step = speed * velocity / np.maximum(1e-9, np.abs(velocity).max())
        for i in range(n):
            know[i].end_tick(_supports(P, i, cap=cap), float(np.hypot(*step[i])))
        P = np.clip(P + step, 0, 10)
        max_step = float(np.max(np.hypot(step[:, 0], step[:, 1])))
    assert bounded > 1000          # the claim was exercised on many unknown agents
    if loss <= 0.1:
        assert certified_ticks > queries  # and the certificate spares most queries


def test_ghost_bounds_only_the_sectors_its_disc_covers():
    know = Knowledge(sensing_range=None)
    know.begin_tick(0, (0.0, 0.0), 0.0)
    know.record(1, (3.0, 0.5), np.full(SECTORS, 0.5), np.full(SECTORS, 0.5))
    know.after_query(10.0)
    know.end_tick(np.full(SECTORS, 0.5), 0.1)
    know.begin_tick(1, (0.0, 0.0), 0.1)  # 1 is 3 away, beyond both announcements
    assert 1 not in know.contacts
    c = know.completeness
    # the ghost sits at angle ~0.165 rad, radius 0.1: sector 0 only
    assert c[0] == pytest.approx(math.hypot(3.0, 0.5) - 0.1)
    assert np.all(c[1:] == pytest.approx(10.0 - 0.2))
    # heard again: the ghost goes
    know.record(1, (3.0, 0.5), np.full(SECTORS, 0.5), np.full(SECTORS, 0.5))
    assert np.all(know.completeness == pytest.approx(10.0 - 0.2))


def test_a_query_that_misses_a_ghost_bounds_everything_by_its_radius():
    know = Knowledge(sensing_range=None)
    know.begin_tick(0, (0.0, 0.0), 0.0)
    know.record(1, (2.0, 0.0), np.zeros(SECTORS), np.zeros(SECTORS))
    know.after_query(10.0)
    know.end_tick(np.full(SECTORS, 0.2), 0.0)
    know.begin_tick(1, (0.0, 0.0), 0.05)
    assert 1 in know.ghosts
    know.after_query(3.0)  # 1 did not answer: it is beyond 3, and so is everyone unknown
    assert not know.ghosts
    assert np.all(know.completeness == pytest.approx(3.0))


def test_a_forgotten_partner_still_bounds_the_certificate_until_a_query():
    # a departure may be false (the router link flapped): the agent may still be there
    know = Knowledge(sensing_range=None)
    know.begin_tick(0, (0.0, 0.0), 0.0)
    know.record(1, (1.0, 0.0), np.full(SECTORS, 3.0), np.full(SECTORS, 3.0))
    know.after_query(10.0)
    know.forget(1)
    assert not know.certified(np.full(SECTORS, 2.0))  # 1 is 1 away, inside 2 * 2
    assert know.certified(np.full(SECTORS, 0.5))      # a cell within 0.5 it cannot change
    know.end_tick(np.full(SECTORS, 2.0), 0.1)
    know.begin_tick(1, (0.0, 0.0), 0.1)
    assert 1 not in know.contacts
    assert know.completeness[0] == pytest.approx(1.0 - 0.1)
    know.after_query(4.0)  # it did not answer: gone for good
    assert know.certified(np.full(SECTORS, 2.0))
