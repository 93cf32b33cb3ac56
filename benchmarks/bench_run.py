"""Distributed lockstep vs in-process simulation: steps per second, messages, CPU, RSS.

``viscover bench run [--agents 4,8,16,32] [--steps 30] [--runs 3]`` (or ``make
bench-run``) prints, for each N: ticks per second of the distributed run (agents as
processes over zenoh) and of the in-process simulation of the same scenario (medians
over the runs), their ratio, per-agent position messages and bytes per tick, an agent's
CPU per tick split into its cell, messaging (zenoh's threads) and the rest (the core),
and the peak RSS and PSS of an agent process (PSS shares the libraries' pages among the
agents of the host). It also measures the bus's floor in the same call (a zenoh
ping-pong, ``benchmarks.bus_floor``), then the targets, met or missed. Printed, not
asserted.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from viscover.tools.launcher import Launch, RunOptions
from viscover.tools.mcap_io import read_run
from viscover.control.problem import parse_scenario
from viscover.tools.scenegen import swarm_scenario
from viscover.worldsim.simulate import simulate

__all__ = ["bench_n", "main"]


def _proc_kb(pid: int, path: str, field: str) -> int:
    try:
        for line in Path(f"/proc/{pid}/{path}").read_text().splitlines():
            if line.startswith(field):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _rss_kb(pid: int) -> int:
    return _proc_kb(pid, "status", "VmRSS:")


def _pss_kb(pid: int) -> int:
    return _proc_kb(pid, "smaps_rollup", "Pss:")


def bench_n(n: int, steps: int, tmp: Path, repeat: int = 1) -> dict:
    """One agent count: medians over ``repeat`` runs of each kind."""
    d = swarm_scenario(n, seed=3)
    d["tolerance"] = 1e-12  # run all the steps
    path = tmp / f"swarm{n}.json"
    path.write_text(json.dumps(d))
    pb = parse_scenario(d)
    inproc_runs, dist_runs, rss, pss, cpu = [], [], [], [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        simulate(pb, steps=steps)
        inproc_runs.append((steps + 1) / (time.perf_counter() - t0))
        mcap = tmp / f"swarm{n}.mcap"
        prof = {i: tmp / f"prof{n}-{i}.json" for i in range(n)}
        launch = Launch(RunOptions(scenario=str(path), record=str(mcap), steps=steps,
                                   agent_args={i: ["--profile-out", str(f)] for i, f in prof.items()}), n)
        with launch:
            while launch.world.poll() is None:
                rss.append(max(_rss_kb(p.pid) for p in launch.agents.values()))
                pss.append(max(_pss_kb(p.pid) for p in launch.agents.values()))
                time.sleep(0.25)
            summary = launch.summary()
            launch.wait_agents(timeout=15)
        launch.cleanup()
        dist_runs.append((summary["ticks"] + 1) / summary["wall_time_s"])
        for f in prof.values():
            try:
                cpu.append(json.loads(f.read_text()))
            except (OSError, ValueError):
                pass
    inproc, dist = statistics.median(inproc_runs), statistics.median(dist_runs)
    log = read_run(mcap)
    pos = log.by_kind("pos")
    ticks = summary["ticks"] + 1
    return {"agents": n, "ticks": ticks, "distributed_steps_per_s": dist,
            "in_process_steps_per_s": inproc, "slowdown": inproc / dist,
            "pos_msgs_per_agent_tick": len(pos) / n / ticks,
            "pos_bytes_per_agent_tick": sum(len(r.data) for r in pos) / n / ticks,
            "all_msgs_per_agent_tick": statistics.mean(
                a["sent_msgs"] for a in summary["agents"].values() if a) / ticks,
            "agent_rss_mb_peak": max(rss, default=0) / 1024,
            "agent_pss_mb_peak": max(pss, default=0) / 1024, "repeats": repeat,
            "agent_cpu_us_per_tick": _cpu_split(cpu)}


def _cpu_split(profiles: list[dict]) -> dict | None:
    """Median over agents (and runs) of CPU microseconds per tick, by part."""
    rows = [p for p in profiles if p.get("ticks")]
    if not rows:
        return None
    out = {}
    for part in ("cpu_s", "cell_s", "messaging_s", "rest_s"):
        out[part.replace("_s", "")] = statistics.median(p[part] / p["ticks"] * 1e6 for p in rows)
    out["agents"] = len(rows)
    return out


def _targets(rows: list[dict]) -> list[str]:
    """The agent-core issue's target (N = 16 within 2.0x of in-process) and the runtime
    issue's RSS target (60 MB per agent)."""
    out = []
    at16 = [r for r in rows if r["agents"] == 16]
    if at16:
        x = at16[0]["slowdown"]
        out.append(f"target: N=16 distributed <= 2.0x in-process: {x:.2f}x, "
                   f"{'met' if x <= 2.0 else 'MISSED'}")
    if rows:
        mb = max(r["agent_rss_mb_peak"] for r in rows)
        out.append(f"target: agent RSS <= 60 MB: {mb:.0f} MB, {'met' if mb <= 60 else 'MISSED'}")
    return out


def main(args) -> int:
    from viscover.benchmarks import bus_floor

    ns = [int(x) for x in str(args.agents).split(",")]
    rows = []
    floor = bus_floor.measure()
    print(bus_floor.describe(floor), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for n in ns:
            r = bench_n(n, args.steps, Path(tmp), repeat=max(1, getattr(args, "runs", 1)))
            rows.append(r)
            print(f"N={n:>3}: distributed {r['distributed_steps_per_s']:6.1f} steps/s, "
                  f"in-process {r['in_process_steps_per_s']:6.1f} steps/s "
                  f"(distributed is {r['slowdown']:.2f}x slower); per agent per tick "
                  f"{r['pos_msgs_per_agent_tick']:.2f} position msgs, "
                  f"{r['pos_bytes_per_agent_tick']:.0f} B; agent peak RSS "
                  f"{r['agent_rss_mb_peak']:.0f} MB, PSS {r['agent_pss_mb_peak']:.0f} MB",
                  flush=True)
            c = r["agent_cpu_us_per_tick"]
            if c:
                print(f"       an agent's CPU per tick (median of {c['agents']}): {c['cpu']:.0f} us = "
                      f"cell {c['cell']:.0f} + messaging {c['messaging']:.0f} (zenoh's threads) "
                      f"+ rest {c['rest']:.0f} (the core: decode, decide, encode)", flush=True)
    for line in _targets(rows):
        print(line)
    if getattr(args, "json", False):
        print(json.dumps({"bus_floor": floor, "rows": rows}, indent=1))
    return 0
