"""The authenticating codec (protocol.auth) and the cores' plausibility checks, without a
network: tampered bytes, wrong keys, wrong key expressions, replays, and each forgery of
the issue "Hostile input, held" fed to a core as a message."""

import json
import os
import stat

import numpy as np
import pytest

from viscover.agentd.compute import run_job
from viscover.agentd.core import AgentConfig, AgentCore, Phase
from viscover.bus.events import (Compute, Computed, Exit, Finalize, Liveliness, Message, Put,
                                 QueryArrived, Timer)
from viscover.control.options import Comm
from viscover.control.problem import load_scenario
from viscover.protocol import messages as m
from viscover.protocol.auth import (AuthCodec, AuthError, KeyFileError, RunSecrets,
                                    load_keyring, strip)
from viscover.protocol.codec import PLAIN
from viscover.protocol.keys import RunKeys
from viscover.worldsim.core import WorldConfig, WorldCore, WorldPhase

RUN = "t"
KEYS = RunKeys(RUN)


@pytest.fixture(scope="module")
def pb():
    return load_scenario("scene_b")


@pytest.fixture(scope="module", params=["agent", "run"])
def secrets_(request):
    return RunSecrets(RUN, 5, scheme=request.param)


def _codecs(sec):
    return {who: AuthCodec(sec.keyring(who)) for who in ("w", 0, 1, 2, "o")}


def _pos(sender=1, tick=3):
    return m.Position(sender=sender, tick=tick, position=(1.0, 2.0), listen=[1.0] * 16)


# -- the codec ------------------------------------------------------------------------------
def test_a_sealed_message_opens_for_its_recipient_and_observers(secrets_):
    c = _codecs(secrets_)
    data = c[1].encode(_pos(), key=KEYS.pos(2, 1))
    assert c[2].decode(data, m.Position, key=KEYS.pos(2, 1)) == _pos()
    assert c["w"].open(data, key=KEYS.pos(2, 1)) == (strip(data), "1")
    assert c["o"].open(data, key=KEYS.pos(2, 1))[1] == "1"
    assert json.loads(data)["auth"].startswith(("p1:", "r1:"))   # still JSON
    assert strip(data) == m.encode(_pos())                         # the body, byte for byte


def test_the_tag_is_hmac_sha256_of_the_documented_context(secrets_):
    # computed here with hmac.digest, independently of the codec's cached keyed states,
    # for several messages under the same key (a stale state would show on the second)
    import base64
    import hmac

    c = _codecs(secrets_)
    ring = secrets_.keyring(1)
    key = KEYS.pos(2, 1)
    for tick in (3, 4, 5):
        data = c[1].encode(_pos(tick=tick), key=key)
        body = m.encode(_pos(tick=tick))
        scheme, to = (b"r", b"*") if ring.scheme == "run" else (b"p", b"2")
        secret = ring.run_key if ring.scheme == "run" else ring.pair_key("1", "2")
        context = b"viscover auth/1\0" + scheme + b"\0" + key.encode() + b"\0" + b"1\0" + \
            to + b"\0" + body
        tag = base64.urlsafe_b64encode(hmac.digest(secret, context, "sha256")).rstrip(b"=")
        assert json.loads(data)["auth"] == (scheme + b"1:" + tag).decode()


def test_forged_tags_leave_no_keyed_state_behind(secrets_):
    # the observer holds every pair key: a tag for the wrong pair, or for a recipient
    # outside the roster, is refused and caches nothing
    c = _codecs(secrets_)
    obs = c["o"]
    good = c[1].encode(_pos(), key=KEYS.pos(2, 1))
    obs.open(good, key=KEYS.pos(2, 1))
    kept = len(obs._macs)
    for to in [0, 3, 4, 99, 1000]:
        with pytest.raises(AuthError):
            obs.open(good, key=KEYS.pos(to, 1))
    assert len(obs._macs) == kept


