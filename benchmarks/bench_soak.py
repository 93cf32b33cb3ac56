"""Soak: many agents as processes, lockstep, many ticks. Leaks and lost messages, printed.

``python -m benchmarks.bench_soak [--agents 64] [--steps 1000]`` (``make bench-soak``)
runs a strip swarm to the tick limit (tolerance 1e-12: it never stops early) and prints:

* RSS of every agent process after warm-up (tick ``--warmup``) and at the end, and the
  growth (median and worst agent); also worldsim and the launcher (embedded router);
* position messages sent and received, per ordered pair, from the agents' own counters
  (the last ``stats`` message each agent published, read back from the MCAP): a message
  sent but not received is lost; with BLOCK congestion control and RELIABLE publishers
  there should be none;
* ticks per second, and the agents' tick timeouts ("going on without" in their logs).

Nothing is asserted: these machines are noisy. The figures go in the README.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from viscover.protocol import messages as m
from viscover.tools.launcher import Launch, RunOptions
from viscover.tools.mcap_io import read_run
from viscover.tools.scenegen import swarm_scenario

__all__ = ["main", "soak"]


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _lost_positions(log, final_tick: int) -> dict:
    """Position messages sent and received, per ordered pair, from the agents' counters.

    Only agents whose last counters are their final ones (sent on exit, at the last tick)
    are compared: a periodic snapshot is taken mid-exchange and would look like a loss."""
    last: dict[int, dict] = {}
    for r in log.by_kind("stats"):
        d = r.json()
        if d["sender"] not in last or d["tick"] >= last[d["sender"]]["tick"]:
            last[d["sender"]] = d
    final = {i: st for i, st in last.items() if st["tick"] >= final_tick}
    sent = recv = lost = 0
    for i, st in final.items():
        for peer, c in st["per_peer"].items():
            j = int(peer)
            if j not in final:
                continue
            back = final[j]["per_peer"].get(str(i))
            got = back["recv_msgs"] if back else 0
            sent += c["sent_msgs"]
            recv += got
            lost += max(0, c["sent_msgs"] - got)
    return {"agents_compared": len(final), "sent": sent, "received": recv, "lost": lost,
            "dropped": sum(st["dropped"] for st in final.values())}


def soak(n: int, steps: int, warmup: int, tmp: Path, log_dir: Path) -> dict:
    d = swarm_scenario(n, layout="strip", seed=5)
    d["tolerance"] = 1e-12  # never reached: run every tick
    path = tmp / f"soak{n}.json"
    path.write_text(json.dumps(d))
    mcap = tmp / f"soak{n}.mcap"
    opts = RunOptions(scenario=str(path), record=str(mcap), steps=steps, foxglove=False,
                      start_timeout=600.0)
    launch = Launch(opts, n)
    # RSS of every process at warm-up, five times in between, and at the last tick
    sample_at = sorted({warmup, steps - 1} | {warmup + k * (steps - 1 - warmup) // 6
                                               for k in range(1, 6)})
    series: dict[int, dict[int, float]] = {}
    ticks: list[tuple[float, int]] = []
    # agents' stderr to files, to count tick timeouts afterwards
    logs = {i: open(log_dir / f"agent{i}.log", "w") for i in range(n)}  # noqa: SIM115
    start_agent = launch.start_agent

    def start_logged(i):
        import subprocess

        proc = subprocess.Popen(launch.agent_command(i), stdin=subprocess.DEVNULL, stderr=logs[i])
        launch.agents[i] = proc
        return proc

    launch.start_agent = start_logged
    try:
        with launch:
            def on_tick(sample):
                try:
                    msg = launch.tick_summary(sample.payload.to_bytes())
                except m.DecodeError:
                    return
                ticks.append((time.monotonic(), msg.tick))
                if msg.tick % 50 == 0:
                    print(f"  tick {msg.tick}/{steps}", file=sys.stderr, flush=True)
                if msg.tick in sample_at:
                    row = {i: _rss_mb(p.pid) for i, p in launch.agents.items()}
                    row[-1] = _rss_mb(launch.world.pid)
                    row[-2] = _rss_mb(os.getpid())
                    series[msg.tick] = row

            sub = launch.observer().declare_subscriber(launch.keys.tick(), on_tick)
            try:  # ~0.25 s per tick at 64 agents here; 2 s per tick means it is stuck
                code = launch.wait_world(timeout=120.0 + 2.0 * steps)
            except subprocess.TimeoutExpired:
                raise SystemExit(f"bench_soak: the run did not end within {120 + 2 * steps} s") from None
            sub.undeclare()
        summary = launch.summary()
        if code != 0 or summary is None:
            raise SystemExit(f"bench_soak: worldsim exited with status {code}")
    finally:
        launch.start_agent = start_agent
        for f in logs.values():
            f.close()
        launch.cleanup()
    log = read_run(mcap)
    counts = _lost_positions(log, summary["ticks"])
    timeouts = sum((log_dir / f"agent{i}.log").read_text().count("going on without")
                   for i in range(n))
    if warmup not in series or steps - 1 not in series:
        raise SystemExit(f"bench_soak: no RSS sample at tick {warmup} or {steps - 1} (tick "
                         "summary not received); run again")
    rss_warm, rss_end = series[warmup], series[steps - 1]
    growth = {i: 100.0 * (rss_end[i] / rss_warm[i] - 1.0) for i in range(n)}
    worst = sorted(growth, key=growth.get)[-3:][::-1]
    span = [t for t in ticks if t[1] >= warmup]
    rate = (span[-1][1] - span[0][1]) / (span[-1][0] - span[0][0]) if len(span) > 1 else 0.0
    return {"agents": n, "ticks": summary["ticks"], "worldsim_exit": code,
            "ticks_per_s_after_warmup": rate,
            "agent_rss_mb_warm_median": statistics.median(rss_warm[i] for i in range(n)),
            "agent_rss_mb_end_median": statistics.median(rss_end[i] for i in range(n)),
            "agent_rss_growth_pct_median": statistics.median(growth.values()),
            "agent_rss_growth_pct_max": max(growth.values()),
            "agent_rss_mb_max": max(max(row[i] for i in range(n)) for row in series.values()),
            "worst_agents_rss_mb": {str(i): [round(series[t][i], 1) for t in sample_at]
                                    for i in worst},
            "sampled_at_ticks": sample_at,
            "worldsim_rss_mb": [round(series[t][-1], 1) for t in sample_at],
            "launcher_rss_mb": [round(series[t][-2], 1) for t in sample_at],
            "position_msgs": counts,
            "tick_timeouts": timeouts, "violations": summary["violations"],
            "mcap_mb": mcap.stat().st_size / 1e6}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_soak", description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=64)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=100, help="tick of the first RSS sample")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not 0 < args.warmup < args.steps - 1:
        print("bench_soak: error: --warmup must be between 1 and steps - 2", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="viscover-soak-") as tmp:
        t0 = time.monotonic()
        r = soak(args.agents, args.steps, args.warmup, Path(tmp), Path(tmp))
        r["wall_s"] = time.monotonic() - t0
    print(f"soak: {r['agents']} agents, {r['ticks']} ticks lockstep in {r['wall_s']:.0f} s "
          f"({r['ticks_per_s_after_warmup']:.2f} ticks/s after warm-up), worldsim exit "
          f"{r['worldsim_exit']}, violations {r['violations']}")
    print(f"  agent RSS median {r['agent_rss_mb_warm_median']:.1f} MB at tick {args.warmup} -> "
          f"{r['agent_rss_mb_end_median']:.1f} MB at the end: growth median "
          f"{r['agent_rss_growth_pct_median']:+.1f} %, worst agent "
          f"{r['agent_rss_growth_pct_max']:+.1f} %")
    print(f"  largest agent RSS {r['agent_rss_mb_max']:.1f} MB; the three that grew most, "
          f"at ticks {r['sampled_at_ticks']}:")
    for i, row in r["worst_agents_rss_mb"].items():
        print(f"    agent {i}: {row} MB")
    print(f"  worldsim RSS {r['worldsim_rss_mb']} MB (holds the trajectory and the MCAP "
          f"indexes); launcher with the embedded router {r['launcher_rss_mb']} MB; MCAP "
          f"{r['mcap_mb']:.0f} MB")
    c = r["position_msgs"]
    print(f"  position messages between the {c['agents_compared']} of {r['agents']} agents whose final counters "
          f"were recorded: {c['sent']} sent, {c['received']} received, {c['lost']} lost; "
          f"{c['dropped']} dropped by agents (duplicates, stale); {r['tick_timeouts']} tick "
          "timeouts")
    if args.json:
        print(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
