"""Zenoh key expressions of a run. Every key starts with ``viscover/<run>/``.

=========================================  =========================================
key                                        meaning
=========================================  =========================================
``viscover/<run>/state/<I>``               worldsim -> agent I: its position at a tick
                                           (localisation in the common frame)
``viscover/<run>/cmd/<I>``                 agent I -> worldsim: velocity command
``viscover/<run>/pos/<J>/<I>``             agent I -> agent J: I's position, for J only.
                                           J subscribes to ``viscover/<run>/pos/<J>/*``
``viscover/<run>/frontier/<J>/<I>``        agent I -> agent J (``exact``): I's cell boundary
                                           on their bisector (J: ``frontier/<J>/*``)
``viscover/<run>/view/<J>/<I>``            agent I -> agent J (``lu``): I's visibility
                                           polygon (J: ``view/<J>/*``)
``viscover/<run>/tile/<ix>/<iy>/<I>``      queryable of agent I on a spatial tile;
                                           discovery queries ``tile/<ix>/<iy>/*`` only
                                           for the tiles meeting the query disc
``viscover/<run>/disc/<I>``                agent I's record of a discovery it made
``viscover/<run>/stats/<I>``               agent I's traffic counters (cumulative)
``viscover/<run>/alive/agent/<I>``         liveliness token of agent I
``viscover/<run>/alive/world``             liveliness token of worldsim
``viscover/<run>/world``                   worldsim -> all: run status (start, done)
``viscover/<run>/tick``                    worldsim -> launcher/viewers: tick summary
``viscover/<run>/density``                 worldsim -> all: density changes
=========================================  =========================================

Positions are addressed per recipient so that zenoh routes each one only to the agent
that needs it: nobody subscribes to another agent's inbox.
"""

from __future__ import annotations

import re

__all__ = ["RunKeys", "valid_run_id"]

_RUN_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def valid_run_id(run: str) -> bool:
    return bool(_RUN_ID.match(run))


class RunKeys:
    """Builds and parses the key expressions of one run."""

    def __init__(self, run: str):
        if not valid_run_id(run):
            raise ValueError(f"run id must match [A-Za-z0-9_-]{{1,64}}, got {run!r}")
        self.run = run
        self.prefix = f"viscover/{run}"

    # agent <-> world
    def state(self, agent: int) -> str:
        return f"{self.prefix}/state/{agent}"

    def cmd(self, agent: int) -> str:
        return f"{self.prefix}/cmd/{agent}"

    def cmd_all(self) -> str:
        return f"{self.prefix}/cmd/*"

    # agent <-> agent
    def pos(self, to: int, sender: int) -> str:
        return f"{self.prefix}/pos/{to}/{sender}"

    def pos_inbox(self, to: int) -> str:
        return f"{self.prefix}/pos/{to}/*"

    def frontier(self, to: int, sender: int) -> str:
        return f"{self.prefix}/frontier/{to}/{sender}"

    def frontier_inbox(self, to: int) -> str:
        return f"{self.prefix}/frontier/{to}/*"

    def view(self, to: int, sender: int) -> str:
        return f"{self.prefix}/view/{to}/{sender}"

    def view_inbox(self, to: int) -> str:
        return f"{self.prefix}/view/{to}/*"

    def tile(self, ix: int, iy: int, agent: int) -> str:
        return f"{self.prefix}/tile/{ix}/{iy}/{agent}"

    def tile_query(self, ix: int, iy: int) -> str:
        return f"{self.prefix}/tile/{ix}/{iy}/*"

    def tile_unplaced(self, agent: int) -> str:
        """Queryable of an agent that does not know its position yet (before its first
        state): newcomers are found here at the tick they join."""
        return f"{self.prefix}/tile/u/u/{agent}"

    def tile_unplaced_query(self) -> str:
        return f"{self.prefix}/tile/u/u/*"

    def discovery(self) -> str:
        """The key discovery queries and their answers are sealed with (they travel to
        several tiles at once; see ``protocol.codec``)."""
        return f"{self.prefix}/tile"

    def disc(self, agent: int) -> str:
        return f"{self.prefix}/disc/{agent}"

    def stats(self, agent: int) -> str:
        return f"{self.prefix}/stats/{agent}"

    # liveliness and run-wide
    def alive_agent(self, agent: int) -> str:
        return f"{self.prefix}/alive/agent/{agent}"

    def alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    def alive_world(self) -> str:
        return f"{self.prefix}/alive/world"

    def world(self) -> str:
        return f"{self.prefix}/world"

    def tick(self) -> str:
        return f"{self.prefix}/tick"

    def density(self) -> str:
        return f"{self.prefix}/density"

    def everything(self) -> str:
        return f"{self.prefix}/**"

    # parsing
    def last_int(self, key: str) -> int | None:
        """The trailing agent id of a key (``.../<I>``), or None if malformed."""
        tail = str(key).rsplit("/", 1)[-1]
        return int(tail) if tail.isdigit() and len(tail) < 10 else None

    def kind(self, key: str) -> str | None:
        """The key's category (``state``, ``pos``, ...) or None if not of this run."""
        key = str(key)
        if not key.startswith(self.prefix + "/"):
            return None
        return key[len(self.prefix) + 1:].split("/", 1)[0]
