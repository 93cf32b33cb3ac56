"""The agent and world cores as event sequences: no zenoh, no processes, time as input.

Each test drives one core through a situation the distributed runtime must survive (a
departure mid-tick, an outage and its reconciliation, a rejoin, a join, a ghost ruled
out, a slow replier) and checks the actions it takes. Cells are computed by the real
job function, and positions and messages are the real wire format."""

import subprocess
import sys

import numpy as np
import pytest

from viscover.agentd.compute import run_job
from viscover.agentd.core import AgentConfig, AgentCore, Phase
from viscover.bus.events import (Compute, Computed, Exit, Finalize, Get, Liveliness,
                                 LivelinessGet, LinkPoll, Message, Put, QueryArrived,
                                 QueryDone, QueryReply, Reply, SetQueryables, Stop, Timer)
from viscover.bus.outage import RECONCILE_AFTER, SETTLE, STEADY_LINK
from viscover.control.options import Comm
from viscover.control.problem import load_scenario
from viscover.protocol import messages as m
from viscover.protocol.keys import RunKeys
from viscover.worldsim.core import WorldConfig, WorldCore, WorldPhase

KEYS = RunKeys("t")


@pytest.fixture(scope="module")
def pb():
    return load_scenario("scene_b")


class Agent:
    """One agent core with a clock; runs its Compute jobs inline, keeps every action."""

    def __init__(self, pb, i=0, *, zid="R", routerless=False, **cfg):
        self.pb = pb
        self.now = 0.0
        self.core = AgentCore(pb, i, KEYS, config=AgentConfig(**cfg), now=0.0,
                              router_zid=None if routerless else zid, routerless=routerless)
        self.actions = list(self.core.start(0.0))
        self.id = i

    def feed(self, event, at=None):
        if at is not None:
            self.now = at
        out = self.core.handle(event, self.now)
        done = []
        while out:
            a = out.pop(0)
            if isinstance(a, Compute):
                out += self.core.handle(Computed(a.request, run_job(self.pb, a.job)), self.now)
            else:
                done.append(a)
        self.actions += done
        return done

    def state(self, tick, pos, *, max_step=0.0, epoch=0, at=None):
        msg = m.State(agent=self.id, tick=tick, position=tuple(pos), max_step=max_step, epoch=epoch)
        return self.feed(Message(KEYS.state(self.id), m.encode(msg)), at)

    def position(self, sender, tick, pos, listen=(100.0,) * 8):
        msg = m.Position(sender=sender, tick=tick, position=tuple(pos), listen=list(listen))
        return self.feed(Message(KEYS.pos(self.id, sender), m.encode(msg)))

    def answer(self, get: Get, who):
        """Answer a discovery Get with the agents ``who`` = {id: position}, then close it."""
        q = m.decode(get.payload, m.Discover)
        out = []
        for k, pos in who.items():
            f = m.Found(sender=k, tick=q.tick, position=tuple(pos), listen=[100.0] * 8)
            out += self.feed(QueryReply(get.request, f"viscover/t/tile/0/0/{k}", m.encode(f)))
        return out + self.feed(QueryDone(get.request))


def _of(actions, kind):
    return [a for a in actions if isinstance(a, kind)]


def _cmds(actions):
    return [m.decode(a.payload, m.Command) for a in _of(actions, Put) if "/cmd/" in a.key]


def _pos_to(actions):
    return sorted(int(a.key.split("/")[3]) for a in _of(actions, Put) if "/pos/" in a.key)


def _first_tick(a: Agent, pb):
    """Tick 0: nobody known, so the agent discovers everybody; returns the command."""
    agents = {k: pb.scenario.agents[k] for k in range(len(pb.scenario.agents)) if k != a.id}
    for k in agents:
        a.feed(Liveliness(KEYS.alive_agent(k), True))
    a.feed(Liveliness(KEYS.alive_world(), True))
    out = a.state(0, pb.scenario.agents[a.id])
    gets = _of(out, Get)
    assert len(gets) == 1 and a.core.phase is Phase.DISCOVER
    a.radius = m.decode(gets[0].payload, m.Discover).radius
    out = a.answer(gets[0], agents)
    cmds = _cmds(out)
    assert len(cmds) == 1 and cmds[0].certified and a.core.phase is Phase.IDLE
    return cmds[0]


