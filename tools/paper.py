"""``viscover paper``: reproduce the paper's claims and a measured Table I.

The report (``DIR/report.md`` with its PNGs) has five parts, each computed here:

1. **Distributed runs.** Every shipped scene with each of vlvc, lloyd and projected over
   the distributed runtime (agents as processes over zenoh, lockstep, recorded to MCAP),
   measured from the logs: Theorem 1 (clearance, violations, collisions), convergence,
   the H_vis progression, and the 2r pruning of the range-limited scene.
2. **Table I, measured** with :mod:`viscover.tools.sweep` in process: every scene from K
   random starts (uniform in Q_delta), controllers vlvc, lu, exact, lloyd, projected;
   the optimality gap to exact per start, CPU per agent-step, messages and bytes per
   agent-tick, violations, convergence; and the Assumption-1 angle along the vlvc runs.
3. **Fig. 3**, the concave corner of Section III-D (:func:`corner_problem`): the
   unstable equilibrium of eq. (10), its two stable minima, and where the exact gradient
   goes instead.
4. **"In all our simulations ... positions converged"**: vlvc from at least 1,000 random
   starts across the shipped scenes (half uniform, half clustered in a corner).
5. **The H_vis progression** of scenes A and C (the paper's Figs. 6 and 10).

Lockstep runs and the sweep are deterministic, so the same command gives the same numbers
(timings aside). ``--quick`` runs a small version of everything (for CI).
"""

from __future__ import annotations

import datetime
import math
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

__all__ = ["run_paper", "measure_run", "corner_problem", "fig3", "PaperSettings", "SCENES",
           "CONTROLLERS", "TABLE_CONTROLLERS"]

SCENES = ["scene_a_convex", "scene_a", "scene_b", "scene_b_range", "scene_c", "office", "forest"]
#: The controllers run over the distributed runtime.
CONTROLLERS = ["vlvc", "lloyd", "projected"]
#: The rows of Table I (run in process by the sweep).
TABLE_CONTROLLERS = ["vlvc", "lu", "exact", "lloyd", "projected"]


@dataclass(frozen=True)
class PaperSettings:
    """What ``viscover paper`` runs. The defaults make the committed report.

    ``steps``: tick limit of the distributed runs (None: the scenario's ``max_steps``).
    ``starts`` random starts per scene for Table I, ``sweep_steps`` their step limit;
    ``convergence_starts``: vlvc starts in total for part 4 (split evenly over the scenes,
    half uniform, half corner). Seeds: Table I ``seed``, part 4 ``seed + 1`` (uniform) and
    ``seed + 2`` (corner)."""

    scenes: tuple[str, ...] = tuple(SCENES)
    controllers: tuple[str, ...] = tuple(CONTROLLERS)
    table_controllers: tuple[str, ...] = tuple(TABLE_CONTROLLERS)
    steps: int | None = None
    starts: int = 20
    sweep_steps: int = 1000
    convergence_starts: int = 1008
    seed: int = 0
    workers: int | None = None
    distributed: bool = True
    transport: str = "zenoh"
    runtime_steps: int = 30
    fig3_grid: float = 0.02
    is_quick: bool = False

    @classmethod
    def quick(cls, **kw) -> "PaperSettings":
        """A small version of everything (CI): two scenes, 40 distributed ticks, 2 starts
        of 40 steps for Table I, 8 convergence starts, a coarse Fig. 3 map."""
        base = dict(scenes=("scene_a", "scene_b_range"), steps=40, starts=2, sweep_steps=40,
                    convergence_starts=8, fig3_grid=0.1, runtime_steps=5, is_quick=True)
        base.update({k: v for k, v in kw.items() if v is not None})
        return cls(**base)


def _commit() -> str:
    try:
        root = Path(__file__).resolve().parents[1]
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=root, timeout=10).stdout.strip()
        # the code and the scenes only: the report being written is not a change to them
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                "*.py", "pyproject.toml", "scenarios"],
                               capture_output=True, text=True, cwd=root, timeout=10).stdout
        return (sha + ("+changes" if dirty.strip() else "")) if sha else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _scenario_path(scene: str) -> Path:
    return Path(__file__).resolve().parents[1] / "scenarios" / f"{scene}.json"


# --------------------------------------------------------------------------- 1. distributed

def _seen_fraction(pb, positions) -> float:
    """Share of Q_delta visible to at least one agent (within its range)."""
    import shapely
    from shapely.geometry import Point, Polygon

    from viscover.geometry import visibility_polygon

    r = pb.scenario.sensing_range
    polys = []
    for p in positions:
        try:
            v = visibility_polygon(pb.env, p, max_range=r)
        except ValueError:
            continue
        poly = shapely.make_valid(Polygon(v))
        if r is not None:
            poly = poly.intersection(Point(*p).buffer(r, quad_segs=64))
        polys.append(poly)
    if not polys:
        return 0.0
    return float(shapely.union_all(polys).intersection(pb.env.free).area / pb.env.free.area)


