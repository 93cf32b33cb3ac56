"""Square tiles over the environment, for spatially scoped discovery queries.

An agent declares a queryable on the tile holding its position; a discovery of radius R
around p queries only the tiles meeting the disc (p, R). Every agent derives the same
grid from the shared scenario, so all agents agree on it.
"""

from __future__ import annotations

import math

__all__ = ["TileGrid", "tile_size_for"]


class TileGrid:
    """Square tiles of side ``size`` over the bounding box ``bounds``."""

    def __init__(self, bounds, size: float):
        self.minx, self.miny = bounds[0], bounds[1]
        self.size = float(size)
        # tiles outside the environment's bounding box hold nobody: never query them
        self.nx = max(1, int(math.ceil((bounds[2] - bounds[0]) / self.size)))
        self.ny = max(1, int(math.ceil((bounds[3] - bounds[1]) / self.size)))

    def index(self, p) -> tuple[int, int]:
        return (int(math.floor((p[0] - self.minx) / self.size)),
                int(math.floor((p[1] - self.miny) / self.size)))

    def farthest(self, tile: tuple[int, int], p) -> float:
        """Distance from p to the farthest corner of a tile."""
        lx = self.minx + tile[0] * self.size
        ly = self.miny + tile[1] * self.size
        dx = max(abs(lx - p[0]), abs(lx + self.size - p[0]))
        dy = max(abs(ly - p[1]), abs(ly + self.size - p[1]))
        return math.hypot(dx, dy)

    def meeting_disc(self, p, radius: float) -> list[tuple[int, int]]:
        """Tiles whose square meets the closed disc (p, radius)."""
        x0, y0 = self.index((p[0] - radius, p[1] - radius))
        x1, y1 = self.index((p[0] + radius, p[1] + radius))
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.nx - 1), min(y1, self.ny - 1)
        out = []
        for ix in range(x0, x1 + 1):
            for iy in range(y0, y1 + 1):
                lx = self.minx + ix * self.size
                ly = self.miny + iy * self.size
                dx = max(lx - p[0], 0.0, p[0] - (lx + self.size))
                dy = max(ly - p[1], 0.0, p[1] - (ly + self.size))
                if dx * dx + dy * dy <= radius * radius:
                    out.append((ix, iy))
        return out


def tile_size_for(problem) -> float:
    """About one agent spacing: a query then reaches few agents beyond its disc."""
    minx, miny, maxx, maxy = problem.env.region.bounds
    n = max(1, len(problem.scenario.agents))
    spacing = math.sqrt(max((maxx - minx) * (maxy - miny), 1e-12) / n)
    scale = problem.env.scale
    return min(max(spacing, scale / 64.0), scale / 2.0)
