"""Scale, measured: the same agent and world cores at N = 64 ... 1,024 in one process.

``viscover bench swarm [--agents 64,256,1024] [--steps 30] [--workers W] [--range R]``
runs generated strips (4 units high, growing in length with N, 4 area units per agent,
so the share of agents near walls stays the same) over the in-memory transport
(``tools.inmemory``: the cores of a distributed run, deterministic), and prints per N:

* position messages per agent per tick and the mean VLVC degree (the paper's floor); the
  load must stay flat in N (N = 1,024 within 1.15x of N = 64);
* discovery queries (tile queries) per agent per tick;
* wall time per agent per tick, and peak memory (this process and its pool workers).

Everything is counted on the bus itself, not from a recording. Printed, not asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
import resource
import statistics
import tempfile
import time
from collections import Counter
from pathlib import Path

__all__ = ["bench_n", "main", "add_arguments"]


def bench_n(n: int, steps: int, tmp: Path, *, workers: int | None = None,
            sensing_range: float | None = None, seed: int = 1) -> dict:
    from viscover.tools.inmemory import MemoryRun
    from viscover.tools.launcher import RunOptions
    from viscover.tools.scenegen import swarm_scenario

    d = swarm_scenario(n, layout="strip", seed=seed, sensing_range=sensing_range)
    d["tolerance"] = 1e-12  # run all the steps
    path = tmp / f"strip{n}.json"
    path.write_text(json.dumps(d))
    run = MemoryRun(RunOptions(scenario=str(path), steps=steps, foxglove=False), workers=workers)
    kinds: Counter = Counter()
    degrees: list[int] = []
    tiles = [0]

    def tap(key: str, payload: bytes) -> None:
        kind = key.split("/", 3)[2]
        kinds[kind] += 1
        if kind == "cmd":
            degrees.append(len(json.loads(payload)["neighbors"]))
        elif kind == "disc":
            tiles[0] += len(json.loads(payload)["tiles"])

    run.bus.subscribe(run.keys.everything(), tap)
    t0 = time.perf_counter()
    summary = run.run()
    wall = time.perf_counter() - t0
    ticks = summary["ticks"] + 1
    agent_ticks = n * ticks
    deg = statistics.mean(degrees) if degrees else 0.0
    return {
        "agents": n, "ticks": ticks, "edges": run.pb.env.n_edges,
        "sensing_range": sensing_range, "workers": run.pool.workers,
        "pos_msgs_per_agent_tick": kinds["pos"] / agent_ticks,
        "mean_vlvc_degree": deg,
        "ratio_to_degree": (kinds["pos"] / agent_ticks) / deg if deg else None,
        "discoveries_per_agent_tick": kinds["disc"] / agent_ticks,
        "tile_queries_per_agent_tick": tiles[0] / agent_ticks,
        "wall_ms_per_agent_tick": wall / agent_ticks * 1e3, "wall_s": wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_worker_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
        "violations": summary["violations"],
    }


def format_row(r: dict) -> str:
    ratio = r["ratio_to_degree"]
    return (f"N={r['agents']:>5} ({r['edges']:>5} edges, {r['ticks']} ticks, "
            f"{r['workers']} workers): {r['pos_msgs_per_agent_tick']:.2f} position msgs/agent/tick "
            f"(degree {r['mean_vlvc_degree']:.2f}, "
            + (f"{ratio:.2f}x" if ratio is not None else "-")
            + f"), {r['tile_queries_per_agent_tick']:.2f} tile queries/agent/tick, "
              f"{r['wall_ms_per_agent_tick']:.2f} ms wall/agent/tick, peak RSS "
              f"{r['peak_rss_mb']:.0f} MB (+ workers {r['peak_worker_rss_mb']:.0f} MB)")


def run_bench(ns, steps, *, workers=None, sensing_range=None, out=print) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in ns:
            r = bench_n(n, steps, Path(tmp), workers=workers, sensing_range=sensing_range)
            rows.append(r)
            out(format_row(r))
    if len(rows) > 1:
        first, last = rows[0], rows[-1]
        x = last["pos_msgs_per_agent_tick"] / first["pos_msgs_per_agent_tick"]
        out(f"target: position messages per agent-tick flat in N (N={last['agents']} within "
            f"1.15x of N={first['agents']}): {x:.2f}x, {'met' if x <= 1.15 else 'MISSED'}")
    return rows


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--agents", default="64,256,1024", help="agent counts (comma-separated)")
    ap.add_argument("--steps", type=int, default=30, help="ticks per run")
    ap.add_argument("--workers", type=int, default=None, help="pool size (default: the cores)")
    ap.add_argument("--range", type=float, default=None, dest="sensing_range",
                    help="sensing range r (default unlimited)")
    ap.add_argument("--json", action="store_true")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    args = ap.parse_args(argv)
    ns = [int(x) for x in args.agents.split(",")]
    rows = run_bench(ns, args.steps, workers=args.workers, sensing_range=args.sensing_range,
                     out=(lambda line: print(line, file=sys.stderr)) if args.json else print)
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
