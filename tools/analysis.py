"""What a recorded run says: summary, communication load, verification of the agents' cells.

Everything is computed from the raw records of the MCAP (topics and payloads), so it
works on any run, recorded anywhere, finished or truncated. Payloads are validated with
the wire models; invalid ones are counted, not trusted.

Agents come and go (``run --spawn``, ``--retire``, a crash): the MCAP's metadata holds
only the scenario, so the run's agents are the scenario's plus every id of the run's
traffic (worldsim records only ids of its roster), and an agent exists at tick t exactly
when worldsim sent it that tick's state (:meth:`Run.live`). Everything per tick (H_vis,
paths, the broadcast baseline N - 1) counts only the agents live at that tick.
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

__all__ = ["Run", "load_run", "summary", "commload", "verify", "H_series", "H_vis",
           "plot_paths"]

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
    def ids(self) -> list[int]:
        """Every agent of the run: the scenario's, and any id its traffic names (spawned
        agents are in no metadata; the recorder keeps only ids of the run's roster)."""
        seen = set(range(len(self.problem.scenario.agents)))
        for by_agent in self.states.values():
            seen.update(by_agent)
        for by_agent in self.cmds.values():
            seen.update(by_agent)
        for _, frm, to, _, _ in self.pos:
            seen.update((frm, to))
        seen.update(self.stats)
        seen.update(d.sender for d in self.disc)
        return sorted(seen)

    @property
    def n(self) -> int:
        """The number of agents of the run, spawned ones included (see :attr:`ids`)."""
        return len(self.ids)

    @property
    def spawned(self) -> list[int]:
        """Agents beyond the scenario's: worldsim spawned them during the run."""
        n0 = len(self.problem.scenario.agents)
        return [i for i in self.ids if i >= n0]

    @property
    def ticks(self) -> list[int]:
        return sorted(self.states)

    def live(self, t: int) -> list[int]:
        """The agents live at tick ``t``: those worldsim sent the tick's state to (a
        spawned agent before its first tick, a retired one after it left, are not)."""
        return sorted(self.states.get(t, {}))

    def live_ticks(self, i: int) -> list[int]:
        """The ticks at which agent ``i`` was live."""
        return [t for t in self.ticks if i in self.states[t]]

    def positions(self, t: int) -> dict[int, np.ndarray]:
        return {i: np.asarray(s.position, float) for i, s in self.states[t].items()}

    @property
    def wall_time(self) -> float:
        times = [r.log_time for r in self.log.records]
        return (max(times) - min(times)) / 1e9 if times else 0.0


def load_run(path) -> Run:
    """Read and decode a recorded run. Raises NotAnMcap (and ScenarioError)."""
    log = read_run(path)
    try:
        scn = log.scenario_json
    except ValueError:  # metadata has no checksum: one flipped byte there is bad JSON
        from viscover.tools.mcap_io import NotAnMcap

        raise NotAnMcap(f"{path}: the scenario metadata is damaged (not valid JSON); "
                        "without it the run cannot be read") from None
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
    """H_vis at the given ticks, computed centrally from the recorded positions of the
    agents live at each (:meth:`Run.live`)."""
    from viscover.geometry.objective import free_space_mass

    total = free_space_mass(run.problem.env, run.problem.density)
    return [H_vis(run.problem, run.positions(t), total_mass=total) for t in ticks]


def H_vis(pb: Problem, positions: dict[int, np.ndarray], *,
          total_mass: float | None = None) -> float:
    """H_vis of the agents at ``positions`` ({id: position}: only those on the map, since
    an agent that is not there covers nothing and shrinks nobody's cell)."""
    from viscover.geometry.objective import coverage_cost, free_space_mass
    from viscover.worldsim.simulate import step_all

    if total_mass is None:
        total_mass = free_space_mass(pb.env, pb.density)
    ids = sorted(positions)
    pts = np.array([positions[i] for i in ids], float).reshape(-1, 2)
    cmds = step_all(pb, pts, hold_outside=True) if len(ids) else []
    return coverage_cost([c.cell for c in cmds if c is not None], penalty=pb.penalty,
                         total_mass=total_mass)


