"""What an agent knows about the others, and when that knowledge certifies its cell.

Pure bookkeeping (no I/O), shared by the lockstep and realtime loops of agentd.

The rule (lockstep):

* Two agents that exchanged positions at tick t-1 (by position messages or a discovery
  query) are *partners*; both know both positions at t-1 and both announced radii A.
  They exchange again at tick t iff ``|p_I(t-1) - p_J(t-1)| <= max(A_I, A_J)``, capped at
  ``2r - 2s`` with a sensing range r, where s is the largest displacement of any agent from
  t-1 to t (worldsim sends it with the tick). Both evaluate the same numbers, so each knows
  exactly whom to send to and whom to wait for; and with the cap, two agents farther than
  2r apart at tick t never exchange positions.
* The *completeness radius* C(t) is a radius within which the agent provably knows every
  agent at tick t. After a discovery query of radius R, C = R. Otherwise
  ``C(t) = min(C(t-1), A_I(t-1), cap) - 2 s``: agents beyond that were not partners, and
  nobody moves more than s per tick.
* The cell is *certified* when ``2 rho <= C``: agents farther than 2 rho cannot change it
  (the adaptive-radius argument of Cortes et al. 2004). Otherwise the agent discovers with
  a spatially scoped query of radius ``R >= 2 rho`` and recomputes; adding agents only
  shrinks the cell, so one query suffices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Partner", "Knowledge"]


@dataclass
class Partner:
    position: np.ndarray
    ann_theirs: float
    ann_mine: float


class Knowledge:
    """Partners, announced radius and completeness radius of one agent."""

    def __init__(self, *, sensing_range: float | None, margin: float = 0.15,
                 query_slack: float = 0.25):
        self.sensing_range = sensing_range
        self.margin = margin
        self.query_slack = query_slack
        self.previous: dict[int, Partner] = {}
        self.current: dict[int, Partner] = {}
        self.completeness = 0.0       # C at the current tick
        self.announce = 0.0           # A carried by this tick's messages
        self._announce_prev = 0.0
        self._position_prev: np.ndarray | None = None
        self.position: np.ndarray | None = None
        self.tick: int | None = None

    # -- tick lifecycle -------------------------------------------------------------
    def _cap(self, step: float) -> float:
        if self.sensing_range is None:
            return math.inf
        return 2.0 * self.sensing_range - 2.0 * step

    def begin_tick(self, tick: int, position, max_step: float) -> list[int]:
        """Start tick ``tick`` at ``position``; returns the contacts (sorted ids)."""
        self.tick = tick
        self.position = np.asarray(position, dtype=float)
        cap = self._cap(max_step)
        contacts = []
        if self._position_prev is not None:
            for k, prt in self.previous.items():
                d = float(np.hypot(*(prt.position - self._position_prev)))
                if d <= min(max(prt.ann_theirs, prt.ann_mine), cap):
                    contacts.append(k)
        self.completeness = max(0.0, min(self.completeness, self._announce_prev, cap)
                                - 2.0 * max_step)
        self.current = {}
        return sorted(contacts)

    def record(self, peer: int, position, ann_theirs: float, ann_mine: float) -> None:
        """An exchange with ``peer`` at this tick (values merge by max within a tick)."""
        pos = np.asarray(position, dtype=float)
        old = self.current.get(peer)
        if old is None:
            self.current[peer] = Partner(pos, float(ann_theirs), float(ann_mine))
        else:
            old.position = pos
            old.ann_theirs = max(old.ann_theirs, float(ann_theirs))
            old.ann_mine = max(old.ann_mine, float(ann_mine))

    def forget(self, peer: int) -> None:
        self.previous.pop(peer, None)
        self.current.pop(peer, None)

    def certified(self, rho: float) -> bool:
        return 2.0 * rho <= self.completeness

    def query_radius(self, rho: float, max_step: float) -> float:
        """Radius of a discovery query that certifies a cell of radius rho (with slack)."""
        r = 2.0 * rho * (1.0 + self.query_slack) + 8.0 * max_step
        if self.sensing_range is not None:
            r = min(r, 2.0 * self.sensing_range)
        return max(r, 2.0 * rho)

    def after_query(self, radius: float) -> None:
        self.completeness = radius

    def end_tick(self, rho: float, step_length: float) -> None:
        """Close the tick: partners become the previous tick's, A for the next tick."""
        nxt = 2.0 * rho * (1.0 + self.margin) + 4.0 * step_length
        if self.sensing_range is not None:
            nxt = min(nxt, 2.0 * self.sensing_range)
        self.previous = self.current
        self.current = {}
        self._announce_prev = self.announce
        self.announce = nxt
        self._position_prev = self.position
