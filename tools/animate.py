"""Animations of recorded runs: cells and agents moving over the ticks (GIF or MP4).

GIFs use matplotlib's animation with Pillow; MP4 uses imageio-ffmpeg's bundled ffmpeg
binary if that package is installed (``pip install imageio-ffmpeg``).
"""

from __future__ import annotations

import warnings

import matplotlib

matplotlib.use("Agg")
# a scenario name in a script the font lacks draws as boxes; matplotlib's warning about it
# (one per glyph, with its source path) is noise on the user's terminal
warnings.filterwarnings("ignore", message=r"Glyph \d+ .* missing from", category=UserWarning)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402

from viscover.tools.plot import _COLORS, _poly_path, _polys, draw_environment  # noqa: E402

__all__ = ["animate_run", "animate_mcap"]


def animate_run(run, path, *, max_frames: int = 60, fps: int = 10, progress=None) -> None:
    from matplotlib.patches import PathPatch
    from shapely.geometry import Polygon

    ticks = run.ticks
    stride = max(1, int(np.ceil(len(ticks) / max_frames)))
    frames = ticks[::stride]
    if frames[-1] != ticks[-1]:
        frames.append(ticks[-1])
    fig, ax = plt.subplots(figsize=(8, 8 * _aspect(run)))
    draw_environment(ax, run.problem.env)
    # every agent of the run, spawned ones too; each is drawn only while it is live (a
    # retired agent's dot and trail go with it, as in the Foxglove scene)
    ids = run.ids
    patches, dots, trails = [], {}, {}
    for i in ids:
        color = _COLORS[(2 * i) % len(_COLORS)]
        dots[i] = ax.plot([], [], "o", color=color, mec="black", ms=7, zorder=6)[0]
        trails[i] = ax.plot([], [], "-", color=color, lw=1.2, zorder=5)[0]
    title = ax.set_title("")
    history = {i: [] for i in ids}

    def draw(k):
        t = frames[k]
        for p in patches:
            p.remove()
        patches.clear()
        pos = run.positions(t)
        for i, p in pos.items():
            history[i].append(p)
            h = np.array(history[i])
            trails[i].set_data(h[:, 0], h[:, 1])
            dots[i].set_data([p[0]], [p[1]])
            c = run.cmds.get(t, {}).get(i)
            if c is not None and len(c.cell) >= 3:
                color = _COLORS[(2 * i) % len(_COLORS)]
                for poly in _polys(Polygon(c.cell).buffer(0)):
                    patch = PathPatch(_poly_path(poly), facecolor=color, edgecolor=color,
                                      alpha=0.35, zorder=3)
                    ax.add_patch(patch)
                    patches.append(patch)
        for i in set(ids) - set(pos):
            dots[i].set_data([], [])
            trails[i].set_data([], [])
            history[i].clear()
        title.set_text(f"{run.problem.scenario.name}: tick {t}")
        if progress:
            progress(k + 1, len(frames))
        return []

    ani = animation.FuncAnimation(fig, draw, frames=len(frames), blit=False)
    if str(path).lower().endswith(".mp4"):
        import imageio_ffmpeg  # noqa: F401  (provides the ffmpeg binary)

        matplotlib.rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
        writer = animation.FFMpegWriter(fps=fps)
    else:
        writer = animation.PillowWriter(fps=fps)
    ani.save(str(path), writer=writer, dpi=80)
    plt.close(fig)


def _aspect(run) -> float:
    minx, miny, maxx, maxy = run.problem.env.region.bounds
    return max(0.4, min(1.6, (maxy - miny) / max(maxx - minx, 1e-9)))


def animate_mcap(mcap_path, out_path, **kw) -> None:
    from viscover.tools.analysis import load_run
    from viscover.tools.fileio import atomic_output

    run = load_run(mcap_path)
    atomic_output(out_path, lambda tmp: animate_run(run, tmp, **kw))