def plot_paths(frames: list[dict[int, np.ndarray]],
               first: list[int]) -> tuple[list[int], np.ndarray]:
    """Agents' paths shaped for ``tools.plot.plot_run``, which draws column j of a
    (T, N, 2) array as one path, marks its first row as the start and its last as the
    end, and colours it as the j-th of the cells it is given.

    ``frames``: per tick, {id: position} of the agents live then; ``first``: the ids whose
    final cells go to ``plot_run``, in that order (so that each path has its cell's
    colour). Returns (ids in column order, array). An agent's column holds its position
    at the ticks it was live; before its first tick its first position, after its last
    its last (zero-length segments: a spawned agent starts where it appeared, a retired
    one ends where it left), and NaN in a gap between two stays (no line across it).
    """
    every = sorted({i for f in frames for i in f})
    order = [i for i in first if i in every] + [i for i in every if i not in first]
    traj = np.full((len(frames), len(order), 2), np.nan)
    for j, i in enumerate(order):
        at = [k for k, f in enumerate(frames) if i in f]
        for k in at:
            traj[k, j] = frames[k][i]
        traj[:at[0], j] = traj[at[0], j]
        traj[at[-1] + 1:, j] = traj[at[-1], j]
    return order, traj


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


def _file_report(run: Run) -> dict:
    """What reading the file found: records that failed validation, and the damage."""
    return {"invalid_records": run.invalid, "truncated": run.log.truncated,
            "damaged": run.log.damaged, "file_problems": run.log.problems,
            "unreadable_chunks": run.log.unreadable_chunks,
            "missing_messages": run.log.missing_messages,
            "trailing_bytes": run.log.trailing_bytes}