@pytest.mark.parametrize("at", [0, 10, 40, 80, -30, -3])
def test_a_tampered_byte_is_refused(secrets_, at):
    c = _codecs(secrets_)
    data = bytearray(c[1].encode(_pos(), key=KEYS.pos(2, 1)))
    data[at] = (data[at] + 1) % 128 or 1
    with pytest.raises(m.DecodeError):
        c[2].decode(bytes(data), m.Position, key=KEYS.pos(2, 1))


def test_a_wrong_key_or_no_tag_is_refused_and_counted(secrets_):
    c = _codecs(secrets_)
    other = AuthCodec(RunSecrets(RUN, 5, scheme=secrets_.scheme).keyring(1))  # another run's keys
    data = other.encode(_pos(), key=KEYS.pos(2, 1))
    before = c[2].rejected
    for bad in (data, m.encode(_pos()), b"{}", b"x" * 100, b'{"auth":"p1:"}'):
        with pytest.raises(AuthError):
            c[2].decode(bad, m.Position, key=KEYS.pos(2, 1))
    assert c[2].rejected == before + 5


def test_a_tag_is_valid_on_its_own_key_expression_only(secrets_):
    c = _codecs(secrets_)
    data = c[1].encode(_pos(), key=KEYS.pos(2, 1))
    for key in (KEYS.pos(0, 1), RunKeys("u").pos(2, 1), KEYS.cmd(1), KEYS.world()):
        with pytest.raises(AuthError):
            c[2].open(data, key=key)
    st = c["w"].encode(m.State(agent=1, tick=2, position=(1, 1)), key=KEYS.state(1))
    with pytest.raises(AuthError):  # agent 1's state replayed to agent 2
        c[2].decode(st, m.State, key=KEYS.state(2))


def test_the_tag_must_name_who_the_body_says_wrote_it(secrets_):
    c = _codecs(secrets_)
    q = m.Discover(sender=2, tick=0, position=(1, 1), radius=3, listen=[1.0] * 16)
    data = c[1].encode(q, key=KEYS.discovery())      # agent 1 claims to be agent 2
    with pytest.raises(AuthError):
        c[0].decode(data, m.Discover, key=KEYS.discovery())
    with pytest.raises(AuthError):  # worldsim's kinds from an agent
        c[0].decode(c[1].encode(m.World(status="done"), key=KEYS.world()), m.World,
                    key=KEYS.world())


def test_per_agent_keys_an_agent_speaks_only_for_itself():
    sec = RunSecrets(RUN, 5, scheme="agent")
    c = _codecs(sec)
    a1 = c[1]
    # everything agent 1 can make that claims another author is refused
    forged = [(KEYS.pos(2, 0), a1.seal(m.encode(_pos(sender=0)), key=KEYS.pos(2, 1))),
              (KEYS.state(2), a1.encode(m.State(agent=2, tick=1, position=(1, 1)), key=KEYS.state(2))),
              (KEYS.world(), a1.encode(m.World(status="done"), key=KEYS.world()))]
    for key, data in forged:
        with pytest.raises(AuthError):
            c[2].open(data, key=key)
    # a discovery reply is for its querier only
    f = m.Found(sender=1, tick=0, position=(1, 1), listen=[1.0] * 16)
    data = a1.encode(f, key=KEYS.discovery(), to=0)
    assert c[0].decode(data, m.Found, key=KEYS.discovery()) == f
    with pytest.raises(AuthError):
        c[2].decode(data, m.Found, key=KEYS.discovery())


def test_a_shared_run_key_lets_any_holder_write_as_anyone():
    """What the run key does not stop (README, threat model): an insider forging."""
    c = _codecs(RunSecrets(RUN, 5, scheme="run"))
    data = c[1].seal(m.encode(m.World(status="done")), key=KEYS.world())
    # the tag names agent 1, which may not write on world: refused
    with pytest.raises(AuthError):
        c[2].decode(data, m.World, key=KEYS.world())
    # but agent 1 holds the key itself, so it can make the tag claim worldsim
    ring = c[1].ring
    ring_w = type(ring)(scheme="run", run=RUN, me="w", ids=5, run_key=ring.run_key)
    forged = AuthCodec(ring_w).encode(m.World(status="done"), key=KEYS.world())
    assert c[2].decode(forged, m.World, key=KEYS.world()).status == "done"


