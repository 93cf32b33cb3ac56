"""What an agent knows about the others, and when that knowledge certifies its cell.

Pure bookkeeping (no I/O), shared by the lockstep and realtime loops of agentd.

Directions from an agent are split into K angular sectors. For its cell the agent
computes B_k, the largest reach of the cell's support function over sector k
(:func:`geometry.sector_support`): an agent at distance d in sector k can change the
cell only if d < 2 B_k. The agent announces ``A_k = 2 B_k (1 + margin) + 4 * step``
(capped at 2r with a sensing range) in its messages.

The rule (lockstep):

* Two agents that exchanged positions at tick t-1 (position messages or a discovery
  query) are *partners*: both know both positions at t-1 and both announcements. They
  exchange again at tick t iff ``d(t-1) <= max(A_I[sector of J], A_J[sector of I])``,
  capped at ``2r - 2s`` with a sensing range r, where s is the largest displacement of
  any agent from t-1 to t (worldsim sends it with the tick). Both sides evaluate the
  same numbers, so each knows whom to send to and whom to wait for; with the cap, two
  agents farther than 2r apart at tick t never exchange positions.
* The *completeness radii* C_k(t): every agent in sector k closer than C_k is known at
  tick t. They are the minimum of two bounds:

  - the *isotropic* bound D(t): after a discovery query of radius R, D = R (everybody
    within R is known); each tick D falls by 2 s (an unknown agent and we each moved at
    most s). D needs no direction, so it does not smear across sectors;
  - *ghosts*: an agent known at t-1 that is no partner at t (or whose message did not
    come) is remembered at its last position q with an uncertainty u, the sum of s since
    then. It is somewhere in the disc (q, u), so it bounds C_k only in the sectors that
    disc covers, by ``|q - p| - u``. A ghost is dropped when D alone is the stronger
    bound, when it is heard again, or at the next discovery query.

  With a sensing range r a cell that reaches the range circle in sector k needs
  everybody within 2r known; nobody talks beyond 2r, so only a query at that very tick
  certifies it, and such agents query every tick.

  (An earlier rule, ``C_k = min over k' in {k-1, k, k+1} of min(C_k', A_k') - 2 s``, was
  sound but smeared the smallest sector over all of them within a few ticks: 45 % of
  agent-ticks needed a query in a 16-agent run.)
* The cell is *certified* when ``2 B_k <= C_k`` for every sector (the adaptive-radius
  argument of Cortes et al. 2004, per direction). Otherwise the agent discovers with a
  spatially scoped query of radius ``R >= 2 max B_k`` and recomputes; adding agents only
  shrinks the cell, so one query suffices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Partner", "Knowledge", "SECTORS", "sector_of"]

SECTORS = 8
_WIDTH = 2.0 * math.pi / SECTORS


def sector_of(vec) -> int:
    """Index of the angular sector holding direction ``vec``."""
    ang = math.atan2(vec[1], vec[0]) % (2.0 * math.pi)
    return min(int(ang / _WIDTH), SECTORS - 1)


@dataclass
class Partner:
    position: np.ndarray
    ann_theirs: np.ndarray
    ann_mine: np.ndarray


def _vec(a) -> np.ndarray:
    v = np.asarray(a, dtype=float).reshape(-1)
    if v.size == 1:
        return np.full(SECTORS, float(v[0]))
    return v


class Knowledge:
    """Partners, announcements and completeness radii of one agent."""

    def __init__(self, *, sensing_range: float | None, margin: float = 0.05,
                 query_slack: float = 0.25):
        self.sensing_range = sensing_range
        self.margin = margin
        self.query_slack = query_slack
        self.previous: dict[int, Partner] = {}
        self.current: dict[int, Partner] = {}
        self.completeness = np.zeros(SECTORS)   # C_k at the current tick
        self.isotropic = 0.0                    # D: everybody unknown is farther
        self.ghosts: dict[int, list] = {}       # id -> [last position, uncertainty]
        self.contacts: list[int] = []
        self._max_step = 0.0
        self.announce = np.zeros(SECTORS)       # A_k carried by this tick's messages
        self._position_prev: np.ndarray | None = None
        self.position: np.ndarray | None = None
        self.tick: int | None = None
        self.closed_tick: int | None = None

    def _cap(self, step: float) -> float:
        if self.sensing_range is None:
            return math.inf
        return 2.0 * self.sensing_range - 2.0 * step

    def pair_radius(self, me, them, ann_mine, ann_theirs) -> float:
        """The symmetric exchange radius of a pair (both sides compute the same value)."""
        rel = np.asarray(them, float) - np.asarray(me, float)
        return max(float(ann_mine[sector_of(rel)]), float(ann_theirs[sector_of(-rel)]))

    def begin_tick(self, tick: int, position, max_step: float) -> list[int]:
        """Start tick ``tick`` at ``position``; returns the contacts (sorted ids)."""
        self.tick = tick
        self.position = np.asarray(position, dtype=float)
        self._max_step = float(max_step)
        cap = self._cap(max_step)
        contacts = []
        if self._position_prev is not None:
            for k, prt in self.previous.items():
                d = float(np.hypot(*(prt.position - self._position_prev)))
                if d <= min(self.pair_radius(self._position_prev, prt.position,
                                             prt.ann_mine, prt.ann_theirs), cap):
                    contacts.append(k)
        self.isotropic = max(0.0, self.isotropic - 2.0 * max_step)
        for g in self.ghosts.values():
            g[1] += max_step
        # known at t-1, no partner now: somewhere within max_step of where it was
        for k, prt in self.previous.items():
            if k not in contacts:
                self.ghosts[k] = [prt.position.copy(), float(max_step)]
        self.contacts = contacts
        self.current = {}
        self._refresh()
        return sorted(contacts)

    def _ghost_bound(self, q, u: float) -> tuple[float, np.ndarray]:
        """Lower bound on a ghost's distance, and the sectors its disc (q, u) covers."""
        rel = np.asarray(q, float) - self.position
        dist = float(np.hypot(rel[0], rel[1]))
        lower = dist - u
        if u >= dist or lower <= 0.0:
            return max(lower, 0.0), np.ones(SECTORS, bool)
        half = math.asin(min(1.0, u / dist)) + 1e-12
        mid = math.atan2(rel[1], rel[0])
        covered = np.zeros(SECTORS, bool)
        a0 = (mid - half) % (2.0 * math.pi)
        span = 2.0 * half
        k0 = min(int(a0 / _WIDTH), SECTORS - 1)
        # sectors from the one holding the start angle through the end angle
        n = int(math.floor((a0 - k0 * _WIDTH + span) / _WIDTH)) + 1
        for j in range(min(n, SECTORS)):
            covered[(k0 + j) % SECTORS] = True
        return lower, covered

    def _refresh(self) -> None:
        """C_k from the isotropic bound and the ghosts; drop ghosts D already implies."""
        c = np.full(SECTORS, self.isotropic)
        for k in list(self.ghosts):
            q, u = self.ghosts[k]
            lower, covered = self._ghost_bound(q, u)
            if lower >= self.isotropic or k in self.current:
                del self.ghosts[k]
                continue
            c[covered] = np.minimum(c[covered], lower)
        self.completeness = c

    def settle(self) -> None:
        """The exchange of this tick is over: contacts not heard from become ghosts.

        Called before the certificate is checked; until then C counts on every contact."""
        for k in self.contacts:
            if k not in self.current and k not in self.ghosts and k in self.previous:
                self.ghosts[k] = [self.previous[k].position.copy(), self._max_step]
        self._refresh()

    def reset(self) -> None:
        """Distrust everything not heard this tick (an agent joined somewhere)."""
        self.isotropic = 0.0
        self.ghosts.clear()
        self.completeness = np.zeros(SECTORS)

    def record(self, peer: int, position, ann_theirs, ann_mine, *, tick: int | None = None) -> None:
        """An exchange with ``peer`` (values merge by max within a tick).

        ``tick`` may name the tick just closed (a discovery query that reached us after
        we finished it); the record then goes to that tick's partners.
        """
        table = self.previous if (tick is not None and tick == self.closed_tick) else self.current
        pos = np.asarray(position, dtype=float)
        theirs, mine = _vec(ann_theirs), _vec(ann_mine)
        old = table.get(peer)
        if old is None:
            table[peer] = Partner(pos, theirs, mine)
        else:
            old.position = pos
            old.ann_theirs = np.maximum(old.ann_theirs, theirs)
            old.ann_mine = np.maximum(old.ann_mine, mine)
        if table is self.current and peer in self.ghosts:
            del self.ghosts[peer]
            if self.position is not None:
                self._refresh()

    def forget(self, peer: int) -> None:
        """``peer`` left (its liveliness token went): no partner any more, but a ghost.

        A departure can be false (a link that flapped, a router restart judged wrong);
        the certificate must then still account for the agent, so it stays where it was
        last known until a query or the isotropic bound rules it out. A peer that really
        left costs one discovery query, which it does not answer."""
        now = self.current.pop(peer, None)
        before = self.previous.pop(peer, None)
        if peer not in self.ghosts:
            if now is not None:
                self.ghosts[peer] = [now.position.copy(), 0.0]
            elif before is not None:
                self.ghosts[peer] = [before.position.copy(), self._max_step]
        if self.position is not None:
            self._refresh()

    def certified(self, support) -> bool:
        # 1e-12: support points computed on the range circle may exceed r by an ulp
        return bool(np.all(2.0 * np.asarray(support) <= self.completeness * (1 + 1e-12)))

    def query_radius(self, support, max_step: float) -> float:
        """Radius of a discovery query that certifies the cell (with slack)."""
        need = 2.0 * float(np.max(support))
        r = need * (1.0 + self.query_slack) + 8.0 * max_step
        if self.sensing_range is not None:
            r = min(r, 2.0 * self.sensing_range)
        return max(r, need)

    def after_query(self, radius: float) -> None:
        """Everybody within ``radius`` is known now (on top of what was known).

        A ghost whose disc reaches inside ``radius`` and that did not answer is beyond
        ``radius``; with no position for it any more, D can claim no more than that."""
        radius = float(radius)
        inside = [k for k, (q, u) in self.ghosts.items()
                  if self._ghost_bound(q, u)[0] < radius]
        for k in inside:
            del self.ghosts[k]
        if inside and self.isotropic > radius:
            self.isotropic = radius
        else:
            self.isotropic = max(self.isotropic, radius)
        self._refresh()

    def end_tick(self, support, step_length: float) -> None:
        """Close the tick: partners become the previous tick's, A for the next tick."""
        raw = 2.0 * np.asarray(support, float) * (1.0 + self.margin) + 3.0 * step_length
        # widen each sector to its neighbours' needs: an agent can drift one sector per
        # tick, so completeness is a min over adjacent sectors (see begin_tick)
        nxt = np.maximum(raw, np.maximum(np.roll(raw, 1), np.roll(raw, -1)))
        if self.sensing_range is not None:
            nxt = np.minimum(nxt, 2.0 * self.sensing_range)
        self.previous = self.current
        self.current = {}
        self.announce = nxt
        self._position_prev = self.position
        self.closed_tick = self.tick