def measure_run(mcap: Path, worldsim_summary: dict, controller: str, png: Path | None) -> dict:
    """All the report's numbers for one recorded (distributed) run."""
    from viscover.tools import analysis
    from viscover.tools.plot import plot_run
    from viscover.worldsim.simulate import step_all

    run = analysis.load_run(mcap)
    pb = run.problem
    ticks = run.ticks
    last = ticks[-1]
    allpos = np.array([s.position for t in ticks for s in run.states[t].values()])
    clearance = pb.env.clearance(allpos)
    stride = max(1, len(ticks) // 60)
    sel = ticks[::stride] + ([last] if ticks[::stride][-1] != last else [])
    H = analysis.H_series(run, sel)
    rises = [sel[k + 1] for k in range(len(H) - 1) if H[k + 1] > H[k] * (1 + 1e-9)]
    far = 0.0
    for t, frm, to, _, _ in run.pos:
        a, b = run.states[t].get(frm), run.states[t].get(to)
        if a is not None and b is not None:
            far = max(far, math.dist(a.position, b.position))
    errs = [math.dist(c.centroid, c.position) for c in run.cmds.get(last, {}).values()]
    final = np.array([run.states[last][i].position for i in sorted(run.states[last])])
    n = run.n
    if png is not None:
        traj = [[run.positions(t)[i] for i in range(n)] for t in ticks]
        cells = [c.cell for c in step_all(pb, final, hold_outside=True, controller=controller)
                 if c is not None]
        plot_run(pb.env, traj, cells, H, png, title=f"{pb.scenario.name} — {controller}",
                 sensing_range=pb.scenario.sensing_range)
    return {
        "scene": pb.scenario.name, "controller": controller, "agents": n, "ticks": last,
        "converged": bool(errs and max(errs) < pb.scenario.tolerance),
        "final_max_error": max(errs) if errs else None,
        "min_clearance": float(clearance.min()), "delta": pb.scenario.delta,
        "violations": int((clearance < pb.scenario.delta - 1e-9).sum()),
        "collisions": int(worldsim_summary.get("collisions", 0)),
        "H_first": H[0], "H_last": H[-1], "H_monotone": not rises, "H_rises_at": rises[:10],
        "max_exchange_distance": far, "sensing_range": pb.scenario.sensing_range,
        "pos_msgs_per_agent_tick": len(run.pos) / n / (last + 1),
        "pos_bytes_per_agent_tick": sum(x[3] for x in run.pos) / n / (last + 1),
        "seen_fraction": _seen_fraction(pb, final),
        "png": png.name if png is not None else None,
        # robot-robot clearance, as worldsim measured it every tick (robots issue)
        "min_separation": worldsim_summary.get("min_separation"),
        "contacts": int(worldsim_summary.get("contacts") or 0),
        # a radius of None is the point robot's body: delta (control.robot.RobotModel)
        "robot_radius": _robot_radius(worldsim_summary, pb.scenario.delta),
    }


def _robot_radius(worldsim_summary: dict, delta: float) -> float:
    """R of the contact count (pair-ticks closer than 2R), as worldsim used it."""
    from viscover.control.robot import RobotModel

    robot = worldsim_summary.get("robot") or {}
    return RobotModel(radius=robot.get("radius")).body_radius(delta)


def _distributed(out: Path, st: PaperSettings, say) -> list[dict]:
    from viscover.tools.launcher import RunOptions, run_distributed

    rows = []
    total = len(st.scenes) * len(st.controllers)
    k = 0
    for scene in st.scenes:
        for ctl in st.controllers:
            k += 1
            say(f"distributed run {k}/{total}: {scene} / {ctl}")
            mcap = out / f"{scene}-{ctl}.mcap"
            summary = run_distributed(RunOptions(scenario=str(_scenario_path(scene)),
                                                 record=str(mcap), steps=st.steps,
                                                 controller=ctl, foxglove=False,
                                                 transport=st.transport,
                                                 workers=st.workers),
                                      timeout=1800)
            if summary.get("worldsim_exit") != 0:
                raise RuntimeError(f"{scene}/{ctl}: worldsim exited {summary.get('worldsim_exit')}")
            rows.append(measure_run(mcap, summary, ctl, out / f"{scene}-{ctl}.png"))
    return rows


# --------------------------------------------------------------------------- 1b. runtime traffic

#: The controllers whose traffic is measured over the runtime (Table I's three methods).
RUNTIME_CONTROLLERS = ("vlvc", "exact", "lu")


def _counted(summary: dict) -> dict:
    """Per agent-tick traffic from a run summary's agent counters: totals over the agents
    divided by N x (ticks + 1) (the sweep's denominator). ``sent``: every message the
    agent put on the bus (positions, the second exchange, discovery queries, stats)."""
    agents = [a for a in summary["agents"].values() if a]
    denom = len(agents) * (summary["ticks"] + 1)
    tot = {k: sum(a[k] for a in agents) for k in ("sent_msgs", "sent_bytes", "extra_msgs",
                                                  "extra_bytes", "queries")}
    return {k: v / denom for k, v in tot.items()}


def _runtime_traffic(st: PaperSettings, say) -> list[dict]:
    """vlvc, exact and lu over the runtime (memory transport, lockstep, ``runtime_steps``
    ticks from each scene's shipped start), authenticated (the default, per-agent keys)
    and ``--insecure``: the agents' own counters, and beside them the sweep's count of
    the same trajectory (exact without its step limit, as the runtime runs it)."""
    from viscover.control.problem import load_scenario
    from viscover.tools.launcher import RunOptions, run_distributed
    from viscover.tools.sweep import ExactStep, SweepSettings, run_start

    rows = []
    for scene in st.scenes:
        pb = load_scenario(_scenario_path(scene))
        for ctl in RUNTIME_CONTROLLERS:
            say(f"runtime traffic: {scene} / {ctl}")
            row = {"scene": scene, "controller": ctl, "agents": len(pb.scenario.agents)}
            for auth in ("agent", "off"):
                summary = run_distributed(RunOptions(
                    scenario=str(_scenario_path(scene)), steps=st.runtime_steps,
                    controller=ctl, foxglove=False, transport="memory", workers=st.workers,
                    insecure=auth == "off"))
                if summary.get("worldsim_exit") not in (0, None):
                    raise RuntimeError(f"{scene}/{ctl}: worldsim exited "
                                       f"{summary.get('worldsim_exit')}")
                row[auth] = _counted(summary)
                row[auth]["authentication"] = summary.get("authentication")
                row["ticks"] = summary["ticks"]
                row["final_positions"] = summary["final_positions"]
            rec = run_start(pb, np.asarray(pb.scenario.agents, float), ctl,
                            SweepSettings(steps=row["ticks"], exact_step=ExactStep.OFF,
                                          angles=False))
            row["sweep"] = {k: rec[k] for k in ("msgs_per_agent_tick", "bytes_per_agent_tick",
                                                "sealed_bytes_per_agent_tick",
                                                "extra_msgs_per_agent_tick",
                                                "extra_bytes_per_agent_tick")}
            row["same_trajectory"] = float(np.abs(np.asarray(rec["final_positions"])
                                                  - np.asarray(row["final_positions"])).max())
            rows.append(row)
    return rows


# --------------------------------------------------------------------------- 2. Table I

def _table_sweeps(st: PaperSettings, say) -> dict:
    from viscover.control.problem import load_scenario
    from viscover.tools.sweep import sweep_report

    reps = {}
    for k, scene in enumerate(st.scenes, 1):
        pb = load_scenario(_scenario_path(scene))
        t0 = time.perf_counter()

        def prog(done, total, scene=scene, k=k):
            say(f"Table I sweep {k}/{len(st.scenes)} {scene}: {done}/{total} runs")

        reps[scene] = sweep_report(pb, starts=st.starts, seed=st.seed,
                                   controllers=list(st.table_controllers), steps=st.sweep_steps,
                                   mode="uniform", workers=st.workers, progress=prog)
        say(f"Table I sweep {scene}: {time.perf_counter() - t0:.0f} s")
    return reps


# --------------------------------------------------------------------------- 3. Fig. 3

def corner_problem(*, arm: float = 4.0, width: float = 1.0, delta: float = 0.15):
    """The Fig. 3 scene: an L-shaped corridor, arms ``arm`` x ``width``, whose only concave
    (reflex) corner is at (width, width); symmetric about y = x; one agent; uniform
    density; delta 0.15 (so Q_delta has an arc of radius delta there); D the default
    (the bounding box's diagonal, 4 sqrt 2 for arm = 4)."""
    from viscover.control.problem import parse_scenario

    L, W = float(arm), float(width)
    return parse_scenario({
        "name": "concave_corner",
        "boundary": [[0, 0], [L, 0], [L, W], [W, W], [W, L], [0, L]],
        "obstacles": [], "delta": delta, "density": {"kind": "uniform"},
        "agents": [[W / 2, W / 2]], "gain": 1.0, "dt": 0.1}, source="concave_corner")


def _one(pb, p):
    """(H_vis, cell, exact gradient, approximate gradient) of the single agent at p."""
    from viscover.geometry.gradient import all_cells, approx_gradient, exact_gradient, objective

    pos = np.asarray(p, dtype=float).reshape(1, 2)
    cells = all_cells(pb.env, pos, density=pb.density)
    g = exact_gradient(pb.env, pos, density=pb.density, penalty=pb.penalty, cells=cells)[0]
    return (objective(pb.env, pos, density=pb.density, penalty=pb.penalty, cells=cells),
            cells[0], g, approx_gradient(cells)[0])


def symmetric_equilibrium(pb) -> np.ndarray:
    """The point p* = (a, a) on the symmetry axis where the agent is its VLVC's centroid:
    the root of c_x - a between the room's middle and the arc (brentq, 1e-13)."""
    from scipy.optimize import brentq

    from shapely.geometry import LineString

    W = float(np.asarray(pb.scenario.boundary)[3, 0])    # the corner is (W, W)
    # where the axis leaves the polygonal Q_delta (just inside the true arc)
    apex = float(np.asarray(pb.env.free.intersection(LineString([(0, 0), (W, W)])).bounds)[2])
    apex -= 1e-9 * pb.env.scale

    def f(a):
        return _one(pb, (a, a))[1].centroid[0] - a

    a = brentq(f, W / 2, apex, xtol=1e-13)
    return np.array([a, a])


def fig3(out: Path, *, grid: float = 0.02, steps: int = 1000) -> dict:
    """Fig. 3 reproduced: writes ``fig3-profiles.png`` and ``fig3-trajectories.png`` into
    ``out`` and returns the numbers the report quotes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import shapely

    from viscover.tools.plot import draw_environment
    from viscover.tools.sweep import SweepSettings, run_start

    pb = corner_problem()
    env = pb.env
    vx = float(np.asarray(pb.scenario.boundary)[3, 0])      # the reflex corner (vx, vx)
    corner = np.array([vx, vx])
    p_star = symmetric_equilibrium(pb)
    H_star, cell_star, g_star, a_star = _one(pb, p_star)
    axis = np.array([1.0, 1.0]) / math.sqrt(2)              # towards the corner
    normal = np.array([1.0, -1.0]) / math.sqrt(2)

    # profile 1: along the symmetry axis, a = x = y
    a_vals = np.linspace(env.delta + 0.02, p_star[0] + 0.75 * (vx - env.delta / math.sqrt(2)
                                                                - p_star[0]), 140)
    ax_prof = []
    for a in a_vals:
        H, cell, g, ap = _one(pb, (a, a))
        two_m = 2 * cell.mass
        ax_prof.append((H, -g @ axis / two_m, -ap @ axis / two_m))
    ax_prof = np.array(ax_prof)
    k_min = int(np.argmin(ax_prof[:, 0]))
    exact_min_axis = np.array([a_vals[k_min]] * 2)

    # profile 2: along the arc of radius |p* - corner| about the corner, through p*
    rho = float(np.hypot(*(p_star - corner)))
    th = np.radians(np.linspace(180.5, 269.5, 179))
    arc_prof, arc_pts = [], []
    for t in th:
        p = corner + rho * np.array([math.cos(t), math.sin(t)])
        if env.distance_to_free(p[None])[0] > 0:
            continue
        H, cell, g, ap = _one(pb, p)
        tang = np.array([-math.sin(t), math.cos(t)])         # increasing angle
        two_m = 2 * cell.mass
        arc_prof.append((math.degrees(t), H, -g @ tang / two_m, -ap @ tang / two_m))
        arc_pts.append(p)
    arc_prof = np.array(arc_prof)

    # trajectories from both sides (and from the axis itself), vlvc and exact
    starts = {"below the axis": (0.5, 0.49), "above the axis": (0.49, 0.5),
              "on the axis": (0.5, 0.5)}
    runs = {}
    for name, s in starts.items():
        for ctl in ("vlvc", "exact"):
            runs[(name, ctl)] = run_start(pb, np.array([s]), ctl,
                                          SweepSettings(steps=steps, angles=False,
                                                        keep_trajectory=True))

    # H_vis over the corner region for the background
    x0, y0 = env.delta, env.delta
    x1 = y1 = 2.4
    xs = np.arange(x0, x1 + 1e-9, grid)
    X, Y = np.meshgrid(xs, xs)
    Hmap = np.full(X.shape, np.nan)
    from viscover.geometry.gradient import objective

    inside = shapely.contains_xy(env.free, X.ravel(), Y.ravel())
    for k in np.flatnonzero(inside):
        Hmap.flat[k] = objective(env, np.array([[X.flat[k], Y.flat[k]]]), density=pb.density,
                                 penalty=pb.penalty)

    # --- the profiles plot
    fig, axs = plt.subplots(2, 2, figsize=(12, 7.5), sharex="col")
    axs[0, 0].plot(a_vals, ax_prof[:, 0], color="black")
    axs[0, 0].axvline(p_star[0], color="tab:blue", ls="--", lw=1, label="p* (eq. 10: c = p)")
    axs[0, 0].axvline(exact_min_axis[0], color="tab:red", ls=":", lw=1.2,
                      label="least H_vis on the axis")
    axs[0, 0].set_ylabel("H_vis")
    axs[0, 0].set_title("along the symmetry axis, p = (a, a)")
    axs[0, 0].legend(fontsize=8)
    axs[1, 0].plot(a_vals, ax_prof[:, 1], color="tab:red", label="exact: -dH/dp / 2M")
    axs[1, 0].plot(a_vals, ax_prof[:, 2], color="tab:blue", label="approximate: c* - p")
    axs[1, 0].axhline(0, color="0.5", lw=0.6)
    axs[1, 0].axvline(p_star[0], color="tab:blue", ls="--", lw=1)
    axs[1, 0].set_yscale("symlog", linthresh=1.0)
    axs[1, 0].set_xlabel("a (the corner's arc starts at a = %.3f)" % (vx - env.delta / math.sqrt(2)))
    axs[1, 0].set_ylabel("descent velocity towards the corner")
    axs[1, 0].legend(fontsize=8)
    axs[0, 1].plot(arc_prof[:, 0], arc_prof[:, 1], color="black")
    axs[0, 1].axvline(225, color="tab:blue", ls="--", lw=1)
    axs[0, 1].set_title(f"along the arc of radius {rho:.3f} about the corner, through p*")
    axs[0, 1].set_ylabel("H_vis")
    axs[1, 1].plot(arc_prof[:, 0], arc_prof[:, 2], color="tab:red", label="exact")
    axs[1, 1].plot(arc_prof[:, 0], arc_prof[:, 3], color="tab:blue", label="approximate")
    axs[1, 1].axhline(0, color="0.5", lw=0.6)
    axs[1, 1].axvline(225, color="tab:blue", ls="--", lw=1)
    axs[1, 1].set_yscale("symlog", linthresh=1.0)
    axs[1, 1].set_xlabel("angle about the corner (deg; 225 = the axis; 180: left arm, "
                         "270: bottom arm)")
    axs[1, 1].set_ylabel("descent velocity, counter-clockwise")
    axs[1, 1].legend(fontsize=8)
    for a in axs.ravel():
        a.grid(alpha=0.3)
    fig.suptitle("Fig. 3: one agent at a concave corner (L-shaped corridor, delta = 0.15, "
                 f"D = {pb.penalty:.3g})")
    fig.tight_layout()
    fig.savefig(out / "fig3-profiles.png", dpi=110)
    plt.close(fig)

    # --- the trajectories plot
    fig, ax = plt.subplots(figsize=(7.5, 7))
    draw_environment(ax, env)
    im = ax.pcolormesh(X, Y, np.log10(Hmap), shading="nearest", cmap="viridis", alpha=0.85,
                       zorder=1.5)
    fig.colorbar(im, ax=ax, fraction=0.04, label="log10 H_vis with the agent there")
    colors = {"below the axis": "tab:orange", "above the axis": "magenta",
              "on the axis": "cyan"}
    widths = {"below the axis": 3.0, "above the axis": 3.0, "on the axis": 1.2}
    for (name, ctl), r in runs.items():
        tr = np.array(r["trajectory"])[:, 0]
        ax.plot(tr[:, 0], tr[:, 1], "-" if ctl == "vlvc" else "--", color=colors[name],
                lw=widths[name] if ctl == "vlvc" else 1.2, zorder=4,
                label=f"{ctl} from {name} {tuple(starts[name])}")
        ax.plot(tr[-1, 0], tr[-1, 1], "o" if ctl == "vlvc" else "s", color=colors[name],
                mec="black", ms=6, zorder=5)
    ax.plot(*p_star, "x", color="red", ms=9, mew=2, zorder=6, label="p* (unstable)")
    ax.set_xlim(0, x1)
    ax.set_ylim(0, y1)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title("vlvc (solid) and exact (dashed) from both sides of the axis")
    fig.tight_layout()
    fig.savefig(out / "fig3-trajectories.png", dpi=110)
    plt.close(fig)

    # numbers for the text
    def side(r):
        p = np.array(r["final_positions"][0])
        return "on the axis" if abs(p[0] - p[1]) < 0.05 else (
            "bottom arm" if p[0] > p[1] else "left arm")

    tol = pb.scenario.tolerance
    rising = arc_prof[:, 1]
    below, above = runs[("below the axis", "vlvc")], runs[("above the axis", "vlvc")]
    exact_sides = {side(runs[(name, "exact")]) for name in starts}
    arc_max_at_axis = bool(abs(arc_prof[int(np.argmax(rising)), 0] - 225) < 1.0)
    return {
        "penalty": pb.penalty, "delta": env.delta, "corner": corner.tolist(), "rho": rho,
        "p_star": p_star.tolist(), "dist_to_arc": rho - env.delta, "H_star": H_star,
        "approx_at_p_star": a_star.tolist(), "exact_at_p_star": g_star.tolist(),
        "exact_axial_at_p_star": float(g_star @ axis),
        "exact_normal_at_p_star": float(g_star @ normal),
        "exact_min_axis": exact_min_axis.tolist(), "H_exact_min_axis": float(ax_prof[k_min, 0]),
        "arc_max_at_axis": arc_max_at_axis,
        "approx_vanishes": bool(np.hypot(*a_star) < 1e-9 * cell_star.mass),
        "vlvc_two_minima": {side(below), side(above)} == {"bottom arm", "left arm"},
        "exact_on_axis": exact_sides == {"on the axis"},
        "arc_minima_deg": [float(arc_prof[k, 0]) for k in range(1, len(arc_prof) - 1)
                           if rising[k] < rising[k - 1] and rising[k] <= rising[k + 1]],
        "runs": {f"{ctl} from {name}": {
            "start": list(starts[name]), "converged": r["converged"], "ticks": r["ticks"],
            "final": r["final_positions"][0], "H_final": r["H_vis_final"], "side": side(r),
            "projections": r["projections"], "violations": r["violations"],
            "final_gradient_speed": r.get("final_gradient_speed"),
            "ticks_near_p_star": int(sum(np.hypot(*(np.array(r["trajectory"])[:, 0] - p_star).T)
                                         < 0.01)),
        } for (name, ctl), r in runs.items()},
        "tolerance": tol,
    }


# --------------------------------------------------------------------------- 4. convergence

def _convergence(st: PaperSettings, say) -> dict:
    from viscover.control.problem import load_scenario
    from viscover.tools.sweep import SweepSettings, draw_starts, sweep

    per_scene = max(2, math.ceil(st.convergence_starts / len(st.scenes)))
    half = {"uniform": per_scene - per_scene // 2, "corner": per_scene // 2}
    settings = SweepSettings(steps=st.sweep_steps, angles=False)
    rows = []
    for k, scene in enumerate(st.scenes, 1):
        pb = load_scenario(_scenario_path(scene))
        for mode, seed in (("uniform", st.seed + 1), ("corner", st.seed + 2)):
            if not half[mode]:
                continue
            pts = draw_starts(pb, half[mode], seed=seed, mode=mode)
            t0 = time.perf_counter()
            runs = sweep(pb, pts, ["vlvc"], settings, workers=st.workers)
            say(f"convergence study {k}/{len(st.scenes)} {scene} ({mode}): {len(runs)} starts "
                f"in {time.perf_counter() - t0:.0f} s")
            for r in runs:
                r["scene"] = scene
                r["mode"] = mode
                r["seed"] = seed
                rows.append(r)
    return {"per_scene": per_scene, "runs": rows, "steps": st.sweep_steps}


def _plot_nonconverged(out: Path, rec: dict, steps: int) -> str:
    """Re-run one non-converged start with its trajectory and draw it."""
    from viscover.control.problem import load_scenario
    from viscover.tools.plot import plot_run
    from viscover.tools.sweep import SweepSettings, run_start
    from viscover.worldsim.simulate import step_all

    pb = load_scenario(_scenario_path(rec["scene"]))
    r = run_start(pb, np.array(rec["start"]["positions"]), "vlvc",
                  SweepSettings(steps=steps, angles=False, keep_trajectory=True),
                  index=rec["start"]["index"])
    final = np.array(r["final_positions"])
    cells = [c.cell for c in step_all(pb, final, hold_outside=True) if c is not None]
    name = "nonconverged.png"
    plot_run(pb.env, r["trajectory"], cells, r["H_vis"], out / name,
             title=f"{rec['scene']}, {rec['mode']} start {rec['start']['index']} (seed "
                   f"{rec['seed']}): max |c - p| = {r['final_error']:.3g} after {r['ticks']} steps",
             sensing_range=pb.scenario.sensing_range)
    return name


# --------------------------------------------------------------------------- 5. H_vis plots

def _progression(out: Path, st: PaperSettings) -> dict:
    """H_vis per tick of vlvc (and exact, lu) from the shipped starts of scenes A and C."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from viscover.control.problem import load_scenario
    from viscover.tools.sweep import SweepSettings, run_start

    res = {}
    for scene in ("scene_a", "scene_c"):
        if scene not in st.scenes:
            continue
        pb = load_scenario(_scenario_path(scene))
        start = np.array(pb.scenario.agents, float)
        steps = st.steps if st.steps is not None else pb.scenario.max_steps
        curves = {}
        for ctl in ("vlvc", "exact"):
            r = run_start(pb, start, ctl, SweepSettings(steps=steps, angles=False,
                                                        keep_trajectory=True))
            curves[ctl] = r
        H = np.array(curves["vlvc"]["H_vis"])
        rises = np.flatnonzero(np.diff(H) > 1e-9 * H[:-1])
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(H, color="tab:blue", label="vlvc (eq. 11)")
        ax.plot(curves["exact"]["H_vis"], color="tab:red", ls="--", lw=1,
                label="exact gradient (adaptive step)")
        if len(rises):
            ax.plot(rises + 1, H[rises + 1], ".", color="tab:orange", ms=3,
                    label=f"vlvc: H_vis rose ({len(rises)} steps)")
        ax.set_xlabel("step (dt = %g)" % pb.scenario.dt)
        ax.set_ylabel("H_vis")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"H_vis progression, {scene} from its shipped start")
        fig.tight_layout()
        fig.savefig(out / f"hvis-{scene}.png", dpi=110)
        plt.close(fig)
        res[scene] = {"png": f"hvis-{scene}.png", "first": float(H[0]), "last": float(H[-1]),
                      "rises": int(len(rises)), "steps": int(len(H) - 1),
                      "first_rise": int(rises[0] + 1) if len(rises) else None,
                      "converged": curves["vlvc"]["converged"],
                      "exact_last": curves["exact"]["H_vis_final"]}
    return res


