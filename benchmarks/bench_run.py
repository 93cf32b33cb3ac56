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

Authentication (``protocol.auth``): it prints the CPU per message of sealing and opening
(``codec_costs``: plain JSON, the shared run key's HMAC, a per-agent pair key's HMAC, an
Ed25519 signature), and with ``--auth both`` (the default) each N runs authenticated
(per-agent keys, the default of ``viscover run``) and ``--insecure``, and prints both
speeds; ``--auth agent|run|off`` runs one.
"""

from __future__ import annotations

import json
import os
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


#: Name prefixes of zenoh's runtime threads (tokio pools: app, net, acceptor, tx, rx).
ZENOH_THREADS = ("app-", "net-", "acc-", "tx-", "rx-")


def zenoh_threads_cpu_ns(prefixes=ZENOH_THREADS) -> dict[int, int]:
    """{thread id: CPU nanoseconds} of this process's threads whose name starts with one
    of ``prefixes`` (here: the embedded router's), from /proc (``schedstat``: ns;
    ``stat``'s clock ticks of 10 ms where the kernel keeps no schedstat)."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        base = f"/proc/self/task/{tid}/"
        try:
            with open(base + "comm") as f:
                if not f.read().startswith(prefixes):
                    continue
            try:
                with open(base + "schedstat") as f:
                    out[int(tid)] = int(f.read().split()[0])
            except OSError:
                with open(base + "stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                ticks = int(fields[11]) + int(fields[12])  # utime, stime
                out[int(tid)] = ticks * 10**9 // os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
    return out


def cpu_delta_s(before: dict[int, int], after: dict[int, int]) -> float:
    """CPU seconds the threads of ``after`` spent since ``before`` (a thread new since
    then counts whole, as does one whose id was reused; one gone since is left out: a
    lower bound)."""
    total = 0
    for tid, ns in after.items():
        was = before.get(tid, 0)
        total += ns - was if ns >= was else ns  # less than before: a new thread, same id
    return total / 1e9


def steady_router_s(samples: list[tuple[float, dict[int, int]]]) -> tuple[float, float]:
    """(CPU seconds, wall seconds) of the router's threads over the second half of the
    polled samples (time, {tid: ns}): the start-up (17 sessions connecting, their
    declarations and tokens) left out, as the agents' and worldsim's own marks leave it."""
    if len(samples) < 2:
        return 0.0, 0.0
    end_t, end = samples[-1]
    mid_t, mid = min(samples[:-1], key=lambda s: abs(s[0] - 0.5 * (samples[0][0] + end_t)))
    return cpu_delta_s(mid, end), end_t - mid_t


def _rss_kb(pid: int) -> int:
    """The process's peak resident set so far (VmHWM)."""
    return _proc_kb(pid, "status", "VmHWM:")


def _pss_kb(pid: int) -> int:
    return _proc_kb(pid, "smaps_rollup", "Pss:")


def codec_costs(repeat: int = 3000) -> dict[str, dict[str, float]]:
    """CPU microseconds per message to seal (serialise + tag) and open (check + parse) a
    position message (the hot path: pair keys) and a discovery query (to many: Ed25519
    with per-agent keys), for each codec. Medians of 5 rounds of ``repeat``."""
    from viscover.protocol import messages as m
    from viscover.protocol.auth import AuthCodec, RunSecrets
    from viscover.protocol.codec import PLAIN
    from viscover.protocol.keys import RunKeys

    keys = RunKeys("bench")
    pos = m.Position(sender=1, tick=123, position=(3.141592653589793, 2.718281828459045),
                     listen=[1.2345678901234] * 16, stamp_ns=1_734_000_000_000_000_000)
    disc = m.Discover(sender=1, tick=123, position=(3.14159, 2.71828), radius=4.5,
                      listen=[1.2345678901234] * 16, stamp_ns=1_734_000_000_000_000_000)
    out = {}
    for name, scheme in (("plain", None), ("run key", "run"), ("agent keys", "agent")):
        if scheme is None:
            a = b = PLAIN
        else:
            sec = RunSecrets("bench", 4, scheme=scheme)
            a, b = AuthCodec(sec.keyring(1)), AuthCodec(sec.keyring(2))
        for what, msg, key in (("pos", pos, keys.pos(2, 1)), ("discover", disc, keys.discovery())):
            model = type(msg)
            data = a.encode(msg, key=key)
            seal, opn = [], []
            for _ in range(5):
                t0 = time.thread_time()
                for _ in range(repeat):
                    a.encode(msg, key=key)
                seal.append((time.thread_time() - t0) / repeat * 1e6)
                t0 = time.thread_time()
                for _ in range(repeat):
                    b.decode(data, model, key=key)
                opn.append((time.thread_time() - t0) / repeat * 1e6)
            out[f"{name}: {what}"] = {"seal_us": statistics.median(seal),
                                      "open_us": statistics.median(opn), "bytes": len(data)}
    return out


def bench_n(n: int, steps: int, tmp: Path, repeat: int = 1, *, insecure: bool = False,
            key_scheme: str = "agent") -> dict:
    """One agent count: medians over ``repeat`` runs of each kind (``insecure``: no
    message authentication; ``key_scheme``: "agent" or "run")."""
    d = swarm_scenario(n, seed=3)
    d["tolerance"] = 1e-12  # run all the steps
    path = tmp / f"swarm{n}.json"
    path.write_text(json.dumps(d))
    pb = parse_scenario(d)
    inproc_runs, dist_runs, rss, pss, cpu, world, world_bus, launcher, router = \
        [], [], [], [], [], [], [], [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        simulate(pb, steps=steps)
        inproc_runs.append((steps + 1) / (time.perf_counter() - t0))
        mcap = tmp / f"swarm{n}.mcap"
        prof = {i: tmp / f"prof{n}-{i}.json" for i in range(n)}
        wprof = tmp / f"prof{n}-world.json"
        launch = Launch(RunOptions(scenario=str(path), record=str(mcap), steps=steps,
                                   agent_args={i: ["--profile-out", str(f)] for i, f in prof.items()},
                                   world_args=["--profile-out", str(wprof)],
                                   insecure=insecure, key_scheme=key_scheme), n)
        c0 = time.process_time()  # this process hosts the router
        with launch:
            # the peak RSS is the kernel's (VmHWM): read every half second; PSS walks
            # every mapping (1 ms a read for an agent, 16 ms a pass at N = 16) so it is
            # read every second (not at once: the agents are still starting), to keep
            # this loop out of the run it measures
            polls, router_samples = 0, []
            while launch.world.poll() is None:
                rss.append(max(_rss_kb(p.pid) for p in launch.agents.values()))
                if polls % 2 == 1:
                    pss.append(max(_pss_kb(p.pid) for p in launch.agents.values()))
                router_samples.append((time.monotonic(), zenoh_threads_cpu_ns()))
                polls += 1
                time.sleep(0.5)
            launcher_s = time.process_time() - c0
            router_s, router_wall = steady_router_s(router_samples)
            summary = launch.summary()
            if summary is None:
                raise RuntimeError(f"the distributed run of {n} agents left no summary "
                                   f"(worldsim exit status {launch.world.returncode})")
            launch.wait_agents(timeout=15)
        launch.cleanup()
        dist_runs.append((summary["ticks"] + 1) / summary["wall_time_s"])
        launcher.append(launcher_s / (summary["ticks"] + 1) * 1e6)
        tick_rate = (summary["ticks"] + 1) / summary["wall_time_s"]
        if router_wall > 0:
            router.append(router_s / (router_wall * tick_rate) * 1e6)
        for f in prof.values():
            try:
                cpu.append(json.loads(f.read_text()))
            except (OSError, ValueError):
                pass
        try:
            w = json.loads(wprof.read_text())
            world.append(w["cpu_s"] / max(w["ticks"], 1) * 1e6)
            world_bus.append((w["cpu_s"] - w["main_s"]) / max(w["ticks"], 1) * 1e6)
        except (OSError, ValueError, KeyError):
            pass
    inproc, dist = statistics.median(inproc_runs), statistics.median(dist_runs)
    log = read_run(mcap)
    pos = log.by_kind("pos")
    ticks = summary["ticks"] + 1
    return {"agents": n, "ticks": ticks, "distributed_steps_per_s": dist,
            "msgs_per_tick": len(log.records) / ticks, "pos_msgs_per_tick": len(pos) / ticks,
            "world_cpu_us_per_tick": statistics.median(world) if world else None,
            "world_threads_cpu_us_per_tick": statistics.median(world_bus) if world_bus else None,
            "launcher_cpu_us_per_tick": statistics.median(launcher),
            "router_cpu_us_per_tick": statistics.median(router) if router else None,
            "in_process_steps_per_s": inproc, "slowdown": inproc / dist,
            "pos_msgs_per_agent_tick": len(pos) / n / ticks,
            "pos_bytes_per_agent_tick": sum(len(r.data) for r in pos) / n / ticks,
            "all_msgs_per_agent_tick": statistics.mean(
                a["sent_msgs"] for a in summary["agents"].values() if a) / ticks,
            "agent_rss_mb_peak": max(rss, default=0) / 1024,
            "agent_pss_mb_peak": max(pss, default=0) / 1024, "repeats": repeat,
            "authentication": "off" if insecure else key_scheme,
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


def budget(row: dict, floor: dict, cores: int) -> dict:
    """Where a distributed tick's CPU goes, measured, against a floor estimate.

    Measured: the agents' CPU per tick (the median agent times N) and worldsim's (all its
    threads: the recorder's writer and zenoh's), both after start-up; the launcher's (it
    hosts the router), an upper bound: its start-up and this benchmark's polling of
    /proc are in it. Floor: every message the MCAP holds costs the bus floor's CPU at
    each end it touches (a position: its sender, its recipient and the recorder; any
    other: two), beside the in-process step's own time, spread over ``cores``. No
    runtime that sends these messages over this bus can be faster than that here (the
    router's own CPU is left out, so it is a lower bound). Measured bound: the bus as it
    costs in the running swarm, not in a ping-pong (the agents' zenoh threads,
    worldsim's threads but its main one, the router's threads) and the agents' cells,
    spread over ``cores``, against the in-process step."""
    per_end = (floor["cpu_us_per_roundtrip_ping"] + floor["cpu_us_per_roundtrip_pong"]) / 4.0
    other = row["msgs_per_tick"] - row["pos_msgs_per_tick"]
    bus_us = (3 * row["pos_msgs_per_tick"] + 2 * other) * per_end
    step_us = 1e6 / row["in_process_steps_per_s"]
    floor_ratio = (step_us + bus_us) / cores / step_us
    c = row.get("agent_cpu_us_per_tick") or {}
    agents = c.get("cpu", 0.0) * row["agents"]
    world = row.get("world_cpu_us_per_tick")  # None: worldsim left no profile
    # measured in this run: what the bus (the agents' zenoh threads, worldsim's threads
    # other than its main one: zenoh's and the recorder's writer, the router's threads)
    # and the agents' cells cost, with nothing of the cores' decoding and deciding
    bound_us = (c.get("messaging", 0.0) + c.get("cell", 0.0)) * row["agents"] + \
        (row.get("world_threads_cpu_us_per_tick") or 0.0) + (row.get("router_cpu_us_per_tick") or 0.0)
    return {"per_end_us": per_end, "bus_floor_us_per_tick": bus_us, "in_process_step_us": step_us,
            "floor_ratio": floor_ratio, "bus_and_cells_us_per_tick": bound_us,
            "bus_and_cells_ratio": bound_us / cores / step_us,
            "agents_us_per_tick": agents, "world_us_per_tick": world,
            "launcher_us_per_tick": row["launcher_cpu_us_per_tick"],
            "tick_us": 1e6 / row["distributed_steps_per_s"], "cores": cores}


def describe_budget(row: dict, b: dict) -> list[str]:
    world = b["world_us_per_tick"]
    total = b["agents_us_per_tick"] + (world or 0.0) + b["launcher_us_per_tick"]
    ws = "n/a (no profile)" if world is None else f"{world / 1e3:.1f} ms"
    return [f"       CPU per tick, measured: agents {b['agents_us_per_tick'] / 1e3:.1f} ms + worldsim "
            f"{ws} + launcher {b['launcher_us_per_tick'] / 1e3:.1f} ms (the router, with the "
            f"start-up and this benchmark's /proc polling: an upper bound) = "
            f"{total / 1e3:.1f} ms on {b['cores']} cores "
            f"(a tick is {b['tick_us'] / 1e3:.1f} ms of wall time)",
            f"       floor estimate: {row['msgs_per_tick']:.0f} messages per tick "
            f"({row['pos_msgs_per_tick']:.0f} positions: 3 ends each, the rest 2) x "
            f"{b['per_end_us']:.0f} us = {b['bus_floor_us_per_tick'] / 1e3:.1f} ms of CPU beside the "
            f"in-process step's {b['in_process_step_us'] / 1e3:.1f} ms: no runtime sending these "
            f"messages runs faster than {b['floor_ratio']:.2f}x in-process here",
            f"       measured bound: the agents' zenoh threads and cells, {row['agents']} x "
            f"(messaging + cell), + worldsim's other threads (zenoh's, the recorder's callbacks "
            f"and writer) "
            f"{(row.get('world_threads_cpu_us_per_tick') or 0.0) / 1e3:.1f} ms + the router's threads "
            f"{(row.get('router_cpu_us_per_tick') or 0.0) / 1e3:.1f} ms = "
            f"{b['bus_and_cells_us_per_tick'] / 1e3:.1f} ms of CPU per tick, are "
            f"{b['bus_and_cells_ratio']:.2f}x the in-process step on {b['cores']} cores, before "
            f"any of the cores' decoding and deciding"]


def _auth_cost(rows: list[dict]) -> list[str]:
    """Per N: the authenticated run's speed against the insecure one's."""
    by = {}
    for r in rows:
        by.setdefault(r["agents"], {})[r.get("authentication")] = r
    out = []
    for n, kinds in sorted(by.items()):
        off = kinds.get("off")
        for k, r in kinds.items():
            if k != "off" and off is not None:
                out.append(f"N={n}: authentication ({k} keys) costs "
                           f"{off['distributed_steps_per_s'] / r['distributed_steps_per_s']:.2f}x "
                           f"the insecure run's time ({r['distributed_steps_per_s']:.1f} vs "
                           f"{off['distributed_steps_per_s']:.1f} steps/s)")
    return out


def _targets(rows: list[dict]) -> list[str]:
    """The agent-core issue's target (N = 16 within 2.0x of in-process) and the runtime
    issue's RSS target (60 MB per agent)."""
    out = []
    at16 = [r for r in rows if r["agents"] == 16]
    if at16:
        x = at16[0]["slowdown"]
        bound = (at16[0].get("budget") or {}).get("bus_and_cells_ratio")
        why = "" if bound is None else \
            f" (the measured bound alone, bus and cells: {bound:.2f}x)"
        out.append(f"target: N=16 distributed <= 2.0x in-process: {x:.2f}x, "
                   f"{'met' if x <= 2.0 else 'MISSED'}{why}")
    if rows:
        mb = max(r["agent_rss_mb_peak"] for r in rows)
        out.append(f"target: agent RSS <= 60 MB: {mb:.0f} MB, {'met' if mb <= 60 else 'MISSED'}")
    return out


def main(args) -> int:
    from viscover.benchmarks import bus_floor
    from viscover.control.pool import default_workers

    ns = [int(x) for x in str(args.agents).split(",")]
    rows = []
    floor = bus_floor.measure()
    print(bus_floor.describe(floor), flush=True)
    costs = codec_costs()
    for name, c in costs.items():
        print(f"codec {name:<20}: seal {c['seal_us']:6.1f} us, open {c['open_us']:6.1f} us "
              f"per message (CPU), {c['bytes']} B", flush=True)
    auth = getattr(args, "auth", "both") or "both"
    kinds = [("agent", False), ("off", True)] if auth == "both" else \
        [(auth, auth == "off")]
    with tempfile.TemporaryDirectory() as tmp:
        for n, (scheme, insecure) in [(n, k) for n in ns for k in kinds]:
            r = bench_n(n, args.steps, Path(tmp), repeat=max(1, getattr(args, "runs", 1)),
                        insecure=insecure, key_scheme="agent" if insecure else scheme)
            rows.append(r)
            print(f"N={n:>3} [auth {r['authentication']}]: distributed "
                  f"{r['distributed_steps_per_s']:6.1f} steps/s, "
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
            r["budget"] = budget(r, floor, default_workers())
            for line in describe_budget(r, r["budget"]):
                print(line, flush=True)
    for line in _auth_cost(rows):
        print(line)
    for line in _targets([r for r in rows if r.get("authentication") == rows[0].get("authentication")]):
        print(line)
    if getattr(args, "json", False):
        print(json.dumps({"bus_floor": floor, "codec": costs, "rows": rows}, indent=1))
    return 0
