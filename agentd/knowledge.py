"""What an agent knows about the others, and when that knowledge certifies its cell.

Pure bookkeeping (no I/O), used by the agent core in both modes.

**Who can change a cell.** An agent J at distance d in direction u from agent I cuts
I's cell C exactly when d < 2 h(u), where h(u) = max over x in C of (x - p_I) . u is the
cell's *support function* (J's bisector must come closer than the cell reaches that
way). So the set of agents that matter to I is given by h, one number per direction.

**What is announced.** Each agent announces the support function of its last cell as
K = 16 exact samples h_k = h(2 pi k / K). Between two samples the support function of
any set is bounded by the *wedge apex*: with u = a u_k + b u_k+1 (a, b >= 0),
h(u) <= a h_k + b h_k+1, the support function of the apex of the two half-planes
x . u_k <= h_k and x . u_k+1 <= h_k+1 (:func:`support_bound`). The bound is exact at the
samples and, for a disc, overshoots by 1/cos(pi/K) - 1 = 2 % at worst; it is computed
the same way, from the same numbers, by both agents of a pair.

**Whom to tell, whom to wait for (lockstep).** Two agents that exchanged positions at
tick t (position messages or a discovery) are *partners*: both know both positions at t
(q_I, q_J) and both announcements (the cells of t-1). They exchange again at t+1 iff::

    d - 2 s2  <=  2 (1 + MARGIN) max(H_I, H_J) + GROWTH (s1 + s2)     and     d <= 2 r - 2 s2

with d = |q_J - q_I|, s1 and s2 the largest step of any agent into t and into t+1 (worldsim
sends them with the ticks, so both sides know them), H_I the largest bound of I's
announced support over the directions in which J can lie at t+1 (seen from I, J moves by
at most 2 s2 relative to it: an angle of asin(2 s2 / d) either side), H_J the same for
J. By t+1 the pair comes closer by at most 2 s2, exactly; the announced cell is that of
t-1, and it can grow by t+1 (I moved, its bisectors moved, its visibility changed). That
growth has no useful bound (a corner uncovers a whole corridor), so the rule does not
pay for it in advance: MARGIN covers the usual few per cent, and when a cell grows more,
the partner that did not send becomes a ghost that fails the certificate below, and the
agent asks (one discovery query) instead of every pair paying a slack every tick.
Measured in-memory over 60 ticks (position messages per agent-tick / mean VLVC degree,
then discoveries per agent-tick) with GROWTH = 1 and 0: range-limited forest (r = 4)
1.44 / 0.41 and 1.26 / 0.45; forest 1.46 / 0.13 and 1.29 / 0.17; office 1.46 / 0.15
and 1.22 / 0.20; a 64-agent strip 1.08 / 0.10 and 1.04 / 0.11. (The rule before this
one, 8 sectors widened to their neighbours with a slack of 3 steps: 1.84 on the
range-limited forest.) Both sides evaluate the same numbers, so each knows whom to send
to and whom to wait for; with a range r nobody farther than 2r apart at t+1 ever
exchanges. This is the Cortes et al. adaptive radius, per direction and with the slack
taken from the actual steps instead of one radius for everyone.

**Completeness.** After the exchange, the agent's unknowns are bounded in two ways:

* the *isotropic* bound D: after a discovery query of radius R, D = R (everybody within
  R is known); each tick D falls by 2 s (an unknown agent and we each moved at most s);
* *ghosts*: an agent known at t that is no partner at t+1 (or whose message did not come)
  is somewhere in the disc (q, u), q its last position, u the sum of s since then.

**Certification.** The cell is certified when 2 rho <= D (rho: the cell's farthest point)
and every ghost's disc lies outside the region d < 2 h(u) in the directions it spans
(checked with the bound above). Otherwise the agent discovers with a spatially scoped
query of radius R >= 2 rho and recomputes; adding agents only shrinks the cell, so one
query suffices. A partner that is no contact any more satisfies the ghost test by
construction, unless its cell grew faster than the margins allow; then the agent asks.

With a sensing range r a cell that reaches the range circle needs everybody within 2r
known; nobody talks beyond 2r, so only a query at that very tick certifies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["Partner", "Knowledge", "Support", "DIRECTIONS", "support_samples_from",
           "support_bound", "support_bound_max", "as_samples"]

#: Directions at which a cell's support function is sampled and announced.
DIRECTIONS = 16
_ALPHA = 2.0 * math.pi / DIRECTIONS
_SIN_ALPHA = math.sin(_ALPHA)
_THETA = np.arange(DIRECTIONS) * _ALPHA
_U = np.stack([np.cos(_THETA), np.sin(_THETA)], axis=1)
_TWO_PI = 2.0 * math.pi
#: Relative slack of the exchange rule (vertices moving faster than their lines).
MARGIN = 0.05
#: Slack of the exchange rule per unit of step (s1 + s2) for the cells' growth (see above).
GROWTH = 0.0


def support_samples_from(points: np.ndarray, arcs=(), radius: float = 0.0) -> np.ndarray:
    """Exact support samples h_k of a region given by its boundary points (relative to
    the agent) and range arcs (start, end angle) of ``radius``: the support function of a
    polygon is attained at a vertex, and an arc spanning direction u reaches ``radius``."""
    h = np.zeros(DIRECTIONS)
    if len(points):
        h = np.maximum(h, (np.asarray(points, float) @ _U.T).max(axis=0))
    for t1, t2 in arcs:
        lo, hi = min(t1, t2), max(t1, t2)
        rel = np.mod(_THETA - lo, _TWO_PI)
        h[rel <= (hi - lo)] = max(radius, 0.0)
    return h


def as_samples(values) -> np.ndarray:
    """An announcement as K samples; anything else (a single radius, another K) is
    taken as a disc of its largest value, which can only overstate the cell."""
    v = np.asarray(values, dtype=float).reshape(-1)
    if v.size == DIRECTIONS:
        return v
    return np.full(DIRECTIONS, float(v.max()) if v.size else 0.0)


_SIN_A, _COS_A = np.sin(_THETA), np.cos(_THETA)
_SIN_B, _COS_B = np.sin(_THETA + _ALPHA), np.cos(_THETA + _ALPHA)
_NEXT = (np.arange(DIRECTIONS) + 1) % DIRECTIONS
# apex of the support lines k and k+1: ax = (h_k sin b_k - h_k+1 sin a_k) / sin(alpha),
# ay = (h_k+1 cos a_k - h_k cos b_k) / sin(alpha), as one (2K, K) matrix (a swarm builds
# thousands of these a tick: one matmul instead of a dozen small array operations)
_APEX = np.zeros((2 * DIRECTIONS, DIRECTIONS))
_k = np.arange(DIRECTIONS)
_APEX[_k, _k] = _SIN_B / _SIN_ALPHA
_APEX[_k, _NEXT] = -_SIN_A / _SIN_ALPHA
_APEX[DIRECTIONS + _k, _NEXT] = _COS_A / _SIN_ALPHA
_APEX[DIRECTIONS + _k, _k] = -_COS_B / _SIN_ALPHA
del _k


class Support:
    """An announcement: support samples with the wedge apexes between them, computed
    once (a pair is evaluated every tick against the same announcement). One small
    array: a swarm holds thousands of these."""

    __slots__ = ("tab", "hmax", "hmin")

    def __init__(self, samples):
        h = as_samples(samples)
        tab = np.empty((5, DIRECTIONS))
        tab[0] = h
        np.matmul(_APEX, h, out=tab[1:3].reshape(-1))   # the apexes, linear in h
        np.hypot(tab[1], tab[2], out=tab[3])
        np.arctan2(tab[2], tab[1], out=tab[4])
        np.mod(tab[4], _TWO_PI, out=tab[4])
        self.tab = tab
        self.hmax = float(tab[3].max())   # no bound anywhere exceeds this
        self.hmin = float(h.min())        # and none is below this (a + b >= 1 in a gap)

    @property
    def h(self) -> np.ndarray:
        return self.tab[0]

    def bound(self, theta: float) -> float:
        theta %= _TWO_PI
        k = min(int(theta / _ALPHA), DIRECTIONS - 1)
        return float(self.tab[1, k]) * math.cos(theta) + float(self.tab[2, k]) * math.sin(theta)

    def bound_max(self, theta0: float, theta1: float) -> float:
        if theta1 - theta0 >= _TWO_PI:
            return self.hmax
        best = max(self.bound(theta0), self.bound(theta1))
        start = theta0 % _TWO_PI
        end = start + (theta1 - theta0)
        k = int(start / _ALPHA)
        while k * _ALPHA < end:
            lo, hi = max(start, k * _ALPHA), min(end, (k + 1) * _ALPHA)
            j = k % DIRECTIONS
            phi = float(self.tab[4, j])
            # the apex's own direction, if it lies in this piece, is where the bound peaks
            if lo <= phi <= hi or lo <= phi + _TWO_PI <= hi or lo <= phi - _TWO_PI <= hi:
                best = max(best, float(self.tab[3, j]))
            k += 1
        return best


@lru_cache(maxsize=8192)
def _support_of(values: tuple) -> Support:
    return Support(values)


def support_of(values) -> Support:
    """The Support of an announcement, built once per distinct announcement (they are
    immutable; a tick's announcement reaches all its partners, which in one process -
    the in-memory transport - then share it)."""
    if isinstance(values, Support):
        return values
    if isinstance(values, np.ndarray):
        return _support_of(tuple(values.reshape(-1).tolist()))
    return _support_of(tuple(values))  # a list of floats, as the wire model gives it


def support_bound(h, theta: float) -> float:
    """An upper bound of the support function at angle ``theta`` from its samples."""
    return Support(h).bound(theta)


def support_bound_max(h, theta0: float, theta1: float) -> float:
    """The largest value of :func:`support_bound` over the angles [theta0, theta1]."""
    return Support(h).bound_max(theta0, theta1)


@dataclass
class Partner:
    position: np.ndarray
    ann_theirs: Support
    ann_mine: Support


class Knowledge:
    """Partners, announcements, the isotropic bound and the ghosts of one agent."""

    def __init__(self, *, sensing_range: float | None, margin: float = MARGIN,
                 query_slack: float = 0.25):
        self.sensing_range = sensing_range
        self.margin = margin
        self.query_slack = query_slack
        self.previous: dict[int, Partner] = {}
        self.current: dict[int, Partner] = {}
        self.isotropic = 0.0                    # D: everybody unknown is farther
        self.ghosts: dict[int, list] = {}       # id -> [last position, uncertainty]
        self.contacts: list[int] = []
        self._max_step = 0.0                    # s into this tick
        self._step_before = 0.0                 # s into the previous tick
        self.announce = np.zeros(DIRECTIONS)    # support samples carried by this tick's messages
        self._announce_support = support_of(self.announce)
        self._position_prev: np.ndarray | None = None
        self.position: np.ndarray | None = None
        self._spans: dict = {}
        self.tick: int | None = None
        self.closed_tick: int | None = None

    # -- the exchange rule ------------------------------------------------------------------
    def _cap(self, step: float) -> float:
        if self.sensing_range is None:
            return math.inf
        return 2.0 * self.sensing_range - 2.0 * step

    def pair_needed(self, me, them, ann_mine, ann_theirs, s1: float, s2: float) -> bool:
        """The symmetric exchange rule of a pair (both sides compute the same value)."""
        mine, theirs = support_of(ann_mine), support_of(ann_theirs)
        dx, dy = float(them[0]) - float(me[0]), float(them[1]) - float(me[1])
        d = math.hypot(dx, dy)
        if d > self._cap(s2):
            return False
        reach = d - 2.0 * s2
        if reach <= 0.0:
            return True
        scale, slack = 2.0 * (1.0 + self.margin), GROWTH * (s1 + s2)
        # exact shortcuts: no bound exceeds hmax, none is below hmin
        if reach > scale * max(mine.hmax, theirs.hmax) + slack:
            return False
        if reach <= scale * max(mine.hmin, theirs.hmin) + slack:
            return True
        theta = math.atan2(dy, dx)
        half = math.asin(min(1.0, 2.0 * s2 / d))
        h = max(mine.bound_max(theta - half, theta + half),
                theirs.bound_max(theta + math.pi - half, theta + math.pi + half))
        return reach <= scale * h + slack

    def begin_tick(self, tick: int, position, max_step: float) -> list[int]:
        """Start tick ``tick`` at ``position``; returns the contacts (sorted ids)."""
        self.tick = tick
        self.position = np.asarray(position, dtype=float)
        self._spans = {}
        self._step_before = self._max_step
        self._max_step = float(max_step)
        s1, s2 = self._step_before, self._max_step
        contacts = []
        if self._position_prev is not None:
            for k, prt in self.previous.items():
                if self.pair_needed(self._position_prev, prt.position, prt.ann_mine,
                                    prt.ann_theirs, s1, s2):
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
        self._prune()
        return sorted(contacts)

    # -- ghosts and completeness ----------------------------------------------------------------
    def _ghost_span(self, q, u: float) -> tuple[float, float, float]:
        """Lower bound on a ghost's distance, and the angles its disc (q, u) spans
        (cached while this agent stays where it is: a tick asks it many times)."""
        key = (id(q), u)
        hit = self._spans.get(key)
        if hit is not None and hit[0] is q:
            return hit[1]
        out = self._ghost_span_uncached(q, u)
        self._spans[key] = (q, out)
        return out

    def _ghost_span_uncached(self, q, u: float) -> tuple[float, float, float]:
        rel = np.asarray(q, float) - self.position
        dist = float(math.hypot(rel[0], rel[1]))
        lower = dist - u
        if u >= dist or lower <= 0.0:
            return max(lower, 0.0), 0.0, _TWO_PI
        half = math.asin(min(1.0, u / dist)) + 1e-12
        mid = math.atan2(rel[1], rel[0])
        return lower, mid - half, mid + half

    def _prune(self) -> None:
        """Drop ghosts the isotropic bound already implies, and those heard again."""
        for k in list(self.ghosts):
            q, u = self.ghosts[k]
            if k in self.current or self._ghost_span(q, u)[0] >= self.isotropic:
                del self.ghosts[k]

    def completeness_at(self, rel) -> float:
        """Every agent unknown now in direction ``rel`` is at least this far."""
        theta = math.atan2(rel[1], rel[0])
        c = self.isotropic
        for q, u in self.ghosts.values():
            lower, a, b = self._ghost_span(q, u)
            if (b - a >= _TWO_PI) or ((theta - a) % _TWO_PI) <= (b - a):
                c = min(c, lower)
        return c

    def vouched(self) -> float:
        """A radius within which everybody is known now (in every direction)."""
        c = self.isotropic
        for q, u in self.ghosts.values():
            c = min(c, self._ghost_span(q, u)[0])
        return c

    def settle(self) -> None:
        """The exchange of this tick is over: contacts not heard from become ghosts.

        Called before the certificate is checked; until then the core counts on every
        contact."""
        for k in self.contacts:
            if k not in self.current and k not in self.ghosts and k in self.previous:
                self.ghosts[k] = [self.previous[k].position.copy(), self._max_step]
        self._prune()

    def reset(self) -> None:
        """Distrust everything not heard this tick (an agent joined somewhere)."""
        self.isotropic = 0.0
        self.ghosts.clear()

    def record(self, peer: int, position, ann_theirs, ann_mine=None, *,
               tick: int | None = None) -> None:
        """An exchange with ``peer`` (values merge by max within a tick). ``ann_mine``:
        what this agent announced to it (default: its announcement of this tick).

        ``tick`` may name the tick just closed (a discovery query that reached us after
        we finished it); the record then goes to that tick's partners.
        """
        table = self.previous if (tick is not None and tick == self.closed_tick) else self.current
        pos = np.asarray(position, dtype=float)
        theirs = support_of(ann_theirs)
        if ann_mine is None or ann_mine is self.announce:
            mine = self._announce_support  # what this agent announces this tick
        else:
            mine = support_of(ann_mine)
        old = table.get(peer)
        if old is None:
            table[peer] = Partner(pos, theirs, mine)
        else:
            old.position = pos
            if theirs is not old.ann_theirs:
                old.ann_theirs = support_of(np.maximum(old.ann_theirs.h, theirs.h))
            if mine is not old.ann_mine:
                old.ann_mine = support_of(np.maximum(old.ann_mine.h, mine.h))
        if table is self.current and peer in self.ghosts:
            del self.ghosts[peer]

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
            self._prune()

    # -- the certificate ---------------------------------------------------------------------------
    def certified(self, samples, rho: float) -> bool:
        """True when nobody unknown can change the cell whose support samples and
        farthest point are given (1e-12: points on the range circle may exceed r by an ulp)."""
        tol = 1.0 + 1e-12
        if 2.0 * rho > self.isotropic * tol:
            return False
        sup = None
        for q, u in self.ghosts.values():
            lower, a, b = self._ghost_span(q, u)
            sup = sup or support_of(samples)
            if 2.0 * sup.bound_max(a, b) > lower * tol:
                return False
        return True

    def query_radius(self, rho: float, max_step: float) -> float:
        """Radius of a discovery query that certifies a cell reaching ``rho`` (with slack)."""
        need = 2.0 * float(rho)
        r = need * (1.0 + self.query_slack) + 8.0 * max_step
        if self.sensing_range is not None:
            r = min(r, 2.0 * self.sensing_range)
        return max(r, need)

    def after_query(self, radius: float) -> None:
        """Everybody within ``radius`` is known now (on top of what was known).

        A ghost whose disc reaches inside ``radius`` and that did not answer is beyond
        ``radius``; with no position for it any more, D can claim no more than that."""
        radius = float(radius)
        inside = [k for k, (q, u) in self.ghosts.items() if self._ghost_span(q, u)[0] < radius]
        for k in inside:
            del self.ghosts[k]
        if inside and self.isotropic > radius:
            self.isotropic = radius
        else:
            self.isotropic = max(self.isotropic, radius)
        self._prune()

    def end_tick(self, samples) -> None:
        """Close the tick: partners become the previous tick's; announce this cell."""
        self.previous = self.current
        self.current = {}
        self.announce = as_samples(samples).copy()
        self._announce_support = support_of(self.announce)
        self._position_prev = self.position
        self.closed_tick = self.tick