# --------------------------------------------------------------------------- the report

def run_paper(out: Path, *, scenes=None, controllers=None, steps: int | None = None,
              settings: PaperSettings | None = None, progress=None,
              robots: dict | None = None) -> Path:
    """Run everything and write ``out/report.md`` (returned) with its PNGs.

    ``scenes``, ``controllers`` and ``steps`` override ``settings`` (default: the full
    report, :class:`PaperSettings`). ``progress(line)`` gets one line per stage.
    ``robots``: a recorded ``robots.json`` (the robot models' tables), rendered as a
    section. Every number also goes to ``out/report.json``."""
    st = settings or PaperSettings()
    over = {k: v for k, v in (("scenes", scenes), ("controllers", controllers)) if v}
    st = replace(st, **{k: tuple(v) for k, v in over.items()})
    if steps is not None:
        st = replace(st, steps=steps)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    clock = {}
    t_all = time.perf_counter()

    def say(line):
        if progress:
            progress(line)

    def timed(name, fn):
        t0 = time.perf_counter()
        value = fn()
        clock[name] = time.perf_counter() - t0
        return value

    rows = timed("distributed", lambda: _distributed(out, st, say)) if st.distributed else []
    traffic = timed("runtime", lambda: _runtime_traffic(st, say))
    reps = timed("table", lambda: _table_sweeps(st, say))
    say("Fig. 3")
    f3 = timed("fig3", lambda: fig3(out, grid=st.fig3_grid))
    conv = timed("convergence", lambda: _convergence(st, say))
    bad = [r for r in conv["runs"] if not r["converged"] or r["failed"]]
    conv["png"] = _plot_nonconverged(out, bad[0], conv["steps"]) if bad else None
    prog = timed("progression", lambda: _progression(out, st))
    clock["total"] = time.perf_counter() - t_all
    report = out / "report.md"
    text = _render(st, rows, reps, f3, conv, prog, clock, out, traffic)
    if robots is not None:
        text += "\n" + _render_robots(robots)
    report.write_text(text)
    results = {"report": str(report), "settings": _jsonable(vars(st)), "clock_s": clock,
               "distributed": rows, "runtime_traffic": list(traffic),
               "table1": {scene: rep["summary"] for scene, rep in reps.items()},
               "convergence": {k: v for k, v in conv.items() if k != "runs"},
               "nonconverged": [r for r in conv["runs"] if not r["converged"] or r["failed"]],
               "fig3": f3, "progression": prog, "robots": robots}
    (out / "report.json").write_text(json.dumps(_jsonable(results), indent=1) + "\n")
    return report


