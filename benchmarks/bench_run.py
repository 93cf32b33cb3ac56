"""Distributed lockstep vs in-process simulation: steps per second, messages, RSS.

``viscover bench run [--agents 4,8,16,32] [--steps 30]`` (or ``make bench-run``) prints,
for each N: ticks per second of the distributed run (agents as processes over zenoh),
of the in-process simulation of the same scenario, their ratio, per-agent position
messages and bytes per tick, and the peak RSS of an agent process. Printed, not asserted.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from tools.launcher import Launch, RunOptions
from tools.mcap_io import read_run
from tools.scenario_io import parse_scenario
from tools.scenegen import swarm_scenario
from worldsim.simulate import simulate

__all__ = ["bench_n", "main"]


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def bench_n(n: int, steps: int, tmp: Path) -> dict:
    d = swarm_scenario(n, seed=3)
    d["tolerance"] = 1e-12  # run all the steps
    path = tmp / f"swarm{n}.json"
    path.write_text(json.dumps(d))
    pb = parse_scenario(d)
    t0 = time.perf_counter()
    simulate(pb, steps=steps)
    inproc = (steps + 1) / (time.perf_counter() - t0)
    mcap = tmp / f"swarm{n}.mcap"
    launch = Launch(RunOptions(scenario=str(path), record=str(mcap), steps=steps), n)
    rss = []
    with launch:
        while launch.world.poll() is None:
            rss.append(max(_rss_kb(p.pid) for p in launch.agents.values()))
            time.sleep(0.25)
        summary = launch.summary()
    launch.cleanup()
    dist = (summary["ticks"] + 1) / summary["wall_time_s"]
    log = read_run(mcap)
    pos = log.by_kind("pos")
    ticks = summary["ticks"] + 1
    return {"agents": n, "ticks": ticks, "distributed_steps_per_s": dist,
            "in_process_steps_per_s": inproc, "slowdown": inproc / dist,
            "pos_msgs_per_agent_tick": len(pos) / n / ticks,
            "pos_bytes_per_agent_tick": sum(len(r.data) for r in pos) / n / ticks,
            "all_msgs_per_agent_tick": statistics.mean(
                a["sent_msgs"] for a in summary["agents"].values() if a) / ticks,
            "agent_rss_mb_peak": max(rss, default=0) / 1024}


def main(args) -> int:
    ns = [int(x) for x in str(args.agents).split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in ns:
            r = bench_n(n, args.steps, Path(tmp))
            rows.append(r)
            print(f"N={n:>3}: distributed {r['distributed_steps_per_s']:6.1f} steps/s, "
                  f"in-process {r['in_process_steps_per_s']:6.1f} steps/s "
                  f"(distributed is {r['slowdown']:.2f}x slower); per agent per tick "
                  f"{r['pos_msgs_per_agent_tick']:.2f} position msgs, "
                  f"{r['pos_bytes_per_agent_tick']:.0f} B; agent RSS peak "
                  f"{r['agent_rss_mb_peak']:.0f} MB", flush=True)
    if getattr(args, "json", False):
        print(json.dumps(rows, indent=1))
    return 0