def test_ids_outside_the_roster_are_refused(secrets_):
    c = _codecs(secrets_)
    ring = c[1].ring
    assert not ring.known("5") and not ring.known("77") and ring.known("4")


def test_key_files_are_private_and_fit_one_process(tmp_path):
    sec = RunSecrets(RUN, 3)
    path = sec.write(1, tmp_path / "k1.json")
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    ring = load_keyring(path, run=RUN, me=1)
    assert ring.me == "1" and ring.ids == 3 and ring.master is None and ring.signing
    assert "redacted" in repr(ring) and ring.pair["w"].hex() not in repr(ring)
    assert "redacted" in repr(sec)
    with pytest.raises(KeyFileError, match="for run"):
        load_keyring(path, run="other", me=1)
    with pytest.raises(KeyFileError, match="is for '1'"):
        load_keyring(path, run=RUN, me=2)
    (tmp_path / "bad.json").write_text('{"format": "viscover-keys/1", "run": "t"}')
    with pytest.raises(KeyFileError) as exc:
        load_keyring(tmp_path / "bad.json")
    assert "malformed" in str(exc.value)
    (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(KeyFileError, match="nested too deeply"):  # not a RecursionError
        load_keyring(tmp_path / "deep.json")
    # worldsim's file holds the master; an agent's only its own pair keys
    w = json.loads(sec.write("w", tmp_path / "kw.json").read_text())
    a = json.loads(path.read_text())
    assert "master" in w and "master" not in a and "2" in a["pair"] and "1" not in a["pair"]
    assert set(a["public"]) == {"w", "0", "1", "2"}


def test_a_file_keyring_and_an_in_process_one_agree(tmp_path):
    sec = RunSecrets(RUN, 3)
    file_ring = load_keyring(sec.write(1, tmp_path / "k1.json"))
    a_file, a_mem = AuthCodec(file_ring), AuthCodec(sec.keyring(1))
    body = m.encode(_pos())
    assert a_file.seal(body, key=KEYS.pos(2, 1)) == a_mem.seal(body, key=KEYS.pos(2, 1))


# -- the cores: plausibility and replays ---------------------------------------------------
class Agent:
    """An agent core on the given codec; Compute jobs run inline."""

    def __init__(self, pb, i=0, *, codec=PLAIN, roster=None, **cfg):
        self.pb, self.id, self.codec = pb, i, codec
        self.core = AgentCore(pb, i, KEYS, config=AgentConfig(**cfg), codec=codec, roster=roster,
                              routerless=True)
        self.actions = list(self.core.start(0.0))

    def feed(self, event):
        out = self.core.handle(event, 0.0)
        done = []
        while out:
            a = out.pop(0)
            if isinstance(a, Compute):
                out += self.core.handle(Computed(a.request, run_job(self.pb, a.job)), 0.0)
            else:
                done.append(a)
        self.actions += done
        return done

    def msg(self, key, msg, codec=None):
        c = codec or self.codec
        return self.feed(Message(key, c.encode(msg, key=key)))


def _world_codec(sec):
    return AuthCodec(sec.keyring("w"))


@pytest.mark.parametrize("scheme", [None, "run", "agent"])
def test_a_state_far_ahead_or_a_next_one_mid_tick_stalls_nothing(pb, scheme):
    """Forgeries 1 and 2: a state far ahead used to make the agent abandon its tick (the
    barrier then waited forever); one for the next tick while a tick is open, too."""
    sec = RunSecrets(RUN, 4, scheme=scheme) if scheme else None
    codec = AuthCodec(sec.keyring(0)) if sec else PLAIN
    w = _world_codec(sec) if sec else PLAIN
    a = Agent(pb, 0, codec=codec, comm=Comm.BROADCAST)
    a.peers = {k: (AuthCodec(sec.keyring(k)) if sec else PLAIN) for k in range(4)}
    a.feed(Liveliness(KEYS.alive_world(), True))
    p0 = tuple(pb.scenario.agents[0])
    out = a.msg(KEYS.state(0), m.State(agent=0, tick=0, position=p0), codec=w)
    assert a.core.phase is Phase.EXCHANGE and a.core.open.t == 0
    # mid-tick: a state for the next tick is held, one far ahead dropped (a forger with
    # the shared key or none is not worldsim); only worldsim's own key may skip ticks
    a.msg(KEYS.state(0), m.State(agent=0, tick=1, position=p0), codec=w)
    a.msg(KEYS.state(0), m.State(agent=0, tick=1000, position=p0), codec=w)
    if scheme == "agent":  # proved to be worldsim's: the run went on without us
        assert a.core.open is not None and a.core.open.t == 1000
        return
    assert a.core.open.t == 0 and a.core.stashed.tick == 1
    for k in (1, 2, 3):
        out = a.msg(KEYS.pos(0, k), m.Position(sender=k, tick=0, position=tuple(pb.scenario.agents[k]),
                                               listen=[100.0] * 16), codec=a.peers[k])
    cmds = [x for x in out if isinstance(x, Put) and x.key == KEYS.cmd(0)]
    assert len(cmds) == 1 and a.core.open.t == 1   # tick 0 answered, then the held tick 1
    a.msg(KEYS.state(0), m.State(agent=0, tick=50, position=p0), codec=w)
    assert a.core.open.t == 1


def test_ids_outside_the_run_are_ignored_queries_included(pb):
    """Forgeries: positions from id 77, a discovery query claiming to be 77, a liveliness
    token of 77 (agents waited 30 s for it)."""
    a = Agent(pb, 0, comm=Comm.BROADCAST, roster=5)   # 4 of the scenario + 1 spawned
    before = a.core.counters.dropped
    a.feed(Liveliness(KEYS.alive_agent(77), True))
    a.feed(Liveliness(KEYS.alive_agent(4), True))     # the spawned one is of the run
    assert 77 not in a.core.alive and 4 in a.core.alive
    a.msg(KEYS.pos(0, 77), m.Position(sender=77, tick=0, position=(1.0, 1.0), listen=[1.0] * 16))
    q = m.Discover(sender=77, tick=0, position=(1.0, 1.0), radius=100, listen=[1.0] * 16)
    out = a.feed(QueryArrived("h", KEYS.tile_query(0, 0), m.encode(q)))
    assert out == [Finalize("h")] and 77 not in a.core.know.previous
    assert a.core.counters.dropped == before + 2
    out = a.msg(KEYS.state(0), m.State(agent=0, tick=0, position=tuple(pb.scenario.agents[0])))
    sent = sorted(int(x.key.split("/")[3]) for x in out if isinstance(x, Put) and "/pos/" in x.key)
    assert sent == [1, 2, 3, 4]


def test_only_worldsims_key_ends_a_run(pb):
    """Forgery 3: one 'world: done' ended the run at once."""
    sec = RunSecrets(RUN, 4)
    a = Agent(pb, 0, codec=AuthCodec(sec.keyring(0)))
    for who in (1, 2):  # agents 1 and 2 cannot end it, nor can an outsider
        a.msg(KEYS.world(), m.World(status="done"), codec=AuthCodec(sec.keyring(who)))
    a.feed(Message(KEYS.world(), m.encode(m.World(status="done"))))
    assert not a.core.done and a.core.codec.rejected == 3
    out = a.msg(KEYS.world(), m.World(status="done"), codec=_world_codec(sec))
    assert [x.code for x in out if isinstance(x, Exit)] == [0]
    stats = [m.decode(strip(x.payload), m.Stats) for x in out if isinstance(x, Put)]
    assert stats[-1].unauthenticated == 3 and stats[-1].dropped == 3


def test_an_old_density_is_not_taken_back(pb):
    """A replayed density update (validly tagged, of an earlier tick) is dropped."""
    a = Agent(pb, 0)
    new = {"kind": "gaussian_mixture", "base": 0.1,
           "components": [{"mean": [1, 1], "variance": [1, 1], "peak": 1.0}]}
    a.msg(KEYS.density(), m.DensityUpdate(tick=5, density=new))
    d5 = a.core.density
    a.msg(KEYS.density(), m.DensityUpdate(tick=2, density={"kind": "uniform"}))
    assert a.core.density is d5 and a.core.counters.dropped == 1


class World:
    def __init__(self, pb, codec=PLAIN, **cfg):
        self.core = WorldCore(pb, KEYS, config=WorldConfig(**cfg), codec=codec, routerless=True)
        self.codec = codec
        self.core.start(0.0)

    def feed(self, event):
        return self.core.handle(event, 0.0)


def test_commands_for_ticks_not_open_and_old_counters_are_dropped(pb):
    """Forgery 4: commands for the next ticks with centroid = position ('converged')."""
    sec = RunSecrets(RUN, 4)
    w = World(pb, codec=_world_codec(sec))
    for k in range(4):
        w.feed(Liveliness(KEYS.alive_agent(k), True))
    assert w.core.phase is WorldPhase.RUNNING and w.core.t == 0
    agents = pb.scenario.agents
    for k in range(4):
        p = tuple(agents[k])
        c = m.Command(sender=k, tick=1, velocity=(0.0, 0.0), centroid=p, position=p, mass=1,
                      rho=1, certified=True)
        ac = AuthCodec(sec.keyring(k))
        w.feed(Message(KEYS.cmd(k), ac.encode(c, key=KEYS.cmd(k))))       # validly tagged
        w.feed(Message(KEYS.cmd(k), m.encode(c.model_copy(update={"tick": 0}))))  # untagged
    assert not w.core.converged and w.core.t == 0 and w.core.dropped == 8
    assert w.core.codec.rejected == 4
    ac = AuthCodec(sec.keyring(1))
    new = m.Stats(sender=1, tick=20, sent_msgs=9, sent_bytes=9, recv_msgs=9, recv_bytes=9,
                  queries=0, query_replies=0, dropped=0)
    w.feed(Message(KEYS.stats(1), ac.encode(new, key=KEYS.stats(1))))
    w.feed(Message(KEYS.stats(1), ac.encode(new.model_copy(update={"tick": 10, "sent_msgs": 1}),
                                            key=KEYS.stats(1))))
    assert w.core.stats[1].sent_msgs == 9
    s = w.core.summary()
    assert s["authentication"] == "agent" and s["unauthenticated_messages"] == 4


def test_the_recorder_keeps_the_runs_channels_only(tmp_path):
    from viscover.tools.mcap_io import read_run
    from viscover.worldsim.recorder import Recorder

    sec = RunSecrets(RUN, 2)
    w, a1 = _world_codec(sec), AuthCodec(sec.keyring(1))
    rec = Recorder(tmp_path / "r.mcap", KEYS, codec=_world_codec(sec), roster=2)
    st = w.encode(m.State(agent=1, tick=0, position=(1, 1)), key=KEYS.state(1))
    rec.put(KEYS.state(1), st)
    rec.put(KEYS.state(1), st)                                   # a copy
    rec.put(KEYS.pos(0, 1), a1.encode(_pos(), key=KEYS.pos(0, 1)))
    rec.put(KEYS.pos(0, 1), m.encode(_pos()))                    # no tag
    rec.put(KEYS.state(7), st)                                   # not of the roster
    rec.put(f"{KEYS.prefix}/junk", b"x" * 10)                    # no channel of the run
    rec.put("elsewhere/state/1", st)
    rec.put(KEYS.pos(0, 1), b"y" * (200 * 1024))                 # oversized
    rec.close()
    assert rec.counts() == {"recorded": 2, "junk": 3, "oversized": 1, "unauthenticated": 1,
                            "duplicates": 1}
    log = read_run(tmp_path / "r.mcap")
    assert [r.topic for r in log.records] == [KEYS.state(1), KEYS.pos(0, 1)]
    assert log.records[0].data == strip(st)                       # bodies, no tags
    assert log.metadata["recorder"]["junk"] == "3"


def test_the_memory_transport_authenticates_through_the_same_codec(tmp_path):
    """The same cores over the in-memory bus seal and open with the same codec: tagged
    bytes on the bus, bodies in the MCAP, and the run equals an unauthenticated one."""
    from dataclasses import replace

    from conftest import SCENARIOS
    from viscover.tools.inmemory import MemoryRun
    from viscover.tools.launcher import RunOptions
    from viscover.tools.mcap_io import read_run

    opts = RunOptions(scenario=str(SCENARIOS / "scene_a_convex.json"), steps=8,
                      transport="memory", record=str(tmp_path / "m.mcap"))
    run = MemoryRun(opts, workers=1)
    raw = []
    run.bus.subscribe(run.keys.everything(), lambda key, data: raw.append((key, data)))
    s = run.run()
    plain = MemoryRun(replace(opts, insecure=True, record=None), workers=1).run()
    assert s["authentication"] == "agent" and plain["authentication"] == "off"
    assert np.array_equal(np.array(s["trajectory"]), np.array(plain["trajectory"]))
    assert raw and all(b',"auth":"' in data for _, data in raw)
    log = read_run(tmp_path / "m.mcap")
    assert all(b'"auth"' not in r.data for r in log.records)
    assert s["recorder"]["recorded"] == len(log.records)
    assert s["unauthenticated_messages"] == 0


def test_realtime_replays_of_older_states_positions_and_commands_are_dropped(pb):
    from viscover.control.options import Mode

    a = Agent(pb, 0, mode=Mode.REALTIME)
    p0 = tuple(pb.scenario.agents[0])
    a.msg(KEYS.state(0), m.State(agent=0, tick=5, position=p0))
    a.msg(KEYS.state(0), m.State(agent=0, tick=3, position=(p0[0] + 1, p0[1])))
    assert a.core.rt_state.tick == 5
    a.feed(Liveliness(KEYS.alive_agent(1), True))
    p1 = tuple(pb.scenario.agents[1])
    a.msg(KEYS.pos(0, 1), m.Position(sender=1, tick=9, position=p1, listen=[1.0] * 16))
    a.msg(KEYS.pos(0, 1), m.Position(sender=1, tick=2, position=(p1[0] + 1, p1[1]),
                                     listen=[1.0] * 16))
    assert tuple(a.core.rt_seen[1][0]) == p1 and a.core.counters.dropped == 2
    w = World(pb, mode=Mode.REALTIME)
    for k in range(4):
        w.feed(Liveliness(KEYS.alive_agent(k), True))
    c = m.Command(sender=1, tick=7, velocity=(0.1, 0.0), centroid=p1, position=p1, mass=1,
                  rho=1, certified=True)
    w.feed(Message(KEYS.cmd(1), m.encode(c)))
    w.feed(Message(KEYS.cmd(1), m.encode(c.model_copy(update={"tick": 4, "velocity": (0.0, 0.0)}))))
    assert w.core.cmds[1].tick == 7


def _state_ticks(out, i):
    return [m.decode(strip(a.payload), m.State).tick for a in out
            if isinstance(a, Put) and a.key == KEYS.state(i)]


def test_a_token_nobody_answers_for_stalls_the_barrier_one_grace_at_most(pb):
    """Liveliness tokens carry no tag: one forged for an absent agent of the roster (here
    the spawned id 4, its spawn point clear of every robot) is waited for at most
    ``join_grace``; then it is only challenged with states, and a token declared again
    is not waited for at all. The real agent gets in with its first tagged command for
    one of those states."""
    from viscover.control.options import Mode  # noqa: F401 - lockstep is the default

    sec = RunSecrets(RUN, 5)
    w = WorldCore(pb, KEYS, config=WorldConfig(join_grace=10.0), codec=_world_codec(sec),
                  routerless=True, spawns={4: (6.0, 5.0)})
    w.start(0.0)
    agents = pb.scenario.agents
    codecs = {k: AuthCodec(sec.keyring(k)) for k in range(5)}

    def feed(ev, at):
        return w.handle(ev, at)

    def cmd(k, t, at):
        pos = tuple(agents[k]) if k < 4 else (6.0, 5.0)
        c = m.Command(sender=k, tick=t, velocity=(0.0, 0.0), centroid=(0.0, 0.0), position=pos,
                      mass=1, rho=1, certified=True)
        return feed(Message(KEYS.cmd(k), codecs[k].encode(c, key=KEYS.cmd(k))), at)
    for k in range(4):
        feed(Liveliness(KEYS.alive_agent(k), True), 0.0)
    for k in range(4):
        cmd(k, 0, 0.1)
    assert w.t == 1 and not w.unproven                    # all four answered: members
    feed(Liveliness(KEYS.alive_agent(4), True), 0.2)      # forged: nobody behind it
    for k in range(4):
        cmd(k, 1, 0.3)
    assert w.t == 2 and 4 in w.barrier                    # waited for, as any joiner
    for k in range(4):
        cmd(k, 2, 0.4)
    assert w.t == 2 and w.deadline() == pytest.approx(10.2)
    out = feed(Timer(), 10.2)                             # one grace, then no longer
    assert w.t == 3 and 4 not in w.alive and 4 in w.candidates
    assert _state_ticks(out, 4) == [3]                    # challenged with every state
    feed(Liveliness(KEYS.alive_agent(4), False), 10.3)
    feed(Timer(), 12.0)
    feed(Liveliness(KEYS.alive_agent(4), True), 12.1)     # declared again: not waited for
    out = []
    for k in range(4):
        out += cmd(k, 3, 12.2)
    assert w.t == 4 and 4 not in w.barrier and _state_ticks(out, 4) == [4]
    epoch = w.joins
    cmd(4, 2, 12.3)                                       # older than its challenges: nothing
    assert 4 not in w.alive
    cmd(4, 4, 12.4)                                       # the real agent 4 answers
    assert 4 in w.alive and w.joins == epoch + 1 and np.allclose(w.pos[4], (6.0, 5.0))
    for k in range(4):
        cmd(k, 4, 12.5)
    assert w.t == 5 and 4 in w.barrier


@pytest.mark.parametrize("kind", ["frontier", "view"])
def test_the_second_exchange_is_sealed_sender_to_recipient(secrets_, kind):
    """exact's bisector pieces and lu's views: only their sender can write them, on the
    key that names it, and the largest view lu may send still opens."""
    c = _codecs(secrets_)
    key = getattr(KEYS, kind)(2, 1)
    if kind == "frontier":
        msg = m.Frontier(sender=1, tick=3, owner=(1.0, 2.0), segments=[((0.0, 0.0), (1.0, 1.0))])
        model = m.Frontier
    else:
        ring = [(float(i), float(i % 7)) for i in range(6000)]  # over MAX_PAYLOAD
        msg = m.View(sender=1, tick=3, owner=(1.0, 2.0), polygon=ring)
        model = m.View
    data = c[1].encode(msg, key=key)
    assert kind == "frontier" or len(data) > m.MAX_PAYLOAD
    assert c[2].decode(data, model, key=key) == msg
    with pytest.raises(AuthError):
        c[2].decode(data, model, key=getattr(KEYS, kind)(2, 0))   # moved to another sender
    with pytest.raises(AuthError):
        c[0].open(c[0].encode(msg.model_copy(update={"sender": 0}), key=key), key=key)