def _jsonable(x):
    """``x`` with numpy numbers and arrays, paths, tuples and dataclasses made JSON's own
    (NaN and infinities become null)."""
    import dataclasses

    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer, np.bool_)):
        return x.item()
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (str, int, bool)) or x is None:
        return x
    if hasattr(x, "value") and isinstance(getattr(x, "value"), (str, int)):
        return x.value  # an enum
    return str(x)


def _render_robots(robots: dict) -> str:
    """The robots issue's tables (``robots.json`` as ``make bench-robots`` writes it),
    under this report's heading levels."""
    from viscover.tools.robots_report import render

    took = robots.get("seconds")
    head = ("The robot models' tables, from the recorded measurement passed with "
            "`--robots` (`python -m viscover.benchmarks.bench_robots`"
            + (f", {took / 60:.0f} min" if isinstance(took, (int, float)) else "") + ").")
    body = render(robots).split("\n", 2)
    return "\n".join([body[0], "", head, body[2] if len(body) > 2 else ""])


def _fmt(x, nd=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, float):
        return f"{x:.{nd}g}"
    return str(x)


def _ci(stat: dict | None, nd: int = 3, unit: str = "") -> str:
    """'mean [lo, hi]' of a t_interval dict."""
    if not stat or stat.get("mean") is None:
        return "–"
    m = f"{stat['mean']:.{nd}g}{unit}"
    if stat.get("ci95") is None:
        return m
    lo, hi = stat["ci95"]
    return f"{m} [{lo:.{nd}g}, {hi:.{nd}g}]"


def _pooled(reps: dict, ctl: str, key: str):
    from viscover.tools.sweep import t_interval

    vals = [r[key] for rep in reps.values() for r in rep["runs"]
            if r["controller"] == ctl and not r["failed"] and r.get(key) is not None]
    return t_interval(vals), vals


def _pooled_gaps(reps: dict, ctl: str):
    from viscover.tools.sweep import t_interval

    gaps = []
    for rep in reps.values():
        ex = {r["start"]["index"]: r["H_vis_final"] for r in rep["runs"]
              if r["controller"] == "exact" and not r["failed"]}
        gaps += [100 * (r["H_vis_final"] - ex[r["start"]["index"]]) / ex[r["start"]["index"]]
                 for r in rep["runs"] if r["controller"] == ctl and not r["failed"]
                 and r["start"]["index"] in ex]
    return t_interval(gaps), gaps


def _position_sizes() -> tuple[int, int]:
    """(bytes of a typical Position, bytes of the same without its announcement)."""
    from viscover.tools.sweep import position_body

    full = len(position_body(3, 123, (7.123456789012345, 4.98765432109876),
                             np.linspace(0.5, 3.0, 16) + 1e-13))
    bare = len(position_body(3, 123, (7.123456789012345, 4.98765432109876), [0.0]))
    return full, bare


