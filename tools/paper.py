"""``viscover paper``: reproduce the paper's claims and a measured Table I.

Every shipped scene is run with each controller over the distributed runtime (agents as
processes over zenoh, lockstep, recorded to MCAP); the report is computed from the logs
and written to ``DIR/report.md`` with one PNG per run. Lockstep runs are deterministic,
so the same command gives the same numbers (timings aside).
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["run_paper", "measure_run"]

SCENES = ["scene_a_convex", "scene_a", "scene_b", "scene_b_range", "scene_c", "office", "forest"]
CONTROLLERS = ["vlvc", "lloyd", "projected"]


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).resolve().parents[1],
                              timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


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


def _compute_ms(pb, positions, controller: str, repeat: int = 3) -> float:
    from viscover.control.law import control

    scn = pb.scenario
    times = []
    pos = np.asarray(positions, float)
    for i in range(len(pos)):
        others = np.delete(pos, i, 0)
        for _ in range(repeat):
            t0 = time.perf_counter()
            try:
                control(pb.env, pos[i], others, density=pb.density, gain=scn.gain, dt=scn.dt,
                        sensing_range=scn.sensing_range, controller=controller)
            except ValueError:
                continue
            times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3) if times else float("nan")


def measure_run(mcap: Path, worldsim_summary: dict, controller: str, png: Path | None) -> dict:
    """All the report's numbers for one recorded run."""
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
        "compute_ms": _compute_ms(pb, final, controller),
        "png": png.name if png is not None else None,
    }


def run_paper(out: Path, *, scenes=None, controllers=None, steps: int | None = None,
              progress=None) -> Path:
    from viscover.tools.launcher import RunOptions, run_distributed

    root = Path(__file__).resolve().parents[1]
    scenes = scenes or SCENES
    controllers = controllers or CONTROLLERS
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    total = len(scenes) * len(controllers)
    k = 0
    for scene in scenes:
        path = root / "scenarios" / f"{scene}.json"
        for ctl in controllers:
            k += 1
            if progress:
                progress(k, total, f"{scene} / {ctl}")
            mcap = out / f"{scene}-{ctl}.mcap"
            summary = run_distributed(RunOptions(scenario=str(path), record=str(mcap),
                                                 steps=steps, controller=ctl, foxglove=False),
                                      timeout=1800)
            if summary.get("worldsim_exit") != 0:
                raise RuntimeError(f"{scene}/{ctl}: worldsim exited {summary.get('worldsim_exit')}")
            rows.append(measure_run(mcap, summary, ctl, out / f"{scene}-{ctl}.png"))
    report = out / "report.md"
    report.write_text(_render(rows, scenes, controllers, steps))
    return report


def _fmt(x, nd=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, float):
        return f"{x:.{nd}g}"
    return str(x)