def summary(run: Run) -> dict:
    pb = run.problem
    ticks = run.ticks
    who = {"agents": run.n, "spawned": run.spawned}
    if not ticks:
        return {"scenario": pb.scenario.name, "run_id": run.log.run_id, **who,
                "ticks": 0, **_file_report(run), "recorder": recorder_counts(run)}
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
    live = run.live(last)
    return {
        "scenario": pb.scenario.name, "run_id": run.log.run_id, **who,
        "live_at_end": live,
        "left": [i for i in run.ids if i not in live and any(i in run.states[t] for t in ticks)],
        "ticks": last, "wall_time_s": run.wall_time,
        "converged": bool(max_err is not None and max_err < pb.scenario.tolerance),
        "final_max_error": max_err, "H_vis_first": H[0], "H_vis_last": H[1],
        "violations": violations,
        "final_positions": {str(i): list(s.position) for i, s in sorted(run.states[last].items())},
        "position_messages": {str(i): {"sent": sent[i], "received": recv[i]} for i in run.ids},
        **_file_report(run),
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
    """Per-agent load per tick from the raw traffic, cross-checked with the agents' counters.

    The broadcast baseline is N - 1 peers per tick with N the agents live at *that* tick
    (:meth:`Run.live`): with spawns and retirements a run has more agents in all than at
    any one tick, and an agent counts only the ticks it was live. ``vs_broadcast`` is an
    agent's peers per tick over that tick's N - 1, averaged over its ticks."""
    ids = run.ids
    ticks = run.ticks
    per_tick = {i: defaultdict(lambda: [0, 0, 0, 0, set()]) for i in ids}  # sm sb rm rb peers
    for t, frm, to, nbytes, _ in run.pos:
        if frm in per_tick:
            c = per_tick[frm][t]
            c[0] += 1
            c[1] += nbytes
            c[4].add(to)
        if to in per_tick:
            c = per_tick[to][t]
            c[2] += 1
            c[3] += nbytes
            c[4].add(frm)
    queries = defaultdict(int)
    discoveries = defaultdict(int)
    for d in run.disc:
        queries[d.sender] += len(d.tiles)
        discoveries[d.sender] += 1
    others = {t: len(run.states[t]) - 1 for t in ticks}  # N - 1 at each tick
    agents = {}
    for i in ids:
        live = run.live_ticks(i)
        rows = [per_tick[i][t] for t in live] or [[0, 0, 0, 0, set()]]

        def stat(k):
            v = [r[k] for r in rows]
            return {"mean": float(np.mean(v)), "max": int(max(v))}
        baseline = [others[t] for t in live]
        shares = [len(per_tick[i][t][4]) / others[t] for t in live if others[t] > 0]
        agents[str(i)] = {
            "ticks": len(live), "first_tick": live[0] if live else None,
            "last_tick": live[-1] if live else None,
            "sent_msgs": stat(0), "sent_bytes": stat(1),
            "recv_msgs": stat(2), "recv_bytes": stat(3),
            "peers": {"mean": float(np.mean([len(r[4]) for r in rows])),
                      "max": int(max(len(r[4]) for r in rows))},
            "broadcast_peers": float(np.mean(baseline)) if baseline else 0.0,
            "vs_broadcast": float(np.mean(shares)) if shares else None,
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
            if pc.sent_msgs != raw and not (run.log.truncated or run.log.damaged):
                disagreements.append({"agent": i, "peer": int(peer), "counter": pc.sent_msgs,
                                      "recorded": raw})
    # the paper's floor: an agent needs only its VLVC neighbours' positions
    agent_ticks = sum(len(run.states[t]) for t in ticks)
    degrees = [len(c.neighbors) for t in ticks for c in run.cmds.get(t, {}).values()]
    msgs = len(run.pos) / agent_ticks if agent_ticks else 0.0
    degree = float(np.mean(degrees)) if degrees else 0.0
    # the baseline over all agent-ticks: N - 1 of each tick, once per agent live then
    baseline = (sum(len(run.states[t]) * others[t] for t in ticks) / agent_ticks
                if agent_ticks else 0.0)
    return {"agents": agents, "broadcast_peers": baseline,
            "broadcast_peers_max": max(others.values(), default=0),
            "broadcast_baseline": "N - 1 peers, N the agents live at each tick",
            "counters_checked": len(run.stats),
            "disagreements": disagreements, "truncated": run.log.truncated,
            "pos_msgs_per_agent_tick": msgs, "mean_vlvc_degree": degree,
            "ratio_to_degree": msgs / degree if degree > 0 else None,
            "queries_per_agent_tick": sum(queries.values()) / agent_ticks if agent_ticks else 0.0}


def _sources(run: Run):
    """What the records say an agent could know at a tick: {(tick, agent): {peer:
    position}} from the position messages and its own discovery replies; the widest
    discovery radius per (tick, querier); and where each agent was at each tick (its
    command's position, which is what its messages and queries carry; else its state)."""
    direct: dict[tuple[int, int], dict[int, np.ndarray]] = defaultdict(dict)
    for t, frm, to, nbytes, msg in run.pos:
        direct[(t, to)][frm] = np.asarray(msg.position, float)
    for d in run.disc:  # a reply overwrites a position message (_on_query_done)
        for k, p in zip(d.found, d.positions):
            direct[(d.tick, d.sender)][k] = np.asarray(p, float)
    asked: dict[tuple[int, int], float] = {}
    for d in run.disc:
        asked[(d.tick, d.sender)] = max(asked.get((d.tick, d.sender), 0.0), d.radius)
    here = {}
    for t, by_agent in run.states.items():
        for i, st in by_agent.items():
            here[(t, i)] = np.asarray(st.position, float)
    for t, by_agent in run.cmds.items():
        for i, c in by_agent.items():
            here[(t, i)] = np.asarray(c.position, float)
    return direct, asked, here


def verify(run: Run) -> dict:
    """Recompute each agent's cell from what *it* knew (as recorded); compare centroids.

    An agent learns a peer's position for tick t three ways (``agentd.core``): a position
    message of tick t (``_exchange_done``), a reply to its own discovery query
    (``_on_query_done``), and a peer's discovery query of tick t that it answered while
    its own tick t was open (``_answer``: the query carries the querier's position). The
    first two are in the records as they are; of the third, the querier's
    DiscoveryRecord (its radius) and its command (its position at t). Which of them the
    agent had when its cell went out depends on timing (a query answered after its
    command, a position message after its exchange closed, came too late), and its
    command lists whom it knew (``known``). So the cell is recomputed from exactly those
    peers, each at the position the records give it: a faithful run deviates by 0, and
    a centroid that does not follow from the agent's own inputs shows. A listed peer the
    records cannot place is ``unexplained`` (a log cut short, or a position the agent was
    never sent). A command without ``known`` (an older recording) is checked against
    every position message and reply it received.
    """
    from viscover.control.law import control

    pb = run.problem
    scn = pb.scenario
    direct, asked, here = _sources(run)
    worst = 0.0
    worst_at = None
    checked = 0
    unexplained = []
    for t, by_agent in sorted(run.cmds.items()):
        for i, c in sorted(by_agent.items()):
            have = direct.get((t, i), {})
            if "known" not in c.model_fields_set:
                known = have
            else:
                known = {}
                p = np.asarray(c.position, float)
                for k in c.known:
                    q = here.get((t, k))
                    if k in have:
                        known[k] = have[k]
                    elif q is not None and (t, k) in asked and \
                            float(np.hypot(*(q - p))) <= asked[(t, k)]:
                        known[k] = q  # k asked, and i answered it in time
                    else:
                        unexplained.append({"tick": t, "agent": i, "peer": k})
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
            "worst": {"tick": worst_at[0], "agent": worst_at[1]} if worst_at else None,
            "unexplained": unexplained}


def dumps(obj) -> str:
    return json.dumps(obj, indent=1, default=float)