def _second_tick(a: Agent, pb, c0):
    """Tick 1 at the commanded position: the partners of tick 0 are contacts now."""
    p1 = np.asarray(pb.scenario.agents[a.id]) + pb.scenario.dt * np.asarray(c0.velocity)
    out = a.state(1, p1, max_step=0.05)
    contacts = _pos_to(out)
    assert contacts and a.core.phase is Phase.EXCHANGE
    return contacts


def test_the_cores_import_no_zenoh():
    code = ("import sys; import viscover.agentd.core, viscover.worldsim.core, "
            "viscover.tools.inmemory, viscover.bus.memory; "
            "print('zenoh' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_a_first_tick_discovers_and_certifies(pb):
    a = Agent(pb)
    assert _of(a.actions, SetQueryables)[0].keys >= {KEYS.tile_unplaced(0)}
    c0 = _first_tick(a, pb)
    p = np.asarray(pb.scenario.agents[0])
    inside = [k for k in (1, 2, 3) if np.hypot(*(np.asarray(pb.scenario.agents[k]) - p)) <= a.radius]
    assert c0.known == inside and c0.neighbors
    assert a.core.counters.dropped == 3 - len(inside)   # replies from beyond the radius
    # the next position's tile is declared before the command goes out
    last_q = _of(a.actions, SetQueryables)[-1]
    assert any("/tile/" in k and "/u/" not in k for k in last_q.keys)


def test_a_departure_mid_tick_releases_the_wait_once_the_link_is_seen_up(pb):
    a = Agent(pb)
    c0 = _first_tick(a, pb)
    contacts = _second_tick(a, pb, c0)
    gone = contacts[0]
    for k in contacts[1:]:
        p = pb.scenario.agents[k]
        assert a.position(k, 1, p) == []  # still waiting for the one that will leave
    a.feed(Liveliness(KEYS.alive_agent(gone), False), at=1.0)
    assert a.core.phase is Phase.EXCHANGE        # a DELETE alone is not a departure
    assert a.core.deadline() == pytest.approx(1.0 + SETTLE, abs=1e-3)
    out = a.feed(LinkPoll("R"), at=1.0 + 2 * SETTLE)   # a poll after t + settle: it left
    assert gone in a.core.dead and a.core.phase is not Phase.EXCHANGE
    # its ghost (last position) keeps the certificate honest: a query rules it out
    gets = _of(out, Get)
    if gets:
        out = a.answer(gets[0], {k: pb.scenario.agents[k] for k in contacts[1:]})
    cmds = _cmds(out)
    assert len(cmds) == 1 and cmds[0].certified and gone not in cmds[0].known


def test_a_delete_with_the_router_going_is_no_departure_and_nothing_times_out(pb):
    a = Agent(pb, tick_timeout=5.0)
    c0 = _first_tick(a, pb)
    contacts = _second_tick(a, pb, c0)
    a.feed(Liveliness(KEYS.alive_agent(contacts[0]), False), at=1.0)
    a.feed(LinkPoll(None), at=1.04)               # the router went: the link's DELETEs
    for t in (2.0, 50.0, 100.0):                  # no router: hold still, no tick timeout
        a.feed(LinkPoll(None), at=t)
        assert a.feed(Timer()) == [] and a.core.phase is Phase.EXCHANGE
    assert contacts[0] not in a.core.dead


def test_an_outage_and_a_reconciliation_drop_who_did_not_come_back(pb):
    a = Agent(pb)
    c0 = _first_tick(a, pb)
    contacts = _second_tick(a, pb, c0)
    a.feed(LinkPoll(None), at=1.0)
    a.feed(LinkPoll("R2"), at=3.0)               # a restarted router: resume
    assert a.core.phase is Phase.EXCHANGE and not a.core.rejoin_wanted
    # worldsim resends the open tick: the agent resends its positions of that tick
    resent = a.state(1, a.core.open.p)
    assert _pos_to(resent) == contacts
    a.feed(LinkPoll("R2"), at=3.0 + RECONCILE_AFTER)
    out = a.feed(Timer())
    lg = _of(out, LivelinessGet)
    assert len(lg) == 1
    there = frozenset({KEYS.alive_world()} | {KEYS.alive_agent(k) for k in contacts[1:]})
    a.feed(QueryDone(lg[0].request, there))
    assert contacts[0] in a.core.dead and contacts[0] not in a.core.alive
    for k in contacts[1:]:
        a.position(k, 1, pb.scenario.agents[k])
    assert a.core.phase is not Phase.EXCHANGE     # nobody left to wait for


def test_back_on_the_same_router_the_agent_rejoins_as_a_newcomer(pb):
    a = Agent(pb)
    c0 = _first_tick(a, pb)
    _second_tick(a, pb, c0)
    a.feed(LinkPoll(None), at=1.0)
    out = a.feed(LinkPoll("R"), at=9.0)          # the same router: we alone were cut off
    assert a.core.phase is Phase.IDLE and a.core.closed_tick == -1
    assert any(KEYS.tile_unplaced(0) in q.keys for q in _of(out, SetQueryables))
    # the run went on without us: the next state is a later tick, opened as a newcomer
    p = a.core.snap.get(1, (np.asarray(pb.scenario.agents[0]),))[0] if a.core.snap else \
        pb.scenario.agents[0]
    out = a.state(40, pb.scenario.agents[0], epoch=1, at=12.0)
    assert a.core.open is not None and a.core.open.t == 40 and a.core.open.contacts == []
    assert _pos_to(out) == []


def test_a_join_makes_agents_distrust_their_radii_and_ask_the_unplaced(pb):
    a = Agent(pb)
    c0 = _first_tick(a, pb)
    p1 = np.asarray(pb.scenario.agents[0]) + pb.scenario.dt * np.asarray(c0.velocity)
    out = a.state(1, p1, max_step=0.05, epoch=1)  # somebody joined: a new epoch
    for k in _pos_to(out):
        out += a.position(k, 1, pb.scenario.agents[k])
    gets = _of(out, Get)
    assert gets, "a join must trigger a discovery"
    assert KEYS.tile_unplaced_query() in gets[0].keys


def test_a_ghost_is_ruled_out_by_a_query_that_does_not_find_it(pb):
    a = Agent(pb)
    _first_tick(a, pb)
    know = a.core.know
    partner = sorted(know.previous)[-1]
    know.forget(partner)                          # a false departure leaves a ghost
    assert partner in know.ghosts
    p = a.core.snap[0][0]
    out = a.state(1, p, max_step=0.0)
    for k in _pos_to(out):
        out += a.position(k, 1, pb.scenario.agents[k])
    gets = _of(out, Get)
    assert gets, "the ghost must block the certificate"
    others = {k: pb.scenario.agents[k] for k in (1, 2, 3) if k != partner}
    out = a.answer(gets[0], others)   # the query finds nobody where it was
    cmds = _cmds(out)
    assert len(cmds) == 1 and cmds[0].certified and partner not in cmds[0].known
    assert partner not in a.core.know.ghosts


def test_a_query_for_the_next_tick_waits_for_it_and_is_answered_then(pb):
    a = Agent(pb)
    _first_tick(a, pb)
    q = m.Discover(sender=2, tick=1, position=tuple(pb.scenario.agents[2]), radius=50.0,
                   listen=[10.0] * 8)
    out = a.feed(QueryArrived("h1", "viscover/t/tile/1/1/*", m.encode(q)))
    assert out == []                              # a slow replier: it holds the query
    out = a.state(1, a.core.snap[0][0], max_step=0.0)
    replies = _of(out, Reply)
    assert len(replies) == 1 and replies[0].handle == "h1"
    f = m.decode(replies[0].payload, m.Found)
    assert f.sender == 0 and f.tick == 1 and replies[0].key.endswith("/0")
    assert Finalize("h1") in out


def test_while_waiting_for_slow_replies_it_still_answers_others(pb):
    a = Agent(pb)
    for k in (1, 2, 3):
        a.feed(Liveliness(KEYS.alive_agent(k), True))
    out = a.state(0, pb.scenario.agents[0])
    (get,) = _of(out, Get)
    q = m.Discover(sender=1, tick=0, position=tuple(pb.scenario.agents[1]), radius=50.0,
                   listen=[10.0] * 8)
    out = a.feed(QueryArrived("h2", "viscover/t/tile/0/0/*", m.encode(q)))
    assert _of(out, Reply) and a.core.phase is Phase.DISCOVER   # no deadlock
    out = a.answer(get, {k: pb.scenario.agents[k] for k in (1, 2, 3)})
    assert len(_cmds(out)) == 1


def test_spoofed_and_malformed_messages_are_dropped_and_counted(pb):
    a = Agent(pb)
    before = a.core.counters.dropped
    a.feed(Message(KEYS.pos(0, 1), b"not json"))
    good = m.encode(m.Position(sender=2, tick=0, position=(1.0, 1.0), listen=[1.0]))
    a.feed(Message(KEYS.pos(0, 1), good))        # the key says 1, the message says 2
    a.feed(Message(KEYS.state(0), m.encode(m.State(agent=3, tick=0, position=(1.0, 1.0)))))
    assert a.core.counters.dropped == before + 3


def test_world_done_and_stop_send_the_last_counters_and_exit(pb):
    a = Agent(pb, routerless=True)
    out = a.feed(Message(KEYS.world(), m.encode(m.World(status="done"))))
    assert [x.code for x in _of(out, Exit)] == [0]
    assert any("/stats/" in p.key for p in _of(out, Put))
    b = Agent(pb, routerless=True)
    assert [x.code for x in _of(b.feed(Stop()), Exit)] == [0]


def test_an_agent_without_its_world_exits_after_the_world_timeout(pb):
    a = Agent(pb, world_timeout=2.0)
    a.feed(Liveliness(KEYS.alive_world(), True))
    a.feed(Liveliness(KEYS.alive_world(), False), at=1.0)
    a.feed(LinkPoll("R"), at=1.5)
    a.feed(Timer())
    assert a.core.world_gone_since == 1.5
    a.feed(LinkPoll("R"), at=3.6)
    out = a.feed(Timer())
    assert [x.code for x in _of(out, Exit)] == [3]


def test_broadcast_mode_sends_to_everyone_of_the_scenario(pb):
    a = Agent(pb, comm=Comm.BROADCAST)
    out = a.state(0, pb.scenario.agents[0])
    assert _pos_to(out) == [1, 2, 3]


# -- the world core -----------------------------------------------------------------------
class World:
    def __init__(self, pb, *, zid="R", spawns=None, **cfg):
        self.now = 0.0
        self.core = WorldCore(pb, KEYS, config=WorldConfig(**cfg), now=0.0, router_zid=zid,
                              spawns=spawns)
        self.actions = list(self.core.start(0.0))

    def feed(self, event, at=None):
        if at is not None:
            self.now = at
        out = self.core.handle(event, self.now)
        self.actions += out
        return out

    def cmd(self, i, tick, pos, vel=(0.0, 0.0), centroid=None):
        if centroid is None:  # not converged unless the test says so
            centroid = (pos[0] + vel[0] + 1.0, pos[1] + vel[1])
        c = m.Command(sender=i, tick=tick, velocity=vel, centroid=centroid, position=pos,
                      mass=1.0, rho=1.0, certified=True)
        return self.feed(Message(KEYS.cmd(i), m.encode(c)))


def _states(actions):
    return sorted((m.decode(a.payload, m.State).agent, m.decode(a.payload, m.State).tick)
                  for a in _of(actions, Put) if "/state/" in a.key)


def test_the_world_waits_for_everyone_then_holds_the_barrier(pb):
    w = World(pb)
    for k in range(3):
        w.feed(Liveliness(KEYS.alive_agent(k), True))
    assert w.core.phase is WorldPhase.WAITING
    out = w.feed(Liveliness(KEYS.alive_agent(3), True))
    assert _states(out) == [(0, 0), (1, 0), (2, 0), (3, 0)]
    agents = pb.scenario.agents
    for k in range(3):
        assert _states(w.cmd(k, 0, tuple(agents[k]), vel=(0.1, 0.0))) == []
    out = w.cmd(3, 0, tuple(agents[3]), vel=(0.1, 0.0))
    assert _states(out) == [(0, 1), (1, 1), (2, 1), (3, 1)]
    # a stale or duplicate command changes nothing
    before = w.core.dropped
    w.cmd(0, 0, tuple(agents[0]))
    assert w.core.dropped == before + 1


def test_a_departure_releases_the_barrier_and_an_outage_resends_the_open_tick(pb):
    w = World(pb)
    for k in range(4):
        w.feed(Liveliness(KEYS.alive_agent(k), True))
    agents = pb.scenario.agents
    for k in range(3):
        w.cmd(k, 0, tuple(agents[k]), vel=(0.1, 0.0))
    assert w.feed(Liveliness(KEYS.alive_agent(3), False), at=1.0) == []
    out = w.feed(LinkPoll("R"), at=1.0 + 2 * SETTLE) + w.feed(Timer())
    assert _states(out) == [(0, 1), (1, 1), (2, 1)]
    # the router restarts mid-tick: the open tick's states go out again after a moment
    w.feed(LinkPoll(None), at=2.0)
    w.feed(LinkPoll("R2"), at=3.0)
    assert w.core.deadline() is not None and w.core.deadline() <= 3.0 + 1.0 + 1e-9
    w.feed(LinkPoll("R2"), at=4.01)
    out = w.feed(Timer())
    assert _states(out) == [(0, 1), (1, 1), (2, 1)]
    # whoever did not come back after the outage is dropped
    w.feed(LinkPoll("R2"), at=3.0 + RECONCILE_AFTER)
    out = w.feed(Timer())
    (lg,) = _of(out, LivelinessGet)
    w.feed(QueryDone(lg.request, frozenset({KEYS.alive_agent(0), KEYS.alive_agent(1)})),
           at=3.0 + RECONCILE_AFTER + 0.01)
    assert w.core.alive == {0, 1}


def test_the_world_refuses_an_unsafe_command_and_counts_it(pb):
    w = World(pb)
    for k in range(4):
        w.feed(Liveliness(KEYS.alive_agent(k), True))
    agents = pb.scenario.agents
    for k in range(1, 4):
        w.cmd(k, 0, tuple(agents[k]))
    w.cmd(0, 0, tuple(agents[0]), vel=(-100.0, 0.0))   # straight through the wall
    assert w.core.unsafe == 1 and w.core.violations == 0
    assert np.allclose(w.core.pos[0], agents[0])


def test_the_world_ends_the_run_when_converged_and_collects_counters(pb):
    w = World(pb, collect_for=1.0)
    for k in range(4):
        w.feed(Liveliness(KEYS.alive_agent(k), True))
    agents = pb.scenario.agents
    out = []
    for k in range(4):
        out += w.cmd(k, 0, tuple(agents[k]), centroid=tuple(agents[k]))  # converged
    done = [m.decode(a.payload, m.World) for a in _of(out, Put) if a.key == KEYS.world()]
    assert [d.status for d in done] == ["done"] and w.core.converged
    assert w.core.phase is WorldPhase.FINISHING
    w.feed(Timer(), at=1.5)
    assert w.core.done and w.core.exit_code == 0


def test_a_spawn_onto_a_robot_is_placed_at_the_nearest_clear_point(pb):
    """Agent 4 is spawned 0.1 from agent 0 (robots of radius delta = 0.15 touch closer
    than 0.3): it joins at once, as any spawn does, but stands 0.3 from agent 0, on the
    line from agent 0 through its spawn point (the nearest clear point, to the
    placement's overreach), and its first state says so. A spawn on a free spot stands
    where it was asked for."""
    from viscover.geometry.placement import OVERREACH

    agents = pb.scenario.agents
    spot = np.array([agents[0][0] + 0.1, agents[0][1]])
    w = World(pb, spawns={4: tuple(spot), 5: (7.5, 5.0)})
    for k in range(4):
        w.feed(Liveliness(KEYS.alive_agent(k), True))
    w.feed(Liveliness(KEYS.alive_agent(5), True))
    assert 5 in w.core.alive and w.core.pos[5].tolist() == [7.5, 5.0]
    w.feed(Liveliness(KEYS.alive_agent(4), True))
    assert 4 in w.core.alive
    q = w.core.pos[4]
    assert np.hypot(*(q - np.asarray(agents[0]))) >= 0.3
    assert np.hypot(*(q - spot)) <= 0.3 * OVERREACH - 0.1 + 1e-9
    assert pb.env.contains(*q)
    out = []
    for k in [0, 1, 2, 3, 5]:
        out += w.cmd(k, 0, tuple(w.core.pos[k]))
    out += w.cmd(4, 0, tuple(q))
    states = [m.decode(a.payload, m.State) for a in _of(out, Put) if "/state/4/" in a.key
              or a.key.endswith("/state/4")]
    assert states and np.allclose(states[-1].position, w.core.pos[4])
    assert w.core.summary()["spawns_moved"] == 1
    assert w.core.summary()["spawns_overlapping"] == 0


def test_an_agent_back_onto_a_robot_is_placed_clear_of_it(pb):
    """Agent 3 leaves; while it is away nobody keeps clear of its robot, and agent 2 is
    driven onto its spot. When agent 3 comes back (a restart), it would share agent 2's
    cell and never part from it: it is placed at the nearest clear point, 2R from agent
    2, and its next state says so. An agent back onto a free spot stays where it was."""
    from viscover.geometry.placement import OVERREACH

    w = World(pb)
    for k in range(4):
        w.feed(Liveliness(KEYS.alive_agent(k), True))
    agents = np.asarray(pb.scenario.agents, float)
    for k in range(3):
        w.cmd(k, 0, tuple(agents[k]))
    w.feed(Liveliness(KEYS.alive_agent(3), False), at=1.0)
    w.feed(LinkPoll("R"), at=1.0 + 2 * SETTLE)
    w.feed(Timer())
    assert w.core.alive == {0, 1, 2} and w.core.t == 1
    spot = agents[3]
    w.cmd(0, 1, tuple(agents[0]))
    w.cmd(1, 1, tuple(agents[1]))
    w.core.pos[2] = spot + (0.05, 0.0)  # where a command of agent 2 could have brought it
    w.cmd(2, 1, tuple(w.core.pos[2]))
    assert w.core.t == 2
    w.feed(Liveliness(KEYS.alive_agent(3), True), at=2.0)
    q = w.core.pos[3]
    clearance = 2 * pb.scenario.delta
    assert np.hypot(*(q - w.core.pos[2])) >= clearance
    assert np.hypot(*(q - spot)) <= clearance * OVERREACH - 0.05 + 1e-9
    assert pb.env.contains(*q)
    out = []
    for k in range(3):
        out += w.cmd(k, 2, tuple(w.core.pos[k]))
    states = [m.decode(a.payload, m.State) for a in _of(out, Put) if "/state/" in a.key]
    mine = [st for st in states if st.agent == 3]
    assert mine and np.allclose(mine[-1].position, q)
    summary = w.core.summary()
    assert summary["rejoins_moved"] == 1 and summary["rejoins_overlapping"] == 0
    assert summary["spawns_moved"] == 0
    # away and back with nobody on its spot: it stays
    w.feed(Liveliness(KEYS.alive_agent(1), False), at=3.0)
    w.feed(LinkPoll("R"), at=3.0 + 2 * SETTLE)
    w.feed(Timer())
    before = w.core.pos[1].copy()
    w.feed(Liveliness(KEYS.alive_agent(1), True), at=4.0)
    assert w.core.pos[1].tolist() == before.tolist() and w.core.rejoins_moved == 1


@pytest.mark.parametrize("comm", ["broadcast", "neighbors"])
def test_a_spawn_onto_a_robot_holds_nobody_up(tmp_path, comm):
    """The whole run, in memory: agent 5 is spawned at tick 2 within 2R of agent 0
    (scene_a's robots: R = delta = 0.15). It joins at once, moved clear of every robot,
    and no agent waits out a tick for it (a spawn held back until its spot cleared made
    every broadcast agent, which counts each live token as a contact, time out each
    tick)."""
    from viscover.tools.launcher import RunOptions, run_distributed
    from viscover.tools.mcap_io import read_run

    scn = load_scenario("scene_a").scenario
    x0, y0 = scn.agents[0]
    mcap = tmp_path / "run.mcap"
    summary = run_distributed(RunOptions(scenario="scene_a", steps=8, transport="memory",
                                         comm=comm, spawn=[(2, x0 + 0.05, y0)],
                                         record=str(mcap), tick_timeout=5.0), timeout=60)
    assert summary["spawns_moved"] == 1 and summary["spawns_overlapping"] == 0
    assert all(a["tick_timeouts"] == 0 for a in summary["agents"].values()), summary["agents"]
    states = [r.json() for r in read_run(mcap).by_kind("state")]
    first = next(s for s in states if s["agent"] == 5)
    others = [s for s in states if s["tick"] == first["tick"] and s["agent"] != 5]
    assert len(others) == 5
    assert min(np.hypot(*np.subtract(first["position"], s["position"])) for s in others) >= 0.3