def _render(rows, scenes, controllers, steps) -> str:
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# viscover: the paper's claims, measured", "",
        f"Generated {now} by `viscover paper` at commit `{_commit()}` on "
        f"{platform.platform()} ({os.cpu_count()} cores, Python {platform.python_version()}). "
        f"Every run: agents as processes over zenoh, lockstep, recorded to MCAP "
        f"(`<scene>-<controller>.mcap` beside this file); step limit "
        f"{steps if steps is not None else 'the scenario max_steps'}.", "",
        "## Claims", "",
        "### Theorem 1: trajectories never leave Q_delta", "",
        "| scene | controller | least distance to dQ over the run | delta | violations | collisions |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['controller']} | {r['min_clearance']:.6f} | {r['delta']} | "
                     f"{r['violations']} | {r['collisions']} |")
    lines += ["", "### Convergence", "", "| scene | controller | ticks | converged | max \\|c − p\\| at the end |",
              "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['controller']} | {r['ticks']} | "
                     f"{'yes' if r['converged'] else 'no'} | {_fmt(r['final_max_error'])} |")
    lines += ["", "### H_vis progression (vlvc)", "",
              "The control law is an approximate gradient (Assumption 1), so H_vis need not "
              "decrease; the paper reports scene A decreasing and scene C rising at times.", "",
              "| scene | H_vis first | H_vis last | monotone | rises at ticks (first 10) |",
              "|---|---|---|---|---|"]
    for r in rows:
        if r["controller"] == "vlvc":
            lines.append(f"| {r['scene']} | {r['H_first']:.6g} | {r['H_last']:.6g} | "
                         f"{'yes' if r['H_monotone'] else 'no'} | {r['H_rises_at'] or '–'} |")
    lines += ["", "### Range-limited pruning", "",
              "| scene | controller | largest distance between two agents that exchanged positions | 2r |",
              "|---|---|---|---|"]
    for r in rows:
        two_r = 2 * r["sensing_range"] if r["sensing_range"] else None
        lines.append(f"| {r['scene']} | {r['controller']} | {r['max_exchange_distance']:.4f} | "
                     f"{_fmt(two_r)} |")
    lines += ["", "## Table I, measured (summed or averaged over the scenes)", "",
              "| controller | final H_vis (sum) | Q_delta seen (mean) | violations + collisions | "
              "compute per agent-step (median) | position msgs / agent-tick | bytes / agent-tick | "
              "ticks (sum) | converged |", "|---|---|---|---|---|---|---|---|---|"]
    for ctl in controllers:
        rs = [r for r in rows if r["controller"] == ctl]
        if not rs:
            continue
        lines.append(
            f"| {ctl} | {sum(r['H_last'] for r in rs):.6g} | "
            f"{np.mean([r['seen_fraction'] for r in rs]):.1%} | "
            f"{sum(r['violations'] + r['collisions'] for r in rs)} | "
            f"{np.nanmedian([r['compute_ms'] for r in rs]):.2f} ms | "
            f"{np.mean([r['pos_msgs_per_agent_tick'] for r in rs]):.2f} | "
            f"{np.mean([r['pos_bytes_per_agent_tick'] for r in rs]):.0f} | "
            f"{sum(r['ticks'] for r in rs)} | {sum(r['converged'] for r in rs)}/{len(rs)} |")
    lines += ["", "H_vis is always evaluated with the paper's definition (VLVCs of the final "
              "positions), so the rows compare like with like. `lloyd` = Cortés et al. 2004 "
              "naively (Voronoi ∩ Q, no visibility, no contraction); `projected` = centroid of "
              "the visible Voronoi cell projected onto Q_delta, straight-line motion, no "
              "planner. Baselines' collisions are counted by worldsim, not prevented.", "",
              "## Figures", ""]
    for r in rows:
        lines += [f"### {r['scene']} — {r['controller']}", "", f"![{r['scene']} {r['controller']}]({r['png']})", ""]
    return "\n".join(lines) + "\n"


def cmd_paper(args) -> int:
    from viscover.tools.fileio import CliError

    scenes = args.scenes.split(",") if args.scenes else None
    for s in scenes or []:
        if s not in SCENES:
            raise CliError(f"--scenes: unknown scene {s!r} (known: {', '.join(SCENES)})")
    ctls = args.controllers.split(",") if args.controllers else None
    for c in ctls or []:
        if c not in CONTROLLERS:
            raise CliError(f"--controllers: unknown controller {c!r}")
    if args.quick:
        scenes = scenes or ["scene_a", "scene_b_range"]
        steps = args.steps or 40
    else:
        steps = args.steps
    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=len(scenes or SCENES) * len(ctls or CONTROLLERS), file=sys.stderr,
                   unit="run")

    def prog(k, n, what):
        if bar is not None:
            bar.n = k - 1
            bar.set_description(what)
            bar.refresh()
        else:
            print(f"[{k}/{n}] {what}", file=sys.stderr, flush=True)

    try:
        report = run_paper(Path(args.out), scenes=scenes, controllers=ctls, steps=steps,
                           progress=prog)
    finally:
        if bar is not None:
            bar.close()
    print(f"wrote {report}")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("paper", help="reproduce the paper's claims and a measured Table I",
                       description="Run every shipped scene with each controller over zenoh and "
                                   "write DIR/report.md with figures, claims and Table I.")
    p.add_argument("--out", default="out/paper", metavar="DIR")
    p.add_argument("--scenes", help="comma-separated subset of the shipped scenes")
    p.add_argument("--controllers", help="comma-separated subset of vlvc,lloyd,projected")
    p.add_argument("--steps", type=int, help="tick limit per run (default: the scenario's)")
    p.add_argument("--quick", action="store_true", help="two scenes, 40 ticks: a smoke test")
    p.set_defaults(func=cmd_paper)
