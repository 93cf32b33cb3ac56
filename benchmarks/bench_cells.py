"""Time per agent-cell (Voronoi polygon + local walls + visibility + exact moments).

``viscover bench cells SCENARIO`` times one scene; ``python -m viscover.benchmarks.bench_cells``
(``make bench``) runs the suite and prints one table:

* every shipped scene, with its own density and range;
* generated swarms (``tools.scenegen``, 4 area units per agent) in a square room and in a
  strip of fixed height, from 16 to 4,096 agents, without and with a sensing range;
  each agent is given *every* other agent as a neighbour (the worst case for the
  Voronoi step), and the brute-force construction (``cull=False``, every edge swept)
  is timed in the same call for comparison;
* the fitted exponent a of per-agent cost ~ N^a per family (near 0 when cells are
  local), and the strip target: 1,024 agents within 1.3x of 64 at the same density.

Medians of wall-clock time over ``--repeat`` calls per sampled agent; the machine is
shared, so ratios are measured in the same run. Prints; asserts nothing.
"""

from __future__ import annotations

import argparse
import glob
import json
import time

import numpy as np

from viscover.control.problem import Problem, load_scenario, parse_scenario
from viscover.geometry import compute_cell
from viscover.tools.scenegen import swarm_scenario

__all__ = ["bench_scenario", "format_report", "time_cells", "swarm_rows", "main"]

#: Agent counts of the generated swarms.
SIZES = (16, 64, 256, 1024, 4096)


def time_cells(env, density, positions, sensing_range, repeat, *, sample=None, cull=True,
               seed=0) -> dict:
    """Median and p95 per agent-cell (ms) over ``repeat`` calls for each agent (or a
    sample of ``sample`` agents), each given all the others; one warm-up call each."""
    positions = np.asarray(positions, dtype=float)
    idx = np.arange(len(positions))
    if sample is not None and sample < len(idx):
        idx = np.sort(np.random.default_rng(seed).choice(idx, sample, replace=False))
    samples = []
    for i in idx:
        others = np.delete(positions, i, axis=0)
        compute_cell(env, positions[i], others, density=density, sensing_range=sensing_range,
                     cull=cull)
        for _ in range(repeat):
            t0 = time.perf_counter()
            compute_cell(env, positions[i], others, density=density,
                         sensing_range=sensing_range, cull=cull)
            samples.append(time.perf_counter() - t0)
    s = np.asarray(samples) * 1e3
    return {"median_ms": float(np.median(s)), "p95_ms": float(np.percentile(s, 95)),
            "samples": int(len(s))}


def bench_scenario(pb: Problem, *, repeat: int = 20, sensing_range="scenario") -> dict:
    """Time every agent of a scenario (its density; its range unless one is given)."""
    r = pb.scenario.sensing_range if sensing_range == "scenario" else sensing_range
    pos = np.asarray(pb.scenario.agents, dtype=float)
    out = time_cells(pb.env, pb.density, pos, r, repeat)
    out.update({"edges": pb.env.n_edges, "agents": len(pos), "sensing_range": r})
    return out


def format_report(rep: dict) -> str:
    return (f"{rep.get('scenario', '')}: {rep['edges']} edges, {rep['agents']} agents: "
            f"median {rep['median_ms']:.3f} ms, p95 {rep['p95_ms']:.3f} ms per agent-cell")


def swarm_rows(sizes=SIZES, *, layouts=("square", "strip"), ranges=(None, 2.0), repeat=5,
               sample=32, brute=True, progress=None) -> list[dict]:
    """One row per (layout, range, N): local and (optionally) brute-force medians."""
    rows = []
    for layout in layouts:
        for n in sizes:
            pb = parse_scenario(swarm_scenario(n, layout=layout, seed=0))
            pos = np.asarray(pb.scenario.agents, dtype=float)
            for r in ranges:
                row = {"family": f"{layout}" + ("" if r is None else f", r = {r:g}"),
                       "layout": layout, "agents": n, "edges": pb.env.n_edges,
                       "sensing_range": r}
                row.update(time_cells(pb.env, pb.density, pos, r, repeat, sample=sample))
                if brute:
                    b = time_cells(pb.env, pb.density, pos, r, max(1, repeat // 2),
                                   sample=min(sample, 8), cull=False)
                    row["brute_median_ms"] = b["median_ms"]
                rows.append(row)
                if progress:
                    progress(row)
    return rows


def fitted_exponents(rows) -> dict:
    """a of median ~ N^a per family (least squares on logs)."""
    out = {}
    for fam in dict.fromkeys(r["family"] for r in rows):
        sel = [r for r in rows if r["family"] == fam]
        if len(sel) >= 2:
            x = np.log([r["agents"] for r in sel])
            y = np.log([r["median_ms"] for r in sel])
            out[fam] = float(np.polyfit(x, y, 1)[0])
    return out


def _row_text(r) -> str:
    brute = r.get("brute_median_ms")
    extra = f" | {brute:.2f} ms | {brute / r['median_ms']:.1f}x" if brute else " | | "
    return (f"| {r['family']} | {r['agents']:,} | {r['edges']:,} | {r['median_ms']:.3f} ms "
            f"| {r['p95_ms']:.3f} ms{extra} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="calls per sampled agent")
    ap.add_argument("--sample", type=int, default=32, help="agents timed per swarm")
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)), help="swarm sizes")
    ap.add_argument("--no-brute", action="store_true", help="skip the brute-force column")
    ap.add_argument("--json", action="store_true", help="also print the rows as JSON")
    args = ap.parse_args(argv)
    print("| map | agents | Q_δ edges | median | p95 | brute force (median) | speed-up |")
    print("|---|---|---|---|---|---|---|")
    report = {"scenes": [], "swarms": []}
    for path in sorted(glob.glob("scenarios/*.json")):
        pb = load_scenario(path)
        rep = bench_scenario(pb, repeat=max(args.repeat, 10))
        b = time_cells(pb.env, pb.density, pb.scenario.agents, rep["sensing_range"],
                       max(args.repeat, 10), cull=False)
        name = path.split("/")[-1][:-5]
        rep.update({"scenario": name, "family": name, "brute_median_ms": b["median_ms"]})
        report["scenes"].append(rep)
        print(_row_text(rep), flush=True)
    sizes = tuple(int(s) for s in args.sizes.split(","))
    report["swarms"] = swarm_rows(sizes, repeat=args.repeat, sample=args.sample,
                                  brute=not args.no_brute,
                                  progress=lambda r: print(_row_text(r), flush=True))
    exps = fitted_exponents(report["swarms"])
    report["exponents"] = exps
    print()
    for fam, a in exps.items():
        print(f"fitted exponent, per agent-cell cost ~ N^a, {fam}: a = {a:.2f}")
    strip = {r["agents"]: r for r in report["swarms"] if r["family"] == "strip"}
    if 64 in strip and 1024 in strip:
        ratio = strip[1024]["median_ms"] / strip[64]["median_ms"]
        report["strip_ratio"] = ratio
        print(f"target: strip of 1,024 agents ({strip[1024]['edges']:,} edges) within 1.3x of "
              f"64 ({strip[64]['edges']:,} edges): {ratio:.2f}x, "
              f"{'met' if ratio <= 1.3 else 'MISSED'}")
    if args.json:
        print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
