"""What a recorded run says: summary, communication load, verification of the agents' cells.

Everything is computed from the raw records of the MCAP (topics and payloads), so it
works on any run, recorded anywhere, finished or truncated. Payloads are validated with
the wire models; invalid ones are counted, not trusted.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from viscover.protocol import messages as m
from viscover.tools.mcap_io import RunLog, read_run
from viscover.control.problem import Problem, parse_scenario

__all__ = ["Run", "load_run", "summary", "commload", "verify", "H_series"]

_KINDS = {"state": m.State, "cmd": m.Command, "pos": m.Position, "stats": m.Stats,
          "disc": m.DiscoveryRecord, "tick": m.TickSummary, "world": m.World}


@dataclass
class Run:
    log: RunLog
    problem: Problem
    states: dict[int, dict[int, m.State]] = field(default_factory=lambda: defaultdict(dict))
    cmds: dict[int, dict[int, m.Command]] = field(default_factory=lambda: defaultdict(dict))
    pos: list[tuple[int, int, int, int, m.Position]] = field(default_factory=list)  # tick, from, to, bytes
    disc: list[m.DiscoveryRecord] = field(default_factory=list)
    stats: dict[int, m.Stats] = field(default_factory=dict)
    tick_summaries: dict[int, m.TickSummary] = field(default_factory=dict)
    invalid: int = 0

    @property
    def n(self) -> int:
        return len(self.problem.scenario.agents)

    @property
    def ticks(self) -> list[int]:
        return sorted(self.states)

    def positions(self, t: int) -> dict[int, np.ndarray]:
        return {i: np.asarray(s.position, float) for i, s in self.states[t].items()}

    @property
    def wall_time(self) -> float:
        times = [r.log_time for r in self.log.records]
        return (max(times) - min(times)) / 1e9 if times else 0.0


def load_run(path) -> Run:
    """Read and decode a recorded run. Raises NotAnMcap (and ScenarioError)."""
    log = read_run(path)
    scn = log.scenario_json
    if scn is None:
        from viscover.tools.mcap_io import NotAnMcap

        raise NotAnMcap(f"{path}: no scenario metadata (not recorded by worldsim)")
    run = Run(log=log, problem=parse_scenario(scn, source=f"{path} (scenario metadata)"))
    for r in log.records:
        model = _KINDS.get(r.kind)
        if model is None:
            continue
        try:
            msg = m.decode(r.data, model)
        except m.DecodeError:
            run.invalid += 1
            continue
        if r.kind == "state":
            run.states[msg.tick][msg.agent] = msg
        elif r.kind == "cmd":
            run.cmds[msg.tick][msg.sender] = msg
        elif r.kind == "pos":
            parts = r.topic.split("/")
            try:
                to, frm = int(parts[3]), int(parts[4])
            except (IndexError, ValueError):
                run.invalid += 1
                continue
            run.pos.append((msg.tick, frm, to, len(r.data), msg))
        elif r.kind == "disc":
            run.disc.append(msg)
        elif r.kind == "tick":
            run.tick_summaries[msg.tick] = msg
        elif r.kind == "stats":
            old = run.stats.get(msg.sender)
            if old is None or msg.sent_msgs >= old.sent_msgs:
                run.stats[msg.sender] = msg
    return run


def H_series(run: Run, ticks) -> list[float]:
    """H_vis at the given ticks, computed centrally from the recorded positions."""
    from viscover.geometry.objective import coverage_cost, free_space_mass
    from viscover.worldsim.simulate import step_all

    pb = run.problem
    total = free_space_mass(pb.env, pb.density)
    out = []
    for t in ticks:
        pos = run.positions(t)
        ids = sorted(pos)
        cmds = step_all(pb, np.array([pos[i] for i in ids]), hold_outside=True)
        out.append(coverage_cost([c.cell for c in cmds if c is not None], penalty=pb.penalty,
                                 total_mass=total))
    return out


def recorder_counts(run: Run) -> dict[str, int] | None:
    """What the recorder recorded and dropped (junk channels, oversized, unauthenticated),
    from the MCAP's ``recorder`` metadata; None for a file without it (a crash, or a
    recording older than the counts)."""
    md = run.log.metadata.get("recorder")
    if not md:
        return None
    out = {}
    for k, v in md.items():
        try:
            out[str(k)] = int(v)
        except ValueError:
            continue
    return out


def summary(run: Run) -> dict:
    pb = run.problem
    ticks = run.ticks
    if not ticks:
        return {"scenario": pb.scenario.name, "agents": run.n, "ticks": 0, "truncated": run.log.truncated,
                "recorder": recorder_counts(run)}
    last = ticks[-1]
    errs = [math.dist(c.centroid, c.position) for c in run.cmds.get(last, {}).values()]
    max_err = max(errs) if errs else None
    allpos = np.array([s.position for t in ticks for s in run.states[t].values()])
    violations = int((~pb.env.in_true_free_space(allpos)).sum()) if len(allpos) else 0
    H = H_series(run, [ticks[0], last])
    sent = defaultdict(int)
    recv = defaultdict(int)
    for t, frm, to, nbytes, _ in run.pos:
        sent[frm] += 1
        recv[to] += 1
    return {
        "scenario": pb.scenario.name, "run_id": run.log.run_id, "agents": run.n,
        "ticks": last, "wall_time_s": run.wall_time,
        "converged": bool(max_err is not None and max_err < pb.scenario.tolerance),
        "final_max_error": max_err, "H_vis_first": H[0], "H_vis_last": H[1],
        "violations": violations,
        "final_positions": {str(i): list(s.position) for i, s in sorted(run.states[last].items())},
        "position_messages": {str(i): {"sent": sent[i], "received": recv[i]} for i in range(run.n)},
        "invalid_records": run.invalid, "truncated": run.log.truncated,
        "file_problems": run.log.problems, "unreadable_chunks": run.log.unreadable_chunks,
        "missing_messages": run.log.missing_messages, "trailing_bytes": run.log.trailing_bytes,
        "recorder": recorder_counts(run),
        **clearance(run),
    }


def clearance(run: Run) -> dict:
    """Robot-robot clearance as worldsim measured it (true positions, every tick): the
    least distance between two robots, the pair-ticks closer than 2R, the barrier's
    corrections, and worldsim's own count of Q_delta violations (of the true positions;
    the states carry the robots' estimates when there is position noise)."""
    ts = run.tick_summaries
    if not ts:
        return {}
    seps = [t.min_separation for t in ts.values() if t.min_separation is not None]
    last = ts[max(ts)]
    return {"min_separation": min(seps) if seps else None,
            "contacts": sum(t.contacts for t in ts.values()),
            "barrier_acts": sum(t.barrier for t in ts.values()),
            "true_violations": last.violations}


