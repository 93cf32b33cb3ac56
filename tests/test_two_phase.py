"""exact and lu over the runtime: a second exchange per tick, local data only.

Both controllers need something of the neighbours' cells (exact: the pieces of their
boundaries on the shared bisectors, eq. 10's neighbour term; lu: their views), so an
agent computes its cell, sends those, waits for the ones it needs and only then commands.
The distributed runs must reproduce the in-process controllers exactly (those are held
against finite differences and the paper elsewhere), and the second exchange must go
only where the paper says it has to: Voronoi neighbours for exact, known agents for lu,
none farther than 2r."""

import json

import numpy as np
import pytest
import shapely
from shapely.geometry import MultiPoint, box

from test_cores import KEYS, Agent, _cmds, _of
from viscover.agentd.compute import CellJob, run_job
from viscover.agentd.core import Phase
from viscover.bus.events import Message, Put, Timer
from viscover.control.law import Controller
from viscover.control.problem import load_scenario
from viscover.protocol import messages as m
from viscover.tools.inmemory import run_in_memory
from viscover.tools.launcher import RunOptions, run_distributed
from viscover.tools.mcap_io import read_run
from viscover.worldsim.simulate import simulate, step_all

STEPS = 10


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Memory-bus runs of exact and lu, with and without a sensing range."""
    out = {}
    for name in ("scene_b", "scene_b_range"):
        for ctl in ("exact", "lu"):
            path = tmp_path_factory.mktemp("two") / f"{name}-{ctl}.mcap"
            s = run_in_memory(RunOptions(scenario=name, steps=STEPS, controller=ctl,
                                         record=str(path)))
            out[name, ctl] = (s, read_run(path))
    return out


@pytest.mark.parametrize("ctl", ["exact", "lu"])
@pytest.mark.parametrize("name", ["scene_b", "scene_b_range"])
def test_the_distributed_run_is_the_in_process_controller(runs, name, ctl):
    s, _ = runs[name, ctl]
    ref = simulate(load_scenario(name), steps=STEPS, controller=ctl)
    traj = np.asarray(s["trajectory"])
    assert s["worldsim_exit"] == 0 and set(s["agent_exits"].values()) == {0}
    assert len(traj) == len(ref.positions)
    assert np.abs(traj - ref.positions).max() <= 1e-12


def _positions(log):
    by_tick = {}
    for r in log.by_kind("state"):
        d = r.json()
        by_tick.setdefault(d["tick"], {})[d["agent"]] = np.asarray(d["position"], float)
    return by_tick


def _extra(log, kind):
    """{tick: {(sender, recipient, is_reply)}} of the second exchange."""
    out = {}
    for r in log.by_kind(kind):
        d = r.json()
        to = int(r.topic.split("/")[3])
        out.setdefault(d["tick"], set()).add((d["sender"], to, bool(d.get("reply", False))))
    return out


def _geos_voronoi_neighbours(P, bounds):
    """Voronoi adjacency by GEOS inside Q_delta's box padded as the agents pad it."""
    minx, miny, maxx, maxy = bounds
    pad = 0.01 * min(maxx - minx, maxy - miny)
    frame = box(minx - pad, miny - pad, maxx + pad, maxy + pad)
    cells = shapely.voronoi_polygons(MultiPoint([tuple(p) for p in P]), extend_to=frame)
    polys = [c.intersection(frame) for c in cells.geoms]
    owner = [next(i for i, p in enumerate(P) if c.contains(shapely.Point(p))) for c in polys]
    adj = {i: set() for i in range(len(P))}
    for a in range(len(polys)):
        for b in range(a + 1, len(polys)):
            if polys[a].intersection(polys[b]).length > 1e-9:
                adj[owner[a]].add(owner[b])
                adj[owner[b]].add(owner[a])
    return adj


@pytest.mark.parametrize("name", ["scene_b", "scene_b_range"])
def test_exact_sends_its_pieces_to_its_voronoi_neighbours_only(runs, name):
    pb = load_scenario(name)
    r = pb.scenario.sensing_range
    _, log = runs[name, "exact"]
    pos, sent = _positions(log), _extra(log, "frontier")
    assert set(sent) == set(pos)
    for t, pairs in sent.items():
        P = np.array([pos[t][k] for k in sorted(pos[t])])
        adj = _geos_voronoi_neighbours(P, pb.env.free.bounds)
        for i in range(len(P)):
            want = {j for j in adj[i] if r is None or np.hypot(*(P[j] - P[i])) <= 2 * r}
            assert {b for a, b, _ in pairs if a == i} == want, (t, i)


def test_exact_pieces_lie_on_the_bisector_of_sender_and_recipient(runs):
    _, log = runs["scene_b", "exact"]
    pos = _positions(log)
    n = 0
    for rec in log.by_kind("frontier"):
        d = rec.json()
        to = int(rec.topic.split("/")[3])
        a, b = pos[d["tick"]][d["sender"]], pos[d["tick"]][to]
        for seg in d["segments"]:
            for q in np.asarray(seg, float):
                assert abs(np.hypot(*(q - a)) - np.hypot(*(q - b))) <= 1e-9
                n += 1
    assert n > 0


