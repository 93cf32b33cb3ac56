"""The knowledge of agentd.knowledge against the true positions of a swarm, and the
support-function bound it rests on against dense sampling.

An oracle plays the lockstep exchange for a randomly moving swarm (steps bounded by the
max_step each tick carries, messages sometimes lost, queries answered by everyone in the
radius) and checks the claim the certificate rests on: every agent an agent does not
know at tick t is at least completeness_at(direction) away. The cells are the true
Voronoi cells of the swarm (clipped to a disc); the claim must hold whatever they are.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from viscover.agentd.knowledge import (DIRECTIONS, Knowledge, support_bound,
                                       support_bound_max, support_samples_from)


def _cell(P: np.ndarray, i: int, cap: float) -> tuple[np.ndarray, float]:
    """Support samples and rho of agent i's Voronoi cell within distance ``cap``."""
    th = np.linspace(0, 2 * math.pi, 64, endpoint=False)
    ring = np.stack([cap * np.cos(th), cap * np.sin(th)], 1)
    for j in range(len(P)):
        if j == i:
            continue
        rel = P[j] - P[i]
        s = ring @ rel - 0.5 * float(rel @ rel)
        inside = s <= 0
        if inside.all():
            continue
        out = []
        for k in range(len(ring)):
            a, b = ring[k], ring[(k + 1) % len(ring)]
            sa, sb = s[k], s[(k + 1) % len(ring)]
            if sa <= 0:
                out.append(a)
            if (sa <= 0) != (sb <= 0):
                out.append(a + (sa / (sa - sb)) * (b - a))
        ring = np.asarray(out)
    return support_samples_from(ring), float(np.hypot(ring[:, 0], ring[:, 1]).max())


def _check_claim(know: Knowledge, P: np.ndarray, i: int) -> int:
    """Assert the completeness claim for agent i; returns how many unknowns it bounded."""
    checked = 0
    for j in range(len(P)):
        if j == i or j in know.current:
            continue
        rel = P[j] - P[i]
        d = float(np.hypot(*rel))
        c = know.completeness_at(rel)
        assert d >= c - 1e-9, f"agent {j} unknown to {i} at {d:.4f} < C = {c:.4f}"
        checked += 1
    return checked


@pytest.mark.parametrize("seed,loss,sensing_range", [(0, 0.0, None), (1, 0.1, None),
                                                     (2, 0.05, 2.5), (3, 0.2, None)])
@pytest.mark.integration  # a whole run, many steps: not in the fast subset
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
            support, rho = _cell(P, i, cap=cap)
            if know[i].certified(support, rho):
                certified_ticks += 1
            else:
                radius = know[i].query_radius(rho, max_step)
                for j in range(n):
                    if j != i and np.hypot(*(P[j] - P[i])) <= radius:
                        know[i].record(j, P[j], know[j].announce, know[i].announce)
                        # the replier learns the querier too (agentd's "learned" event)
                        know[j].record(i, P[i], know[i].announce, know[j].announce)
                know[i].after_query(radius)
                queries += 1
                bounded += _check_claim(know[i], P, i)
                assert know[i].certified(support, rho)
        # move: bounded steps, the bound is what worldsim sends with the next tick
        velocity = 0.8 * velocity + 0.2 * rng.normal(size=(n, 2))
        speed = rng.uniform(0.02, 0.15)
        step = speed * velocity / np.maximum(1e-9, np.abs(velocity).max())
        for i in range(n):
            know[i].end_tick(_cell(P, i, cap=cap)[0])
        P = np.clip(P + step, 0, 10)
        max_step = float(np.max(np.hypot(step[:, 0], step[:, 1])))
    assert bounded > 1000          # the claim was exercised on many unknown agents
    if loss <= 0.1:
        assert certified_ticks > queries  # and the certificate spares most queries


def test_a_ghost_bounds_only_the_directions_its_disc_spans():
    know = Knowledge(sensing_range=None)
    know.begin_tick(0, (0.0, 0.0), 0.0)
    know.record(1, (3.0, 0.5), np.full(DIRECTIONS, 0.5), np.full(DIRECTIONS, 0.5))
    know.after_query(10.0)
    know.end_tick(np.full(DIRECTIONS, 0.5))
    know.begin_tick(1, (0.0, 0.0), 0.1)  # 1 is 3 away: beyond both announced cells
    assert 1 not in know.contacts and 1 in know.ghosts
    lower = math.hypot(3.0, 0.5) - 0.1
    assert know.completeness_at((3.0, 0.5)) == pytest.approx(lower)
    assert know.completeness_at((0.0, 1.0)) == pytest.approx(10.0 - 0.2)
    assert know.completeness_at((-3.0, -0.5)) == pytest.approx(10.0 - 0.2)
    # a cell reaching 1 the ghost's way is certified; one reaching 1.6 is not
    assert know.certified(np.full(DIRECTIONS, 1.0), 1.0)
    assert not know.certified(np.full(DIRECTIONS, 1.6), 1.6)
    # heard again: the ghost goes
    know.record(1, (3.0, 0.5), np.full(DIRECTIONS, 0.5), np.full(DIRECTIONS, 0.5))
    assert 1 not in know.ghosts


