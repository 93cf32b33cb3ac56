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
  tick t. After a discovery query of radius R, C_k = R. Otherwise
  ``C_k(t) = min over k' in {k-1, k, k+1} of min(C_k'(t-1), A_k'(t-1), cap) - 2 s``:
  a non-partner was beyond those radii at t-1, moved at most s (and we at most s), and
  as long as 2s < 0.7 * min C its direction changed by less than one sector (otherwise
  the minimum over all sectors is taken).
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
        self.announce = np.zeros(SECTORS)       # A_k carried by this tick's messages
        self._announce_prev = np.zeros(SECTORS)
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
        cap = self._cap(max_step)
        contacts = []
        if self._position_prev is not None:
            for k, prt in self.previous.items():
                d = float(np.hypot(*(prt.position - self._position_prev)))
                if d <= min(self.pair_radius(self._position_prev, prt.position,
                                             prt.ann_mine, prt.ann_theirs), cap):
                    contacts.append(k)
        base = np.minimum(np.minimum(self.completeness, self._announce_prev), cap)
        if 2.0 * max_step < 0.7 * float(base.min()):
            spread = np.minimum(base, np.minimum(np.roll(base, 1), np.roll(base, -1)))
        else:
            spread = np.full(SECTORS, float(base.min()))
        self.completeness = np.maximum(0.0, spread - 2.0 * max_step)
        self.current = {}
        return sorted(contacts)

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

    def forget(self, peer: int) -> None:
        self.previous.pop(peer, None)
        self.current.pop(peer, None)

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
        """Everybody within ``radius`` is known now (on top of what was known)."""
        self.completeness = np.maximum(self.completeness, float(radius))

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
        self._announce_prev = self.announce
        self.announce = nxt
        self._position_prev = self.position
        self.closed_tick = self.tick
