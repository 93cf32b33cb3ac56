"""viscover against peers, timed in the same call (``make bench-peer``).

1. KumarRobotics' CoverageControl (``pip install coverage-control``, C++ with OpenMP) on
   its own default problem: a 1024 x 1024 convex world, 32 Gaussians (sigma 40-50,
   scale 6-10), N robots placed by its generator. Its DecentralizedCVT and
   CentralizedCVT steps (``ComputeActions``: every robot's Voronoi cell and centroid on
   the grid map, OpenMP over the robots) are timed per robot-step; viscover computes
   every agent's exact cell on the same world (the same Gaussians and robot positions,
   each Gaussian as scale * N(mean, sigma^2), no map) per agent-cell, on one thread.
   The steps and viscover's passes alternate, so both see the same machine load.
   N = 16, 32, 64.
2. A CGAL + GEOS pipeline from Python on the shipped scenes: CGAL's visibility polygon
   (``pip install pyvispoly``; its query object built once per scene, as our
   Environment is), GEOS intersection with the agent's Voronoi cell (one
   ``voronoi_polygons`` call per scene, its cost shared among the agents) and, with a
   range, with the disc; area and centroid from GEOS. viscover's cell also has the
   exact moments of the scene's density.

coverage-control's package ``__init__`` imports torch, torch_geometric and torchvision
for its learning helpers. None is needed for the CVT algorithms, so this benchmark puts
stand-in modules for them in ``sys.modules`` before the import instead of installing
torch (an optional benchmark dependency, not a project one). A peer that cannot be
imported is reported in one line. Medians of wall-clock time; prints, asserts nothing.
"""

from __future__ import annotations

import contextlib
import glob
import os
import sys
import tempfile
import time
import types

import numpy as np

from viscover.control import cliargs as ca
from viscover.control.problem import load_scenario, parse_scenario
from viscover.geometry import compute_cell

__all__ = ["import_coverage_control", "coveragecontrol_rows", "pipeline_rows", "main"]


#: viscover's clearance on CoverageControl's world (its robots are points).
_DELTA = 1e-3


class _Anything:
    """Any attribute, any call: enough for annotations and decorators at import time."""

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Anything()

    def __call__(self, *args, **kwargs):
        return _Anything()


class _StandIn(types.ModuleType):
    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Anything()


def import_coverage_control():
    """coverage_control's C++ core (Parameters, CoverageSystem, the CVT classes), with
    stand-ins for torch, torch_geometric and torchvision if they are not installed.
    Returns the module, or raises ImportError with the reason."""
    for name in ("torch", "torch_geometric", "torchvision"):
        try:
            __import__(name)
        except ImportError:
            sys.modules[name] = _StandIn(name)
    import coverage_control._core as core  # noqa: E402  (after the stand-ins)

    return core


def _world_of(core, system, n: int) -> dict:
    """The viscover scenario of a CoverageSystem: its Gaussians and robot positions."""
    fd, path = tempfile.mkstemp(suffix=".txt")
    os.close(fd)
    try:
        system.GetWorldIDFObject().WriteDistributions(path)
        with open(path) as fh:
            tok = fh.read().split()
    finally:
        os.unlink(path)
    comps = []
    k = 0
    while k < len(tok):
        if tok[k] != "CircularBND":
            raise ValueError(f"unexpected feature {tok[k]!r} in CoverageControl's world")
        x, y, sigma, scale = map(float, tok[k + 1:k + 5])
        k += 5
        # CoverageControl's feature is scale * N(mean, sigma^2): its peak is scale / 2 pi s^2
        comps.append({"mean": [x, y], "variance": [sigma * sigma] * 2,
                      "peak": scale / (2.0 * np.pi * sigma * sigma)})
    side = float(core.Parameters().pWorldMapSize)
    # CoverageControl's robots have no radius and may stand on the wall; ours keep
    # delta = 1e-3 from it, so a robot closer than that moves in (by 2e-3 at most)
    agents = np.clip(np.array([list(map(float, q)) for q in system.GetRobotPositions()]),
                     2 * _DELTA, side - 2 * _DELTA).tolist()
    return {"name": f"coveragecontrol-{n}", "delta": _DELTA,
            "boundary": [[0, 0], [side, 0], [side, side], [0, side]], "obstacles": [],
            "density": {"kind": "gaussian_mixture", "base": 0.0, "components": comps},
            "agents": agents}