def test_a_query_that_misses_a_ghost_bounds_everything_by_its_radius():
    know = Knowledge(sensing_range=None)
    know.begin_tick(0, (0.0, 0.0), 0.0)
    know.record(1, (2.0, 0.0), np.zeros(DIRECTIONS), np.zeros(DIRECTIONS))
    know.after_query(10.0)
    know.end_tick(np.full(DIRECTIONS, 0.2))
    know.begin_tick(1, (0.0, 0.0), 0.05)
    assert 1 in know.ghosts
    know.after_query(3.0)  # 1 did not answer: it is beyond 3, and so is everyone unknown
    assert not know.ghosts
    assert know.vouched() == pytest.approx(3.0)


def test_a_forgotten_partner_still_bounds_the_certificate_until_a_query():
    # a departure may be false (the router link flapped): the agent may still be there
    know = Knowledge(sensing_range=None)
    know.begin_tick(0, (0.0, 0.0), 0.0)
    know.record(1, (1.0, 0.0), np.full(DIRECTIONS, 3.0), np.full(DIRECTIONS, 3.0))
    know.after_query(10.0)
    know.forget(1)
    assert not know.certified(np.full(DIRECTIONS, 2.0), 2.0)  # 1 is 1 away, inside 2 * 2
    assert know.certified(np.full(DIRECTIONS, 0.45), 0.45)    # a cell it cannot change
    know.end_tick(np.full(DIRECTIONS, 2.0))
    know.begin_tick(1, (0.0, 0.0), 0.1)
    assert 1 not in know.contacts
    assert know.completeness_at((1.0, 0.0)) == pytest.approx(1.0 - 0.1)
    know.after_query(4.0)  # it did not answer: gone for good
    assert know.certified(np.full(DIRECTIONS, 2.0), 2.0)


def test_the_exchange_rule_is_symmetric_and_respects_2r():
    rng = np.random.default_rng(7)
    know = Knowledge(sensing_range=3.0)
    for _ in range(2000):
        a, b = rng.uniform(0, 10, 2), rng.uniform(0, 10, 2)
        ha, hb = rng.uniform(0, 3, DIRECTIONS), rng.uniform(0, 3, DIRECTIONS)
        s1, s2 = rng.uniform(0, 0.3, 2)
        ab = know.pair_needed(a, b, ha, hb, s1, s2)
        assert ab == know.pair_needed(b, a, hb, ha, s1, s2)
        if ab:
            assert np.hypot(*(a - b)) <= 2 * 3.0 - 2 * s2 + 1e-12


_star = st.lists(st.tuples(st.floats(0.05, 5.0), st.floats(0.0, 1.0)), min_size=3, max_size=20)


def _polygon(spec):
    """A star-shaped polygon around the origin from (radius, angle share) pairs."""
    rad = np.array([r for r, _ in spec])
    ang = np.cumsum([0.01 + a for _, a in spec])
    ang = ang / ang[-1] * 2 * math.pi
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)


@settings(max_examples=200, deadline=None)
@given(_star, st.floats(0, 2 * math.pi), st.floats(0, 1.5))
def test_the_support_bound_is_an_upper_bound_exact_at_the_samples(spec, theta, width):
    pts = _polygon(spec)
    ang = np.sort(np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2 * math.pi))
    assume(np.diff(np.append(ang, ang[0] + 2 * math.pi)).max() < math.pi - 1e-6)  # holds p
    h = support_samples_from(pts)
    # exact at the sample directions (the support function of a polygon is at a vertex)
    for k in range(DIRECTIONS):
        u = np.array([math.cos(2 * math.pi * k / DIRECTIONS), math.sin(2 * math.pi * k / DIRECTIONS)])
        assert h[k] == pytest.approx(float((pts @ u).max()), abs=1e-12)
    # above the true support function everywhere, and at most 1/cos(pi/K) above its max
    true = lambda t: float((pts @ np.array([math.cos(t), math.sin(t)])).max())  # noqa: E731
    assert support_bound(h, theta) >= true(theta) - 1e-9
    grid = np.linspace(theta, theta + width, 200)
    peak = support_bound_max(h, theta, theta + width)
    assert peak >= max(support_bound(h, t) for t in grid) - 1e-9
    assert peak >= max(true(t) for t in grid) - 1e-9
    assert peak <= max(np.hypot(pts[:, 0], pts[:, 1])) / math.cos(math.pi / DIRECTIONS) + 1e-9


def test_support_samples_of_a_range_arc_reach_the_range():
    # a quarter disc of radius 2: the directions in its arc reach 2, the others less
    pts = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    h = support_samples_from(pts, arcs=[(0.0, math.pi / 2)], radius=2.0)
    k_in = [k for k in range(DIRECTIONS) if 0 <= 2 * math.pi * k / DIRECTIONS <= math.pi / 2]
    assert np.all(h[k_in] == 2.0)
    assert h[DIRECTIONS // 2] == pytest.approx(0.0, abs=1e-12)