@pytest.mark.parametrize("name", ["scene_b", "scene_b_range"])
def test_lu_sends_views_to_known_agents_only_and_never_beyond_2r(runs, name):
    pb = load_scenario(name)
    r = pb.scenario.sensing_range
    _, log = runs[name, "lu"]
    pos, sent = _positions(log), _extra(log, "view")
    cmds = {}
    for rec in log.by_kind("cmd"):
        d = rec.json()
        cmds[d["tick"], d["sender"]] = set(d["known"])
    assert set(sent) == set(pos)
    for t, triples in sent.items():
        for a, b, reply in triples:
            if r is not None:
                assert np.hypot(*(pos[t][a] - pos[t][b])) <= 2 * r + 1e-9
            # a view goes to whom the sender knows, or answers one that knows it
            assert b in cmds[t, a] or (reply and a in cmds[t, b])
        # and whoever an agent knows gets its view
        for (tt, a), known in cmds.items():
            if tt == t:
                assert known <= {b for s, b, _ in triples if s == a}


def test_the_second_exchange_is_counted_in_the_agents_stats(runs):
    s, log = runs["scene_b", "exact"]
    per_agent = {}
    for rec in log.by_kind("frontier"):
        per_agent[rec.json()["sender"]] = per_agent.get(rec.json()["sender"], 0) + 1
    stats = {}
    for rec in log.by_kind("stats"):
        d = rec.json()
        stats[d["sender"]] = d
    for k, n in per_agent.items():
        assert stats[k]["extra_msgs"] == n
        assert stats[k]["extra_bytes"] > 0


# -- the core, event by event ----------------------------------------------------------
def _everyone(pb):
    return np.asarray(pb.scenario.agents, float)


def _phase1_of(pb, k, P, ctl):
    nb = tuple((j, *P[j]) for j in range(len(P)) if j != k)
    return run_job(pb, CellJob(position=tuple(P[k]), neighbors=nb, density=pb.density,
                               controller=ctl)).phase1


def _tick0_until_frontier(pb, ctl, **cfg):
    a = Agent(pb, controller=Controller(ctl), **cfg)
    P = _everyone(pb)
    others = {k: tuple(P[k]) for k in range(len(P)) if k != 0}
    from viscover.bus.events import Get, Liveliness
    for k in others:
        a.feed(Liveliness(KEYS.alive_agent(k), True))
    a.feed(Liveliness(KEYS.alive_world(), True))
    out = a.state(0, P[0])
    get = _of(out, Get)[0]
    q = m.decode(get.payload, m.Discover)
    inside = {k: p for k, p in others.items() if np.hypot(*(np.asarray(p) - P[0])) <= q.radius}
    out = a.answer(get, inside)
    return a, P, out


def _frontier_msg(pb, k, P, to):
    piece = _phase1_of(pb, k, P, "exact").pieces.get(to)
    segs = [] if piece is None else [(tuple(x), tuple(y)) for x, y in piece.segments.tolist()]
    return Message(KEYS.frontier(to, k), m.encode(
        m.Frontier(sender=k, tick=0, owner=tuple(P[k]), segments=segs)))


def test_exact_core_commands_only_after_every_voronoi_neighbour_sent_its_piece():
    pb = load_scenario("scene_b")
    a, P, out = _tick0_until_frontier(pb, "exact")
    assert a.core.phase is Phase.FRONTIER and not _cmds(out)
    sent = sorted(int(p.key.split("/")[3]) for p in _of(out, Put) if "/frontier/" in p.key)
    wait = sorted(a.core.open.frontier_wait)
    assert sent and set(wait) <= set(sent)
    for k in wait[:-1]:
        assert not _cmds(a.feed(_frontier_msg(pb, k, P, 0)))
        assert a.core.phase is Phase.FRONTIER
    cmds = _cmds(a.feed(_frontier_msg(pb, wait[-1], P, 0)))
    assert len(cmds) == 1
    ref = step_all(pb, P, controller="exact")[0]
    assert np.abs(np.asarray(cmds[0].velocity) - ref.velocity).max() <= 1e-12


def test_exact_core_goes_on_without_a_silent_neighbour_after_the_tick_timeout():
    pb = load_scenario("scene_b")
    a, P, _ = _tick0_until_frontier(pb, "exact", tick_timeout=5.0)
    wait = sorted(a.core.open.frontier_wait)
    for k in wait[1:]:
        a.feed(_frontier_msg(pb, k, P, 0))
    assert a.core.phase is Phase.FRONTIER
    assert not _cmds(a.feed(Timer(), at=4.0))
    cmds = _cmds(a.feed(Timer(), at=5.5))
    assert len(cmds) == 1 and a.core.phase is Phase.IDLE