def _viscover_pass(pb) -> list[float]:
    """One cell per agent (each given all the others): seconds per cell."""
    pos = np.asarray(pb.scenario.agents, dtype=float)
    ts = []
    for i in range(len(pos)):
        others = np.delete(pos, i, axis=0)
        t0 = time.perf_counter()
        compute_cell(pb.env, pos[i], others, density=pb.density)
        ts.append(time.perf_counter() - t0)
    return ts


@contextlib.contextmanager
def _quiet_stderr():
    """File descriptor 2 to /dev/null for the duration: CoverageControl's C++ prints
    "CUDA error ... No CUDA device found" on a machine without a GPU, then uses the CPU."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def coveragecontrol_rows(sizes=(16, 32, 64), *, steps: int = 10) -> list[dict]:
    """Per robot-step (CoverageControl) and per agent-cell (viscover) medians, in ms.

    The three are interleaved (a DecentralizedCVT step, a CentralizedCVT step, a
    viscover pass over all agents, and again), so that all see the same machine load."""
    core = import_coverage_control()
    rows = []
    for n in sizes:
        params = core.Parameters()
        params.pNumRobots = n
        with _quiet_stderr():  # its world generator probes for CUDA and complains
            system = core.CoverageSystem(params, params.pNumGaussianFeatures, 0, n)
        pb = parse_scenario(_world_of(core, system, n))
        runs = {}
        for name in ("DecentralizedCVT", "CentralizedCVT"):
            env = core.CoverageSystem(params, system.GetWorldIDFObject(),
                                      system.GetRobotPositions())
            runs[name] = (env, getattr(core, name)(params, env), [])
        ours = []
        _viscover_pass(pb)  # warm-up (scipy import, caches)
        for _ in range(steps):
            for name, (env, alg, ts) in runs.items():
                t0 = time.perf_counter()
                alg.ComputeActions()
                ts.append(time.perf_counter() - t0)
                if env.StepActions(alg.GetActions()):
                    raise RuntimeError(f"CoverageControl refused a {name} step")
            ours += _viscover_pass(pb)
        row = {"robots": n, "gaussians": len(pb.density.peaks),
               "viscover": float(np.median(ours)) * 1e3}
        for name, (_, _, ts) in runs.items():
            row[name] = float(np.median(ts)) / n * 1e3
        rows.append(row)
    return rows


def _cgal_calculator(pyvispoly, env):
    if len(env.components) != 1:
        raise ValueError("one Q_delta component expected")
    comp = env.components[0]

    def ring(coords):
        return [pyvispoly.Point(float(x), float(y)) for x, y in np.asarray(coords)[:-1]]

    return pyvispoly.VisibilityPolygonCalculator(pyvispoly.PolygonWithHoles(
        ring(comp.exterior.coords), [ring(h.coords) for h in comp.interiors]))


def pipeline_rows(paths=None, *, repeat: int = 7, clock=time.perf_counter) -> list[dict]:
    """CGAL visibility + GEOS intersection vs viscover, per agent-cell (ms), per scene.

    ``clock`` times both sides (both run on this one thread): wall-clock time by
    default; ``time.thread_time`` counts only this thread's CPU, which a machine shared
    with other jobs disturbs less. The two alternate in going first for each agent (the
    second of a pair runs on warmer caches: ~5 % on the small scenes)."""
    import pyvispoly
    import shapely
    from shapely.geometry import Point, Polygon

    rows = []
    for path in paths or sorted(glob.glob("scenarios/*.json")):
        pb = load_scenario(path)
        env = pb.env
        calc = _cgal_calculator(pyvispoly, env)
        pos = np.asarray(pb.scenario.agents, dtype=float)
        r = pb.scenario.sensing_range
        frame = shapely.box(*env.free.bounds).buffer(env.scale)
        t_peer, t_ours = [], []

        def peer(p):
            t0 = clock()
            vis = calc.compute_visibility_polygon(pyvispoly.Point(float(p[0]), float(p[1])))
            seen = Polygon([(float(q.x()), float(q.y())) for q in vis.boundary()])
            mine = next(c for c in vor if c.contains(Point(p[0], p[1])))
            cell = seen.intersection(mine)
            if r is not None:
                cell = cell.intersection(Point(p[0], p[1]).buffer(r, quad_segs=16))
            _ = (cell.area, cell.centroid)
            t_peer.append(clock() - t0 + shared)

        def ours(p, others):
            t0 = clock()
            compute_cell(env, p, others, density=pb.density, sensing_range=r)
            t_ours.append(clock() - t0)

        for k in range(repeat):
            t0 = clock()
            vor = list(shapely.voronoi_polygons(shapely.MultiPoint(pos), extend_to=frame).geoms)
            shared = (clock() - t0) / len(pos)
            for i, p in enumerate(pos):
                others = np.delete(pos, i, axis=0)
                # alternate who goes first: the second call of a pair runs on warmer caches
                if (k + i) % 2:
                    ours(p, others)
                    peer(p)
                else:
                    peer(p)
                    ours(p, others)
        rows.append({"scene": path.split("/")[-1][:-5], "edges": env.n_edges,
                     "agents": len(pos), "pipeline": float(np.median(t_peer)) * 1e3,
                     "viscover": float(np.median(t_ours)) * 1e3})
    return rows


def _sizes(text: str) -> str:
    """--sizes: robot counts, or '' (no CoverageControl)."""
    return "" if text == "" else ca.IntList(minimum=2, maximum=1024)(text)


def main(argv=None) -> int:
    ap = ca.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="16,32,64", type=_sizes,
                    help="CoverageControl robot counts, 2 to 1024 ('' skips CoverageControl)")
    ap.add_argument("--steps", type=ca.positive_int, default=10,
                    help="CoverageControl steps timed")
    ap.add_argument("--repeat", type=ca.positive_int, default=7,
                    help="pipeline passes over the agents")
    ap.add_argument("--cpu-time", action="store_true",
                    help="time the pipeline comparison in this thread's CPU time, not wall-clock")
    args = ap.parse_args(argv)
    sizes = tuple(int(s) for s in args.sizes.split(",") if s)
    # the pipeline first: once CoverageControl has run, its idle OpenMP threads spin on
    # the two cores for a while, and the single-threaded timings after it swung by 2x
    try:
        prow = pipeline_rows(repeat=args.repeat,
                             clock=time.thread_time if args.cpu_time else time.perf_counter)
        missing_vispoly = None
    except ImportError as exc:
        prow, missing_vispoly = [], exc
    print("CoverageControl's default problem (1024 x 1024, 32 Gaussians), ms per robot-step "
          "/ per agent-cell:")
    try:
        rows = coveragecontrol_rows(sizes, steps=args.steps) if sizes else []
    except ImportError as exc:
        print(f"coverage-control is not installed here ({exc}); "
              "`pip install coverage-control` to compare.")
        rows = []
    if rows:
        print("| N | DecentralizedCVT | CentralizedCVT | viscover (exact) | viscover / Decentralized "
              "| viscover / Centralized |")
        print("|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['robots']} | {r['DecentralizedCVT']:.3f} ms | {r['CentralizedCVT']:.3f} ms "
                  f"| {r['viscover']:.3f} ms | {r['viscover'] / r['DecentralizedCVT']:.2f}x "
                  f"| {r['viscover'] / r['CentralizedCVT']:.2f}x |")
        at32 = [r for r in rows if r["robots"] == 32]
        if at32:
            q = at32[0]["viscover"] / at32[0]["DecentralizedCVT"]
            print(f"target: viscover per agent-cell <= DecentralizedCVT per robot-step at N = 32: "
                  f"{q:.2f}x, {'met' if q <= 1.0 else 'MISSED'}")
    print()
    print("CGAL (pyvispoly) visibility + GEOS intersection from Python vs viscover, ms per "
          f"agent-cell ({'CPU' if args.cpu_time else 'wall-clock'} time), shipped scenes:")
    if missing_vispoly is not None:
        print(f"pyvispoly is not installed here ({missing_vispoly}); `pip install pyvispoly` to "
              "compare.")
    if prow:
        print("| scene | Q_δ edges | agents | CGAL + GEOS | viscover | ratio |")
        print("|---|---|---|---|---|---|")
        for r in prow:
            print(f"| {r['scene']} | {r['edges']} | {r['agents']} | {r['pipeline']:.3f} ms "
                  f"| {r['viscover']:.3f} ms | {r['viscover'] / r['pipeline']:.2f}x |")
        worst = max(r["viscover"] / r["pipeline"] for r in prow)
        print(f"target: <= 0.5x the pipeline on every shipped scene: worst {worst:.2f}x, "
              f"{'met' if worst <= 0.5 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