def _render(st, rows, reps, f3, conv, prog, clock, out, traffic=()) -> str:
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    quick = st.is_quick
    cmd = f"viscover paper --out {out}" + (" --quick" if quick else "")
    if st.transport != "zenoh":
        cmd += f" --transport {st.transport}"
    if not quick and (st.starts, st.seed, st.scenes) != (20, 0, tuple(SCENES)):
        cmd += f" --starts {st.starts} --seed {st.seed} --scenes {','.join(st.scenes)}"
    L = [
        "# viscover: the paper's claims, measured", "",
        f"Generated {now} by `{cmd}` (seed {st.seed}) at commit `{_commit()}` on "
        f"{platform.platform()} ({os.cpu_count()} cores, Python {platform.python_version()}), "
        f"in {clock['total'] / 60:.1f} min: distributed runs ({st.transport}) "
        f"{clock.get('distributed', 0) / 60:.1f}, runtime traffic "
        f"{clock.get('runtime', 0) / 60:.1f}, "
        f"Table I sweeps {clock['table'] / 60:.1f}, Fig. 3 {clock['fig3'] / 60:.1f}, "
        f"convergence study {clock['convergence'] / 60:.1f}, H_vis plots "
        f"{clock['progression'] / 60:.1f} min.", "",
    ]
    if quick:
        L += ["**This is the quick version (CI): a few starts and ticks, not the committed "
              "numbers.**", ""]
    L += _render_table1(st, reps, traffic)
    L += _render_traffic(st, traffic)
    L += _render_angles(reps)
    L += _render_fig3(f3)
    L += _render_convergence(st, conv)
    L += _render_progression(prog)
    L += _render_claims(st, rows, reps)
    L += _render_findings(st, reps, f3, conv, prog, traffic)
    L += ["## Figures", ""]
    for r in rows:
        L += [f"### {r['scene']} — {r['controller']} (distributed)", "",
              f"![{r['scene']} {r['controller']}]({r['png']})", ""]
    return "\n".join(L) + "\n"


