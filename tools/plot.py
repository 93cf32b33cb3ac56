"""Pictures of runs: environment, Q_delta, trajectories, final VLVCs and H_vis.

Laid out like the paper's Figs. 4-10: the scene on the left, the objective on the right.
Uses matplotlib's Agg backend, so it works headless.
"""

from __future__ import annotations

from collections.abc import Sequence

import warnings

import matplotlib

matplotlib.use("Agg")
# a scenario name in a script the font lacks draws as boxes; matplotlib's warning about it
# (one per glyph, with its source path) is noise on the user's terminal
warnings.filterwarnings("ignore", message=r"Glyph \d+ .* missing from", category=UserWarning)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import PathPatch  # noqa: E402
from matplotlib.path import Path as MplPath  # noqa: E402

from viscover.geometry import Cell, Environment  # noqa: E402

__all__ = ["draw_environment", "draw_cells", "plot_run"]

_COLORS = plt.get_cmap("tab20").colors


def _poly_path(poly) -> MplPath:
    verts, codes = [], []
    for ring in [poly.exterior, *poly.interiors]:
        xy = np.asarray(ring.coords)
        verts.extend(xy.tolist())
        codes.extend([MplPath.MOVETO] + [MplPath.LINETO] * (len(xy) - 2) + [MplPath.CLOSEPOLY])
    return MplPath(verts, codes)


def _polys(geom):
    if geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom]
    return [g for g in getattr(geom, "geoms", []) if g.geom_type == "Polygon"]


def draw_environment(ax, env: Environment) -> None:
    """Obstacles and the outside in grey, Q_delta's boundary dashed."""
    minx, miny, maxx, maxy = env.region.bounds
    pad = 0.03 * env.scale
    ax.add_patch(PathPatch(_poly_path(env.region), facecolor="white", edgecolor="black", lw=1.2,
                           zorder=1))
    ax.set_facecolor("#c8c8c8")
    for comp in env.components:
        for ring in [comp.exterior, *comp.interiors]:
            xy = np.asarray(ring.coords)
            ax.plot(xy[:, 0], xy[:, 1], ls="--", lw=0.6, color="0.45", zorder=2)
    ax.set_xlim(minx - pad, maxx + pad)
    ax.set_ylim(miny - pad, maxy + pad)
    ax.set_aspect("equal")


def draw_cells(ax, cells: Sequence[Cell], *, alpha: float = 0.35) -> None:
    for i, cell in enumerate(cells):
        color = _COLORS[(2 * i) % len(_COLORS)]
        for poly in _polys(cell.outline()):
            ax.add_patch(PathPatch(_poly_path(poly), facecolor=color, edgecolor=color,
                                   alpha=alpha, lw=0.8, zorder=3))
        c = cell.centroid
        ax.plot(c[0], c[1], "x", color="crimson", ms=5, zorder=6)


def plot_run(env: Environment, positions: Sequence[np.ndarray], cells: Sequence[Cell],
             H: Sequence[float], path, *, title: str = "", sensing_range=None) -> None:
    """Write a PNG of a run: scene with trajectories and final cells, and H_vis per step."""
    traj = np.asarray(positions)  # (T, N, 2)
    fig, (ax, axh) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1.6, 1]})
    draw_environment(ax, env)
    draw_cells(ax, cells)
    for i in range(traj.shape[1]):
        color = _COLORS[(2 * i) % len(_COLORS)]
        ax.plot(traj[:, i, 0], traj[:, i, 1], "-", color=color, lw=1.4, zorder=4)
        ax.plot(traj[0, i, 0], traj[0, i, 1], "o", mfc="white", mec=color, ms=5, zorder=5)
        ax.plot(traj[-1, i, 0], traj[-1, i, 1], "o", color=color, mec="black", ms=7, zorder=5)
        if sensing_range:
            ax.add_patch(plt.Circle(traj[-1, i], sensing_range, fill=False, ls=":", color=color,
                                    lw=0.8, zorder=4))
    ax.set_title(title or "trajectories and final VLVCs")
    axh.plot(np.arange(len(H)), H, color="tab:blue")
    axh.set_xlabel("step")
    axh.set_ylabel("H_vis")
    axh.set_title("objective H_vis")
    axh.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