def test_malformed_foreign_and_duplicate_second_exchange_messages_are_dropped():
    pb = load_scenario("scene_b")
    a, P, _ = _tick0_until_frontier(pb, "exact")
    k = sorted(a.core.open.frontier_wait)[0]
    before = a.core.counters.dropped
    good = _frontier_msg(pb, k, P, 0)
    a.feed(Message(KEYS.frontier(0, k), b"{\"sender\": 1"))          # not a message
    a.feed(Message(KEYS.frontier(0, (k + 1) % 4), good.payload))     # key and sender disagree
    a.feed(Message(KEYS.view(0, k), m.encode(m.View(                 # a view, to exact
        sender=k, tick=0, owner=tuple(P[k]), polygon=[(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)]))))
    a.feed(good)
    a.feed(good)                                                      # a second copy
    assert a.core.counters.dropped == before + 4
    assert a.core.phase is Phase.FRONTIER or _cmds(a.actions)


def test_lu_core_answers_a_view_from_an_agent_it_does_not_know():
    pb = load_scenario("scene_b_range")
    a, P, out = _tick0_until_frontier(pb, "lu")
    assert a.core.phase is Phase.FRONTIER
    known = set(a.core.open.frontier_wait)
    stranger = next((k for k in range(1, len(P)) if k not in known), None)
    assert {int(p.key.split("/")[3]) for p in _of(out, Put) if "/view/" in p.key} == known
    assert stranger is not None  # scene_b_range: agent 0 does not know everybody
    v = _phase1_of(pb, stranger, P, "lu").view
    poly = [tuple(map(float, q)) for q in np.asarray(v.polygon).reshape(-1, 2)]
    out = a.feed(Message(KEYS.view(0, stranger), m.encode(m.View(
        sender=stranger, tick=0, owner=tuple(P[stranger]), polygon=poly))))
    replies = [p for p in _of(out, Put) if p.key == KEYS.view(stranger, 0)]
    assert len(replies) == 1 and json.loads(replies[0].payload)["reply"] is True
    for k in sorted(known):
        v = _phase1_of(pb, k, P, "lu").view
        poly = [tuple(map(float, q)) for q in np.asarray(v.polygon).reshape(-1, 2)]
        out = a.feed(Message(KEYS.view(0, k), m.encode(m.View(
            sender=k, tick=0, owner=tuple(P[k]), polygon=poly))))
    cmds = _cmds(out)
    assert len(cmds) == 1


def test_the_cli_refuses_exact_in_realtime_and_lu_without_the_map():
    import subprocess
    import sys
    for extra in (["--controller", "exact", "--mode", "realtime"],
                  ["--controller", "lu", "--map", "sensed"]):
        p = subprocess.run([sys.executable, "-m", "viscover", "run", "scene_b", *extra],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and "--controller" in lines[0] and "Traceback" not in p.stderr


@pytest.mark.integration
@pytest.mark.parametrize("ctl", ["exact", "lu"])
def test_over_zenoh_the_run_is_the_in_process_controller(tmp_path, ctl):
    s = run_distributed(RunOptions(scenario="scene_b_range", steps=6, controller=ctl,
                                   record=str(tmp_path / "run.mcap")))
    ref = simulate(load_scenario("scene_b_range"), steps=6, controller=ctl)
    assert s["worldsim_exit"] == 0
    assert np.abs(np.asarray(s["trajectory"]) - ref.positions).max() <= 1e-12
    log = read_run(tmp_path / "run.mcap")
    assert log.by_kind("frontier" if ctl == "exact" else "view")


def test_near_coincident_agents_are_ignored_by_each_other_and_both_are_waited_for():
    """exact's projection can bring two agents within ulps of one vertex of Q_delta: they
    must neither crash a cell nor split a Voronoi edge in one agent's arithmetic only."""
    from viscover.geometry import compute_cell

    pb = load_scenario("scene_b")
    P = _everyone(pb)
    twin = P[1] + np.array([6e-16, -4e-16])
    Q = np.vstack([P, twin])                      # agent 4 stands on agent 1
    for k in (1, 4):
        others = np.delete(Q, k, axis=0)
        alone = np.delete(P, 1, axis=0)
        for cull in (True, False):
            c = compute_cell(pb.env, Q[k], others, density=pb.density, cull=cull)
            ref = compute_cell(pb.env, Q[k], alone, density=pb.density, cull=cull)
            assert c.mass == pytest.approx(ref.mass, rel=1e-12)
    # sandwiched between two twins on either side: a cell, not a crash
    c = compute_cell(pb.env, P[0], np.vstack([P[1:], P[0] + 1e-15, P[0] - 1e-15]),
                     density=pb.density)
    assert c.mass > 0
    for k in range(len(Q)):
        ph = _phase1_of(pb, k, Q, "exact")
        for j in ph.voronoi_neighbors:          # mutual, twins included
            assert k in _phase1_of(pb, j, Q, "exact").voronoi_neighbors, (k, j)
        if k not in (1, 4) and 1 in ph.voronoi_neighbors:
            assert 4 in ph.voronoi_neighbors


def test_the_run_summary_carries_the_second_exchange_per_agent(runs):
    s, log = runs["scene_b_range", "lu"]
    sent = {}
    for rec in log.by_kind("view"):
        k = rec.json()["sender"]
        sent[k] = sent.get(k, 0) + 1
    for k, a in s["agents"].items():
        assert a["extra_msgs"] == sent.get(int(k), 0) and a["extra_msgs"] <= a["sent_msgs"]