def commload(run: Run) -> dict:
    """Per-agent load per tick from the raw traffic, cross-checked with the agents' counters."""
    n = run.n
    ticks = run.ticks
    per_tick = {i: defaultdict(lambda: [0, 0, 0, 0, set()]) for i in range(n)}  # sm sb rm rb peers
    for t, frm, to, nbytes, _ in run.pos:
        if 0 <= frm < n:
            c = per_tick[frm][t]
            c[0] += 1
            c[1] += nbytes
            c[4].add(to)
        if 0 <= to < n:
            c = per_tick[to][t]
            c[2] += 1
            c[3] += nbytes
            c[4].add(frm)
    queries = defaultdict(int)
    discoveries = defaultdict(int)
    for d in run.disc:
        queries[d.sender] += len(d.tiles)
        discoveries[d.sender] += 1
    agents = {}
    for i in range(n):
        live = [t for t in ticks if i in run.states[t]]
        rows = [per_tick[i][t] for t in live] or [[0, 0, 0, 0, set()]]

        def stat(k):
            v = [r[k] for r in rows]
            return {"mean": float(np.mean(v)), "max": int(max(v))}
        agents[str(i)] = {
            "ticks": len(live), "sent_msgs": stat(0), "sent_bytes": stat(1),
            "recv_msgs": stat(2), "recv_bytes": stat(3),
            "peers": {"mean": float(np.mean([len(r[4]) for r in rows])),
                      "max": int(max(len(r[4]) for r in rows))},
            "discoveries": discoveries[i], "discovery_queries": queries[i],
            "queries_per_tick": queries[i] / max(1, len(live)),
            "vlvc_degree": float(np.mean([len(run.cmds[t][i].neighbors) for t in live
                                          if i in run.cmds.get(t, {})] or [0])),
        }
    # cross-check with the agents' own cumulative counters (position messages per peer)
    disagreements = []
    raw_pairs = defaultdict(int)
    for t, frm, to, nbytes, _ in run.pos:
        raw_pairs[(frm, to)] += 1
    for i, st in run.stats.items():
        for peer, pc in st.per_peer.items():
            raw = raw_pairs.get((i, int(peer)), 0)
            if pc.sent_msgs != raw and not run.log.truncated:
                disagreements.append({"agent": i, "peer": int(peer), "counter": pc.sent_msgs,
                                      "recorded": raw})
    # the paper's floor: an agent needs only its VLVC neighbours' positions
    agent_ticks = sum(len(run.states[t]) for t in ticks)
    degrees = [len(c.neighbors) for t in ticks for c in run.cmds.get(t, {}).values()]
    msgs = len(run.pos) / agent_ticks if agent_ticks else 0.0
    degree = float(np.mean(degrees)) if degrees else 0.0
    return {"agents": agents, "broadcast_peers": n - 1, "counters_checked": len(run.stats),
            "disagreements": disagreements, "truncated": run.log.truncated,
            "pos_msgs_per_agent_tick": msgs, "mean_vlvc_degree": degree,
            "ratio_to_degree": msgs / degree if degree > 0 else None,
            "queries_per_agent_tick": sum(queries.values()) / agent_ticks if agent_ticks else 0.0}


def verify(run: Run) -> dict:
    """Recompute each agent's cell from what *it* received (as recorded); compare centroids."""
    from viscover.control.law import control

    pb = run.problem
    scn = pb.scenario
    received = defaultdict(dict)  # (tick, agent) -> {peer: position}
    for t, frm, to, nbytes, msg in run.pos:
        received[(t, to)][frm] = np.asarray(msg.position, float)
    for d in run.disc:
        for k, p in zip(d.found, d.positions):
            received[(d.tick, d.sender)][k] = np.asarray(p, float)
    worst = 0.0
    worst_at = None
    checked = 0
    for t, by_agent in sorted(run.cmds.items()):
        for i, c in by_agent.items():
            known = received.get((t, i), {})
            nb = np.array([known[k] for k in sorted(known)]).reshape(-1, 2)
            try:
                cmd = control(pb.env, c.position, nb, density=pb.density, gain=scn.gain, dt=scn.dt,
                              sensing_range=scn.sensing_range)
            except ValueError:
                continue
            dev = float(np.hypot(*(cmd.centroid - np.asarray(c.centroid))))
            checked += 1
            if dev > worst:
                worst, worst_at = dev, (t, i)
    return {"checked": checked, "max_centroid_deviation": worst,
            "worst": {"tick": worst_at[0], "agent": worst_at[1]} if worst_at else None}


def dumps(obj) -> str:
    return json.dumps(obj, indent=1, default=float)
