"""worldsim's foxglove.SceneUpdate channel: environment, Q_delta, agents and their cells.

The cells drawn are the ones the agents report in their commands (their own local
computation), so the 3D view shows what each agent believed, not a central recompute.
"""

from __future__ import annotations

import json
import time

import numpy as np
from viscover.protocol import foxglove as fx
from viscover.protocol.keys import RunKeys

__all__ = ["ScenePublisher"]

_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
            (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]


class ScenePublisher:
    """Draws the scene; ``put(key, payload)`` carries it (a zenoh publisher's put in
    worldsim, the in-memory bus in ``tools.inmemory``)."""

    def __init__(self, put, keys: RunKeys, problem):
        self.keys = keys
        self.pb = problem
        self._send = put

    @staticmethod
    def schemas() -> dict:
        return {"foxglove": (fx.SCHEMA_NAME, fx.SCENE_UPDATE_SCHEMA)}

    def _put(self, update: dict) -> None:
        self._send(self.keys.foxglove_scene(), json.dumps(update).encode())

    def static_update(self, ns: int) -> dict:
        env = self.pb.env
        lines = [fx.line_loop(list(env.region.exterior.coords)[:-1], (0, 0, 0, 1), 0.06)]
        lines += [fx.line_loop(list(h.coords)[:-1], (0, 0, 0, 1), 0.06) for h in env.region.interiors]
        qd = []
        for comp in env.components:
            for ring in [comp.exterior, *comp.interiors]:
                qd.append(fx.line_loop(list(ring.coords)[:-1], (0.5, 0.5, 0.5, 0.8), 0.02))
        return fx.scene_update([fx.entity("environment", ns, lines=lines),
                                fx.entity("q_delta", ns, lines=qd,
                                          metadata={"delta": self.pb.scenario.delta})])

    def publish_static(self, stamp_ns: int | None = None) -> None:
        self._put(self.static_update(time.time_ns() if stamp_ns is None else stamp_ns))

    def dynamic_update(self, tick: int, positions, cmds, alive, ns: int) -> dict:
        ents = []
        for i, p in enumerate(np.asarray(positions)):
            color = _PALETTE[i % len(_PALETTE)]
            if i not in alive:
                continue
            lines = []
            c = cmds.get(i)
            if c is not None and len(c.cell) >= 3:
                lines.append(fx.line_loop(c.cell, (*color, 0.9), 0.03))
            spheres = [fx.sphere(p, 0.3, (*color, 1.0))]
            if c is not None:
                spheres.append(fx.sphere(c.centroid, 0.12, (0.86, 0.08, 0.24, 1.0)))
            ents.append(fx.entity(f"agent{i}", ns, lines=lines, spheres=spheres,
                                  texts=[fx.text((p[0] + 0.2, p[1] + 0.2), str(i))],
                                  metadata={"tick": tick}))
        gone = [{"timestamp": fx.stamp(ns), "type": 0, "id": f"agent{i}"}
                for i in range(len(positions)) if i not in alive]
        return fx.scene_update(ents, gone)

    def publish(self, tick: int, positions, cmds, alive, stamp_ns: int | None = None) -> None:
        self._put(self.dynamic_update(tick, positions, cmds, alive,
                                      time.time_ns() if stamp_ns is None else stamp_ns))