def _render_table1(st, reps, traffic=()) -> list[str]:
    from viscover.tools.sweep import t_interval

    any_rep = next(iter(reps.values()))
    ex = any_rep["exact_step"]
    full, bare = _position_sizes()
    L = ["## Table I, measured", "",
         f"Every shipped scene ({', '.join(st.scenes)}) from the same {st.starts} random "
         f"starts (uniform in Q_delta, agents at least 2 delta apart, seed {st.seed}), every "
         f"controller with the same step limit ({st.sweep_steps}), tolerance "
         f"(max |u| / k < {any_rep['tolerance']:g}), dt ({any_rep['dt']:g}), gain and delta "
         f"({any_rep['delta']:g}): {sum(len(r['runs']) for r in reps.values())} runs, in "
         f"process (`viscover sweep`). The optimality gap is per start, "
         f"100 (H_vis - H_vis of exact) / H_vis of exact, at the final positions, so "
         f"negative means better than exact. Intervals: 95 % t-intervals over the runs "
         f"(pooled over scenes here, per scene below). CPU per agent-step: the agent's own "
         f"work per tick (`time.process_time`; the machine was shared). Messages and bytes: "
         f"what the agent must send per tick, counted from each tick's cells (see "
         f"tools/sweep.py): vlvc, lloyd, projected a Position to every agent whose cell "
         f"lists it; exact that plus a Frontier (its bisector pieces) to each Voronoi "
         f"neighbour, as the runtime sends them; lu its View to every agent whose view "
         f"meets its own (no Position). Bytes plain (`--insecure`) and authenticated (the "
         f"default: each message sealed with the tag a real AuthCodec appends); the "
         f"runtime's own counters are in the next section and in the column 'over the "
         f"runtime' (mean over the scenes).", "",
         f"**exact's step** (said here, not hidden): the same dt = {ex['dt']:g}, and a step "
         f"of at most delta = {ex['max_step']:g} per tick, halved for an agent whose step "
         f"reverses and grown back 1.2x otherwise (rule `{ex['rule']}`). With the "
         f"default D (the bounding box's diagonal) the plain step -k dt dH/dp / 2M is "
         f"several units long, crosses walls and chatters at H_vis's kinks at any dt "
         f"(tools/sweep.py says what was measured); with the limit no step can cross a "
         f"wall. Its convergence then means that its steps vanished: at a kink of H_vis "
         f"the gradient does not (the column 'exact |u|/k left' below).", "",
         "| controller | final H_vis: gap to exact, % (mean [95 % CI]) | median gap | "
         "CPU per agent-step, ms | messages / agent-tick | bytes / agent-tick (plain) | "
         "bytes / agent-tick (authenticated) | over the runtime: msgs, bytes / agent-tick "
         "(measured) | runs with violations (agent-ticks) | runs with collisions | "
         "converged | failed |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for ctl in st.table_controllers:
        gap, gaps = _pooled_gaps(reps, ctl)
        cpu, _ = _pooled(reps, ctl, "compute_ms_per_agent_step")
        msgs, _ = _pooled(reps, ctl, "msgs_per_agent_tick")
        byt, _ = _pooled(reps, ctl, "bytes_per_agent_tick")
        sbyt, _ = _pooled(reps, ctl, "sealed_bytes_per_agent_tick")
        rt = _runtime_pooled(traffic, ctl)
        rt_s = (f"{_fmt(rt['sent_msgs'])}, {_fmt(rt['sent_bytes'], 4)}" if rt else "–")
        sums = [rep["summary"][ctl] for rep in reps.values()]
        n_ok = sum(s["runs"] - s["failed"] for s in sums)
        L.append(
            f"| {ctl} | {_ci(gap)} | {_fmt(float(np.median(gaps)) if gaps else None)} | "
            f"{_ci(cpu)} | {_ci(msgs)} | {_ci(byt, 4)} | {_ci(sbyt, 4)} | {rt_s} | "
            f"{sum(s['runs_with_violations'] for s in sums)} ({sum(s['violations'] for s in sums)}) | "
            f"{sum(sum(r['collisions'] > 0 for r in rep['runs'] if r['controller'] == ctl) for rep in reps.values())} | "
            f"{sum(s['converged'] for s in sums)}/{n_ok} | {sum(s['failed'] for s in sums)} |")
    L += ["", f"A Position is ~{full} bytes as the runtime encodes it, {full - bare} of them "
          f"the 16-sample announcement of this runtime's exchange rule (a bare position "
          f"would be ~{bare} bytes); it is counted for vlvc, lloyd, projected and exact alike.",
          "", "The paper's Table I, next to what was measured (o: neutral, +: better, -: "
          "worse; the paper gives no numbers):", "",
          "| | Lu et al. [20] (`lu`) | Marier et al. [21] (`exact`) | this paper (`vlvc`) |",
          "|---|---|---|---|",
          "| optimality (paper) | o | + | o |",
          "| computation (paper) | o | - | + |",
          "| communication (paper) | - | - | + |"]
    meas = {}
    for ctl in ("lu", "exact", "vlvc"):
        if ctl not in st.table_controllers:
            continue
        meas[ctl] = (_pooled_gaps(reps, ctl)[0], _pooled(reps, ctl, "compute_ms_per_agent_step")[0],
                     _pooled(reps, ctl, "sealed_bytes_per_agent_tick")[0],
                     _runtime_pooled(traffic, ctl))
    if len(meas) == 3:
        L.append("| optimality (measured: mean gap to exact) | "
                 + " | ".join(f"{_fmt(meas[c][0]['mean'])} %" for c in ("lu", "exact", "vlvc")) + " |")
        L.append("| computation (measured: CPU ms per agent-step) | "
                 + " | ".join(_fmt(meas[c][1]["mean"]) for c in ("lu", "exact", "vlvc")) + " |")
        L.append("| communication (measured: authenticated bytes per agent-tick, sweep) | "
                 + " | ".join(_fmt(meas[c][2]["mean"], 4) for c in ("lu", "exact", "vlvc")) + " |")
        if all(meas[c][3] for c in meas):
            L.append("| communication (measured over the runtime: all bytes sent per "
                     "agent-tick; of them the second exchange) | "
                     + " | ".join(f"{_fmt(meas[c][3]['sent_bytes'], 4)}; "
                                  f"{_fmt(meas[c][3]['extra_bytes'], 4)}"
                                  for c in ("lu", "exact", "vlvc")) + " |")
    L += ["", "### Table I per scene", "",
          "| scene | controller | final H_vis (mean [CI]) | gap to exact, % | ticks | "
          "CPU ms / agent-step | msgs / agent-tick | bytes / agent-tick | violations | "
          "collisions | converged | exact \\|u\\|/k left (max over runs) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for scene, rep in reps.items():
        for ctl in st.table_controllers:
            s = rep["summary"][ctl]
            left = max((r.get("final_gradient_speed") or 0.0 for r in rep["runs"]
                        if r["controller"] == ctl), default=0.0) if ctl == "exact" else None
            L.append(f"| {scene} | {ctl} | {_ci(s['H_vis_final'], 4)} | "
                     f"{_ci(s.get('gap_to_exact_pct'))} | {_ci(s['ticks'])} | "
                     f"{_ci(s['compute_ms_per_agent_step'])} | {_fmt(s['msgs_per_agent_tick']['mean'])} | "
                     f"{_fmt(s['bytes_per_agent_tick']['mean'], 4)} | {s['violations']} | "
                     f"{s['collisions']} | {s['converged']}/{s['runs'] - s['failed']} | "
                     f"{_fmt(left)} |")
    L += ["", "Sweep times: " + ", ".join(f"{k} {v['wall_s'] / 60:.1f} min" for k, v in reps.items())
          + f" ({any_rep['workers']} workers).", ""]
    return L


def _runtime_pooled(traffic, ctl: str) -> dict | None:
    """Mean over the scenes of the runtime's per agent-tick counters (authenticated)."""
    rows = [r for r in traffic if r["controller"] == ctl]
    if not rows:
        return None
    return {k: float(np.mean([r["agent"][k] for r in rows]))
            for k in ("sent_msgs", "sent_bytes", "extra_msgs", "extra_bytes", "queries")}


def _render_traffic(st, traffic) -> list[str]:
    if not traffic:
        return []
    L = ["### Traffic over the runtime, measured", "",
         f"vlvc, exact and lu over the runtime (`viscover run --transport memory`, lockstep, "
         f"{st.runtime_steps} ticks from each scene's shipped start): the agents' own "
         f"counters (`Stats`, the run summary), per agent-tick = total / (N x (ticks + 1)). "
         f"'all sent' is every message an agent put on the bus: positions, the second "
         f"exchange (exact: a `Frontier` to each Voronoi neighbour; lu: a `View` to every "
         f"agent it knows, and replies), discovery queries. Authenticated = the default "
         f"(per-agent keys, every message sealed); plain = `--insecure`. Beside them, the "
         f"sweep's count of the same run (same trajectory, exact without its step limit as "
         f"the runtime runs it; idealised receivers, no discovery): the sweep is what "
         f"Table I uses for every start.", "",
         "| scene | controller | second exchange: msgs, bytes (auth) | all sent: msgs, "
         "bytes (auth) | all sent bytes (plain) | discovery queries | sweep: msgs, bytes "
         "(auth) | sweep: second exchange msgs, bytes (plain) | same trajectory (max "
         "deviation) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in traffic:
        a, o, w = r["agent"], r["off"], r["sweep"]
        L.append(f"| {r['scene']} | {r['controller']} | {a['extra_msgs']:.2f}, "
                 f"{a['extra_bytes']:.0f} | {a['sent_msgs']:.2f}, {a['sent_bytes']:.0f} | "
                 f"{o['sent_bytes']:.0f} | {a['queries']:.2f} | "
                 f"{w['msgs_per_agent_tick']:.2f}, {w['sealed_bytes_per_agent_tick']:.0f} | "
                 f"{w['extra_msgs_per_agent_tick']:.2f}, {w['extra_bytes_per_agent_tick']:.0f} | "
                 f"{r['same_trajectory']:.2g} |")
    L += ["", "Mean over the scenes, authenticated, per agent-tick: " + "; ".join(
        f"{c}: {_fmt(p['sent_msgs'])} msgs, {_fmt(p['sent_bytes'], 4)} B sent, of them "
        f"{_fmt(p['extra_msgs'])} msgs, {_fmt(p['extra_bytes'], 4)} B the second exchange"
        for c in RUNTIME_CONTROLLERS if (p := _runtime_pooled(traffic, c))) + ".", ""]
    return L


def _render_angles(reps) -> list[str]:
    from viscover.tools.sweep import t_interval

    L = ["### Assumption 1 in one number", "",
         "The angle between the exact gradient (frontier terms included) and the approximate "
         "one 2M(p - c) of eq. (10), along the Table I vlvc runs: at every fifth tick, per "
         "agent, counted only while that agent still moves (|c - p| >= 10 x the tolerance). "
         "Near convergence the approximate gradient vanishes and its direction is noise, so "
         "the angle at the end (last column) says nothing about Assumption 1; it is shown "
         "to make that visible. Mean over runs of each run's mean, 95 % CI.", "",
         "| scene | while moving (deg) | samples | at the start | at the end |",
         "|---|---|---|---|---|"]
    allm, alls, alle = [], [], []
    for scene, rep in reps.items():
        runs = [r for r in rep["runs"] if r["controller"] == "vlvc" and not r["failed"]]
        if not runs or "angle_deg" not in runs[0]:
            continue
        s = rep["summary"]["vlvc"]
        allm += [r["angle_deg"] for r in runs if r["angle_deg"] is not None]
        alls += [r["angle_deg_start"] for r in runs if r["angle_deg_start"] is not None]
        alle += [r["angle_deg_final"] for r in runs if r["angle_deg_final"] is not None]
        L.append(f"| {scene} | {_ci(s['angle_deg'])} | {sum(r['angle_samples'] for r in runs)} | "
                 f"{_ci(s['angle_deg_start'])} | {_ci(s['angle_deg_final'])} |")
    L.append(f"| **all** | **{_ci(t_interval(allm))}** | | {_ci(t_interval(alls))} | "
             f"{_ci(t_interval(alle))} |")
    return L + [""]


def _render_fig3(f3) -> list[str]:
    r = f3["runs"]
    g = f3["exact_at_p_star"]
    L = ["### Fig. 3: approaching a concave corner", "",
         f"An L-shaped corridor (arms 4 x 1) whose only concave corner is at "
         f"({f3['corner'][0]:g}, {f3['corner'][1]:g}); Q_delta has an arc of radius "
         f"{f3['delta']:g} there; symmetric about y = x; one agent; phi = 1; "
         f"D = {f3['penalty']:.4g} (the default, the bounding box's diagonal). "
         f"(`tools.paper.corner_problem`.)", "",
         f"* **The unstable equilibrium (Fig. 3b).** On the axis the VLVC's centroid equals "
         f"the agent at p* = ({f3['p_star'][0]:.5f}, {f3['p_star'][1]:.5f}), "
         f"{f3['dist_to_arc']:.4f} from the arc: the approximate gradient there is "
         f"({f3['approx_at_p_star'][0]:.2g}, {f3['approx_at_p_star'][1]:.2g}) (zero by "
         f"symmetry). The exact gradient at p* is ({g[0]:.5g}, {g[1]:.5g}): its component "
         f"across the axis is {f3['exact_normal_at_p_star']:.2g} (zero by symmetry), along "
         f"the axis {f3['exact_axial_at_p_star']:.5g}, pointing to the corner, so exact "
         f"descent moves away from the corner along the axis.",
         f"* **Two stable minima of eq. (10) (Fig. 3c).** vlvc from below the axis ends at "
         f"({r['vlvc from below the axis']['final'][0]:.4f}, {r['vlvc from below the axis']['final'][1]:.4f}) "
         f"({r['vlvc from below the axis']['side']}, H_vis {r['vlvc from below the axis']['H_final']:.4g}), "
         f"from above at ({r['vlvc from above the axis']['final'][0]:.4f}, "
         f"{r['vlvc from above the axis']['final'][1]:.4f}) ({r['vlvc from above the axis']['side']}); "
         f"started exactly on the axis it walks to p*, stays within 0.01 of it for "
         f"{r['vlvc from on the axis']['ticks_near_p_star']} ticks and then leaves to the "
         f"{r['vlvc from on the axis']['side']} (floating-point rounding breaks the symmetry, "
         f"as the paper says).",
         f"* **The exact objective's minimum near Fig. 3b.** exact (adaptive step) from below, "
         f"above and on the axis ends at "
         + ", ".join(f"({r[f'exact from {s}']['final'][0]:.4f}, {r[f'exact from {s}']['final'][1]:.4f})"
                     for s in ("below the axis", "above the axis", "on the axis"))
         + f" ({', '.join(sorted({r[f'exact from {s}']['side'] for s in ('below the axis', 'above the axis', 'on the axis')}))}), H_vis "
         f"{r['exact from below the axis']['H_final']:.4g}; vlvc's minima are "
         f"{(r['vlvc from below the axis']['H_final'] / r['exact from below the axis']['H_final'] - 1) * 100:.0f} % "
         f"above that. On the axis the least H_vis is at a = "
         f"{f3['exact_min_axis'][0]:.3f} ({f3['H_exact_min_axis']:.4g}), "
         f"{(f3['p_star'][0] - f3['exact_min_axis'][0]) * math.sqrt(2):.3f} from p*: the edge "
         f"of the region from which the whole corridor is visible. There H_vis has a kink "
         f"(the frontier term jumps from 0 to ~10^3), not a smooth minimum; exact's steps "
         f"vanish there while |dH/dp| / 2M stays "
         f"{_fmt(r['exact from below the axis']['final_gradient_speed'])}.",
         f"* **Along the arc** of radius {f3['rho']:.3f} about the corner through p*, H_vis has "
         + ("its maximum at the axis" if f3["arc_max_at_axis"] else "no maximum at the axis")
         + f" and minima at {', '.join(f'{a:.1f}' for a in f3['arc_minima_deg'])} deg (kinks "
         f"again). So p* is no stationary point of H_vis at all (its exact gradient is "
         f"{f3['exact_axial_at_p_star']:.4g} along the axis), and across the axis both "
         f"gradients push away from it. The paper's \"exact would converge close to Fig. 3b\" "
         f"holds for descent from these starts because the axial component dominates.", "",
         "![Fig. 3 profiles](fig3-profiles.png)", "",
         "![Fig. 3 trajectories](fig3-trajectories.png)", ""]
    return L


def _render_convergence(st, conv) -> list[str]:
    runs = conv["runs"]
    bad = [r for r in runs if not r["converged"] or r["failed"]]
    L = ["### Convergence of 1,000 random starts", "",
         f"\"In all our simulations, there was no situation where positions did not "
         f"converge\": vlvc from {len(runs)} random starts, {conv['per_scene']} per shipped "
         f"scene (half uniform in Q_delta, seed {st.seed + 1}; half clustered in a corner, "
         f"seed {st.seed + 2}), step limit {conv['steps']}, tolerance max |c - p| < the "
         f"scenario's (1e-3).", "",
         "| scene | start | runs | converged | not converged | ticks (mean, max) | "
         "violations |", "|---|---|---|---|---|---|---|"]
    keys = sorted({(r["scene"], r["mode"]) for r in runs},
                  key=lambda k: (st.scenes.index(k[0]), k[1]))
    for scene, mode in keys:
        rs = [r for r in runs if r["scene"] == scene and r["mode"] == mode]
        ticks = [r["ticks"] for r in rs if r["converged"]]
        L.append(f"| {scene} | {mode} | {len(rs)} | {sum(r['converged'] for r in rs)} | "
                 f"{sum(not r['converged'] for r in rs)} | "
                 f"{_fmt(float(np.mean(ticks)) if ticks else None)}, {max(ticks) if ticks else '–'} | "
                 f"{sum(r['violations'] for r in rs)} |")
    L += ["", f"**{len(bad)} of {len(runs)} starts did not converge within {conv['steps']} "
          f"steps.**", ""]
    if bad:
        L += ["| scene | start | index | final max \\|c - p\\| | at 80 % of the run | "
              "agents whose last step was cut to the cell | H_vis |", "|---|---|---|---|---|---|---|"]
        for r in bad[:30]:
            L.append(f"| {r['scene']} | {r['mode']} | {r['start']['index']} | "
                     f"{_fmt(r['final_error'])} | {_fmt(r['error_at_80pct'])} | "
                     f"{r['final_clipped']} | {_fmt(r['H_vis_final'], 5)} |")
        if len(bad) > 30:
            L.append(f"| ... | {len(bad) - 30} more | | | | | |")
        L += ["", f"The first of them (re-run from its start, deterministic):", "",
              f"![a start that did not converge]({conv['png']})", ""]
    return L


def _render_progression(prog) -> list[str]:
    L = ["### H_vis progression of scenes A and C (Figs. 6 and 10)", "",
         "In process from the shipped starts (equal to the distributed runs to 1e-9); exact "
         "(adaptive step) dashed for comparison.", ""]
    for scene, p in prog.items():
        L += [f"* {scene}: H_vis {p['first']:.5g} -> {p['last']:.5g} in {p['steps']} steps "
              f"({'converged' if p['converged'] else 'not converged'}); it rose at "
              f"{p['rises']} steps" + (f" (first at step {p['first_rise']})" if p["rises"] else
                                        " (monotone)")
              + f"; exact ends at {p['exact_last']:.5g}.", "",
              f"![H_vis {scene}]({p['png']})", ""]
    return L


def _render_claims(st, rows, reps) -> list[str]:
    vl = [r for rep in reps.values() for r in rep["runs"] if r["controller"] == "vlvc"]
    agent_ticks = sum((r["ticks"] + 1) * len(r["start"]["positions"]) for r in vl)
    L = ["## Claims", "",
         "### Theorem 1: trajectories never leave Q_delta", "",
         f"In the Table I sweep vlvc had {sum(r['violations'] for r in vl)} violations in "
         f"{agent_ticks} agent-ticks ({len(vl)} runs).", ""]
    if not rows:
        return L + ["(distributed runs skipped)", ""]
    how = ("agents as processes over zenoh" if st.transport == "zenoh" else
           "the same agent and world cores in one process over the in-memory bus, which "
           "sends the same messages and writes the same MCAP")
    L += [f"Distributed runs ({how}, authenticated, lockstep, MCAP beside this file "
          f"as `<scene>-<controller>.mcap`, not committed), step limit "
          f"{st.steps if st.steps is not None else 'the scenario max_steps'}:", "",
          "| scene | controller | least distance to dQ over the run | delta | violations | collisions "
          "| least distance between two robots | contacts (pair-ticks closer than 2R) |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['scene']} | {r['controller']} | {r['min_clearance']:.6f} | {r['delta']} | "
                 f"{r['violations']} | {r['collisions']} | {_fmt(r.get('min_separation'), 4)} | "
                 f"{r.get('contacts', '–')} (R = {_fmt(r.get('robot_radius'))}) |")
    L += ["", "### Convergence", "",
          "| scene | controller | ticks | converged | max \\|c − p\\| at the end | Q_delta seen at the end |",
          "|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['scene']} | {r['controller']} | {r['ticks']} | "
                 f"{'yes' if r['converged'] else 'no'} | {_fmt(r['final_max_error'])} | "
                 f"{r['seen_fraction']:.1%} |")
    L += ["", "### H_vis progression (vlvc)", "",
          "The control law is an approximate gradient (Assumption 1), so H_vis need not "
          "decrease; the paper reports scene A decreasing and scene C rising at times.", "",
          "| scene | H_vis first | H_vis last | monotone | rises at ticks (first 10) |",
          "|---|---|---|---|---|"]
    for r in rows:
        if r["controller"] == "vlvc":
            L.append(f"| {r['scene']} | {r['H_first']:.6g} | {r['H_last']:.6g} | "
                     f"{'yes' if r['H_monotone'] else 'no'} | {r['H_rises_at'] or '–'} |")
    L += ["", "### Range-limited pruning", "",
          "| scene | controller | largest distance between two agents that exchanged positions | 2r | position msgs / agent-tick (runtime) |",
          "|---|---|---|---|---|"]
    for r in rows:
        two_r = 2 * r["sensing_range"] if r["sensing_range"] else None
        L.append(f"| {r['scene']} | {r['controller']} | {r['max_exchange_distance']:.4f} | "
                 f"{_fmt(two_r)} | {r['pos_msgs_per_agent_tick']:.2f} |")
    return L + [""]


def _render_findings(st, reps, f3, conv, prog, traffic=()) -> list[str]:
    """Where the measurements agree with the paper and where they do not, from the data."""
    L = ["## What agrees with the paper, and what does not", ""]
    if {"vlvc", "exact", "lu"} <= set(st.table_controllers):
        per = {}
        for scene, rep in reps.items():
            s = rep["summary"]
            per[scene] = {c: s[c]["gap_to_exact_pct"]["mean"] for c in ("vlvc", "lu")}
        better = [k for k, v in per.items() if v["vlvc"] is not None and v["vlvc"] < -0.5]
        worse = [k for k, v in per.items() if v["vlvc"] is not None and v["vlvc"] > 0.5]
        L.append("* **Optimality.** The paper ranks exact (Marier et al.) above vlvc and lu. "
                 "Measured, vlvc's final H_vis is above exact's (mean gap > 0.5 %) on "
                 f"{', '.join(worse) or 'no scene'} and below it (< -0.5 %) on "
                 f"{', '.join(better) or 'no scene'}. "
                 + ("So exact is **not** uniformly better: descent with the exact gradient "
                    "stops at kinks of H_vis (its steps vanish where the gradient jumps), which "
                    "on the larger maps are worse configurations than vlvc's. "
                    if better else "")
                 + "Per-scene gaps of vlvc: "
                 + ", ".join(f"{k} {_fmt(v['vlvc'])} %" for k, v in per.items())
                 + "; of lu: " + ", ".join(f"{k} {_fmt(v['lu'])} %" for k, v in per.items()) + ".")
        cpu = {c: _pooled(reps, c, "compute_ms_per_agent_step")[0]["mean"] for c in ("vlvc", "exact", "lu")}
        byt = {c: _pooled(reps, c, "bytes_per_agent_tick")[0]["mean"] for c in ("vlvc", "exact", "lu")}
        L.append(f"* **Computation.** CPU per agent-step (pooled means): vlvc {_fmt(cpu['vlvc'])} ms, "
                 f"exact {_fmt(cpu['exact'])} ms, lu {_fmt(cpu['lu'])} ms: "
                 + ("vlvc is the cheapest, as the paper says."
                    if cpu["vlvc"] <= min(cpu["exact"], cpu["lu"]) else
                    "vlvc is **not** the cheapest."))
        L.append(f"* **Communication.** Bytes per agent-tick (pooled means): vlvc {_fmt(byt['vlvc'], 4)}, "
                 f"exact {_fmt(byt['exact'], 4)}, lu {_fmt(byt['lu'], 4)}: "
                 + ("vlvc sends the least, as the paper says"
                    if byt["vlvc"] <= min(byt["exact"], byt["lu"]) else "vlvc does **not** send the least")
                 + "; exact's pieces are small, so its margin over vlvc is the second message per "
                   "neighbour, not the volume; lu's views grow with what an agent sees.")
        rt = {c: _runtime_pooled(traffic, c) for c in ("vlvc", "exact", "lu")}
        if all(rt.values()):
            least = min(rt, key=lambda c: rt[c]["sent_bytes"])
            L.append(f"* **Communication over the runtime** (measured counters, "
                     f"authenticated, {st.runtime_steps} ticks): vlvc "
                     f"{_fmt(rt['vlvc']['sent_bytes'], 4)} B, exact "
                     f"{_fmt(rt['exact']['sent_bytes'], 4)} B, lu {_fmt(rt['lu']['sent_bytes'], 4)} B "
                     f"per agent-tick ({_fmt(rt['vlvc']['sent_msgs'])}, "
                     f"{_fmt(rt['exact']['sent_msgs'])}, {_fmt(rt['lu']['sent_msgs'])} messages): "
                     + ("vlvc sends the least, as the paper says." if least == "vlvc" else
                        f"**{least}, not vlvc, sends the least**."))
    vl = [r for rep in reps.values() for r in rep["runs"] if r["controller"] == "vlvc"]
    L.append(f"* **Theorem 1.** {sum(r['violations'] for r in vl) + sum(r['violations'] for r in conv['runs'])} "
             f"violations of Q_delta by vlvc over the {len(vl)} Table I runs and the "
             f"{len(conv['runs'])} convergence runs"
             + (", as the paper says" if not sum(r['violations'] for r in vl) else
                ": **the paper's Theorem 1 fails here**")
             + "; the baselines: lloyd " + ("leaves Q_delta" if sum(
                 r["violations"] for rep in reps.values() for r in rep["runs"]
                 if r["controller"] == "lloyd") else "stayed in Q_delta in these runs")
             + " (Table I); projected and exact are kept in Q_delta by a projection.")
    bad = [r for r in conv["runs"] if not r["converged"]]
    L.append(f"* **Convergence.** {len(bad)} of {len(conv['runs'])} random starts did not "
             f"converge within {conv['steps']} steps"
             + (": the paper's \"no situation where positions did not converge\" does not "
                "hold for all of them (see the table and the figure above)." if bad else
                ", as the paper says."))
    if f3:
        ok = f3["approx_vanishes"] and f3["vlvc_two_minima"] and f3["exact_on_axis"]
        L.append("* **Fig. 3.** " + ("Reproduced: " if ok else "**Not** reproduced in full: ")
                 + f"eq. (10) {'has' if f3['approx_vanishes'] else 'has no'} equilibrium on the "
                 f"axis ({f3['dist_to_arc']:.3f} from the arc), vlvc from the two sides "
                 f"{'ends in the two mirror stable minima, one in each arm' if f3['vlvc_two_minima'] else 'does not end in two mirror minima'}, "
                 f"exact descent {'converges on the axis near Fig. 3b' if f3['exact_on_axis'] else 'does not stay on the axis'}. "
                 "Different from the paper's picture: vlvc's stable minima are not on the arc "
                 "but a unit into the arms, the exact minimum is a kink of H_vis (no zero "
                 "gradient), and p* is no stationary point of H_vis"
                 + (" (along the arc through it H_vis has a maximum)." if f3["arc_max_at_axis"]
                    else "."))
    for scene, p in prog.items():
        paper = {"scene_a": "decreases", "scene_c": "rises at times"}[scene]
        L.append(f"* **H_vis in {scene}** (paper: {paper}): rose at {p['rises']} of "
                 f"{p['steps']} steps.")
    return L + [""]


# --------------------------------------------------------------------------- CLI

def cmd_paper(args) -> int:
    from viscover.control.cliargs import read_json
    from viscover.tools.fileio import CliError

    robots = None
    if args.robots is not None:
        robots = read_json(args.robots)
        tables = ("dynamics", "contacts", "noise", "loss")
        ok = isinstance(robots, dict) and any(t in robots for t in tables) and all(
            isinstance(robots[t], list) and all(isinstance(r, dict) and "scene" in r
                                                for r in robots[t])
            for t in tables if t in robots)
        if not ok:
            raise CliError(f"--robots {args.robots}: not a robots.json (tables "
                           f"{', '.join(tables)}: lists of rows with a scene)")
    kw = dict(workers=args.workers, transport=args.transport, starts=args.starts, seed=args.seed)
    if args.quick:
        st = PaperSettings.quick(**kw)
    else:
        st = PaperSettings(**{k: v for k, v in kw.items() if v is not None})
    t0 = time.perf_counter()

    def say(line):
        if not args.quiet:
            print(f"[{(time.perf_counter() - t0) / 60:6.1f} min] {line}", file=sys.stderr,
                  flush=True)

    scenes = args.scenes.split(",") if args.scenes else None
    ctls = args.controllers.split(",") if args.controllers else None
    report = run_paper(Path(args.out), scenes=scenes, controllers=ctls, steps=args.steps,
                       settings=st, progress=say, robots=robots)
    if args.json:
        sys.stdout.write((report.parent / "report.json").read_text())
    else:
        print(f"wrote {report} in {(time.perf_counter() - t0) / 60:.1f} min")
    return 0


def add_commands(sub) -> None:
    from viscover.control import cliargs as ca

    p = sub.add_parser("paper", help="reproduce the paper's claims and a measured Table I",
                       description="Run every shipped scene with vlvc, lloyd, projected over "
                                   "zenoh, sweep every controller (vlvc, lu, exact, lloyd, "
                                   "projected) from random starts in process, reproduce Fig. 3, "
                                   "and write DIR/report.md with figures, claims and Table I "
                                   "(and every number in DIR/report.json). The full report "
                                   "takes about an hour on 2 cores with --transport memory; "
                                   "--quick minutes.")
    p.add_argument("--out", default="out/paper", metavar="DIR", type=ca.OutputDir(),
                   help="folder of the report, its figures and report.json (default out/paper)")
    p.add_argument("--scenes", type=ca.ChoiceList(SCENES),
                   help="comma-separated subset of the shipped scenes")
    p.add_argument("--controllers", type=ca.ChoiceList(CONTROLLERS),
                   help="distributed runs: comma-separated subset of " + ",".join(CONTROLLERS))
    p.add_argument("--steps", type=ca.positive_int, metavar="N",
                   help="tick limit of the distributed runs (default: the scenario's)")
    p.add_argument("--starts", type=ca.Number(integer=True, minimum=1, maximum=100000), metavar="K",
                   help="Table I: random starts per scene (default 20)")
    p.add_argument("--seed", type=ca.nonnegative_int, metavar="S",
                   help="seed of the random starts (default 0)")
    p.add_argument("--workers", metavar="W",
                   type=ca.Number(integer=True, minimum=1, maximum=ca.MAX_WORKERS),
                   help="processes for the sweeps (default: the machine's cores)")
    p.add_argument("--transport", default="zenoh", choices=["zenoh", "memory"],
                   help="distributed runs: zenoh (agents as processes, default) or memory "
                        "(the same cores in one process: the same messages and MCAP, faster)")
    p.add_argument("--robots", metavar="ROBOTS.json", type=ca.InputFile(text=True),
                   help="add the robot models' tables from a recorded robots.json "
                        "(python -m viscover.benchmarks.bench_robots; docs/robots.json)")
    p.add_argument("--quick", action="store_true",
                   help="two scenes, 40 ticks, 2 starts, 8 convergence starts: a smoke test")
    p.add_argument("--json", action="store_true",
                   help="print report.json (every number of the report) instead of a line")
    p.set_defaults(func=cmd_paper)
