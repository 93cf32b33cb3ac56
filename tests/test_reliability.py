"""Faults injected into real runs, bad input on the bus, fuzzed decoders and files."""

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from viscover.bus import client_config
from conftest import ROOT, scenario_dict
from viscover.protocol import messages as m
from runtime_helpers import commands_by_tick, positions_by_tick
from viscover.cli import main
from viscover.tools.launcher import Launch, RunOptions
from viscover.tools.mcap_io import read_run

# -- decoders -------------------------------------------------------------------------

_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) |
                     st.text(max_size=20),
                     lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=10), c,
                                                                          max_size=6),
                     max_leaves=30)
_VALID = [m.encode(x) for x in (
    m.State(agent=1, tick=3, position=(1.0, 2.0)),
    m.Position(sender=2, tick=3, position=(1.0, 2.0), listen=[1.0] * 8),
    m.Command(sender=1, tick=3, velocity=(0.1, 0.0), centroid=(1, 2), position=(1, 2), mass=1,
              rho=1, certified=True),
    m.Discover(sender=1, tick=2, position=(1, 1), radius=3, listen=[2.0] * 8),
    m.Found(sender=1, tick=2, position=(1, 1), listen=[2.0] * 8),
    m.World(status="done"), m.TickSummary(tick=1, max_error=0.1, live=3, violations=0),
)]


@settings(max_examples=300, deadline=None)
@given(st.one_of(_json.map(lambda v: json.dumps(v).encode()), st.binary(max_size=200)),
       st.sampled_from(list(m.MODELS.values()) + [None]))
def test_decoders_never_raise_anything_but_decode_error(payload, model):
    try:
        out = m.decode(payload, model)
    except m.DecodeError:
        return
    assert model is None or isinstance(out, model)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_VALID), st.integers(0, 400), st.binary(min_size=1, max_size=3))
def test_mutated_valid_messages(valid, at, junk):
    data = valid[:at] + junk + valid[at + len(junk):]
    try:
        msg = m.decode(data)
    except m.DecodeError:
        return
    # anything accepted is fully valid: finite numbers, known kind, right version
    dumped = json.loads(m.encode(msg))
    assert dumped["v"] == 1 and dumped["kind"] in m.MODELS


def test_oversized_and_non_finite_refused():
    big = json.dumps({"kind": "pos", "sender": 1, "tick": 1, "position": [0, 0],
                      "listen": [1.0] * 8, "pad": "x" * 70000}).encode()
    with pytest.raises(m.DecodeError, match="exceeds"):
        m.decode(big)
    for bad in (b'{"kind":"pos","sender":1,"tick":1,"position":[NaN,0],"listen":[1]}',
                b'{"kind":"pos","sender":1,"tick":1,"position":[1e999,0],"listen":[1]}',
                b'{"kind":"pos","v":2,"sender":1,"tick":1,"position":[0,0],"listen":[1]}'):
        with pytest.raises(m.DecodeError):
            m.decode(bad)


# -- bad files --------------------------------------------------------------------------

@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzzed_scenarios_give_one_line_errors(tmp_path_factory, data):
    base = scenario_dict("scene_b")
    key = data.draw(st.sampled_from(sorted(base) + ["extra"]))
    value = data.draw(_json)
    doc = dict(base)
    doc[key] = value
    path = tmp_path_factory.mktemp("fz") / "s.json"
    path.write_text(json.dumps(doc))
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["validate", str(path)])
    assert code in (0, 2)
    if code == 2:
        lines = err.getvalue().strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("viscover: error:")


@pytest.fixture(scope="module")
def small_mcap(tmp_path_factory):
    from runtime_helpers import run

    tmp = tmp_path_factory.mktemp("rel")
    run(tmp, ROOT / "scenarios" / "scene_a.json", name="small", steps=15)
    return tmp / "small.mcap"


def test_corrupt_mcaps_never_traceback(small_mcap, tmp_path):
    raw = bytearray(small_mcap.read_bytes())
    rng = np.random.default_rng(0)
    for k in range(12):
        bad = bytearray(raw)
        for pos in rng.integers(0, len(bad), size=int(rng.integers(1, 40))):
            bad[pos] = int(rng.integers(0, 256))
        if k % 3 == 0:
            bad = bad[: int(rng.integers(8, len(bad)))]
        path = tmp_path / f"c{k}.mcap"
        path.write_bytes(bytes(bad))
        proc = subprocess.run([sys.executable, "-m", "viscover", "replay", str(path)], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode in (0, 2), proc.stderr
        assert "Traceback" not in proc.stderr


# -- faults in real runs ----------------------------------------------------------------

def _launch(tmp_path, name="scene_b", steps=400, **kw):
    d = scenario_dict(name)
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(d))
    mcap = tmp_path / f"{name}.mcap"
    opts = RunOptions(scenario=str(path), record=str(mcap), steps=steps, **kw)
    return Launch(opts, len(d["agents"])), mcap, d


def _on_tick(launch, fn):
    def cb(sample):
        try:
            msg = launch.tick_summary(sample.payload.to_bytes())
        except m.DecodeError:
            return
        fn(msg)
    return launch.observer().declare_subscriber(launch.keys.tick(), cb)


@pytest.mark.integration
def test_rogue_client_is_dropped_and_counted(tmp_path):
    launch, mcap, d = _launch(tmp_path, steps=300)
    stop = threading.Event()
    sent = {"n": 0}

    started = threading.Event()

    def rogue():
        started.wait(timeout=120)  # attack a run in progress
        with zenoh.open(client_config([launch.endpoint])) as s:
            k = launch.keys
            garbage = [b"{not json", b'{"kind":"pos"}', b"\x00" * 10,
                       b'{"kind":"pos","sender":1,"tick":5,"position":[NaN,1],"listen":[1]}',
                       json.dumps({"kind": "pos", "sender": 3, "tick": 5, "position": [1, 1],
                                   "listen": [1.0]}).encode(),  # spoofed: key says sender 1
                       json.dumps({"kind": "pos", "sender": 1, "tick": 5,
                                   "position": [500.0, -3.0], "listen": [1.0]}).encode(),
                       b"x" * 100_000]
            pubs = [s.declare_publisher(k.pos(0, 1)), s.declare_publisher(k.cmd(2)),
                    s.declare_publisher(k.state(3)), s.declare_publisher(k.pos(2, 1))]
            until = time.monotonic() + 10.0  # the publishers find their subscribers
            while not all(p.matching_status.matching for p in pubs) and time.monotonic() < until:
                time.sleep(0.01)
            deadline = time.monotonic() + 3.0
            while not stop.is_set() and time.monotonic() < deadline:
                for p in pubs:
                    for g in garbage:
                        p.put(g)
                        sent["n"] += 1
                time.sleep(0.005)

    with launch:
        t = threading.Thread(target=rogue, daemon=True)
        t.start()
        sub = _on_tick(launch, lambda msg: msg.tick >= 5 and started.set())
        code = launch.wait_world(timeout=300)
        sub.undeclare()
        stop.set()
        t.join(timeout=10)
    summary = launch.summary()
    launch.cleanup()
    assert code == 0 and sent["n"] > 500
    assert summary["converged"] and summary["violations"] == 0 and summary["unsafe_commands"] == 0
    assert summary["dropped_messages"] > 0
    dropped = sum(a["dropped"] for a in summary["agents"].values() if a)
    assert dropped > 0


@pytest.mark.integration
def test_worldsim_kill9_agents_exit_and_log_is_recovered(tmp_path):
    launch, mcap, d = _launch(tmp_path, name="forest", steps=2000)
    launch.opts.agent_args = {i: ["--world-timeout", "2"] for i in range(len(d["agents"]))}
    killed = []
    with launch:
        sub = _on_tick(launch, lambda msg: (msg.tick == 15 and not killed and (
            os.kill(launch.world.pid, signal.SIGKILL), killed.append(time.monotonic()))))
        launch.world.wait(timeout=300)
        sub.undeclare()
        t0 = time.monotonic()
        codes = {i: p.wait(timeout=30) for i, p in launch.agents.items()}
        waited = time.monotonic() - t0
    launch.cleanup()
    assert killed
    assert set(codes.values()) == {3}  # documented: exit status 3 once worldsim is gone
    assert waited < 15
    log = read_run(mcap)
    assert log.truncated and log.by_kind("state")
    ticks = sorted(positions_by_tick(log))
    assert ticks[-1] >= 5


@pytest.mark.integration
def test_restarted_agent_rejoins_and_is_certified(tmp_path):
    launch, mcap, d = _launch(tmp_path, steps=400)
    events = []

    def fn(msg):
        if msg.tick == 15 and "kill" not in events:
            events.append("kill")
            os.kill(launch.agents[2].pid, signal.SIGKILL)
        if msg.tick == 25 and "restart" not in events and msg.live == 3:
            events.append("restart")
            launch.start_agent(2)

    with launch:
        sub = _on_tick(launch, fn)
        code = launch.wait_world(timeout=300)
        sub.undeclare()
    summary = launch.summary()
    launch.cleanup()
    assert code == 0 and events == ["kill", "restart"]
    assert summary["converged"] and summary["live_agents"] == [0, 1, 2, 3]
    log = read_run(mcap)
    cmds = commands_by_tick(log)
    pos = positions_by_tick(log)
    back = [t for t in sorted(cmds) if t > 25 and 2 in cmds[t]]
    assert back, "agent 2 never answered again"
    from viscover.control.problem import parse_scenario
    from viscover.geometry import compute_cell

    pb = parse_scenario(d)
    for t in back[:5] + back[-3:]:
        ids = sorted(cmds[t])
        allp = np.array([pos[t][i] for i in ids])
        for k, i in enumerate(ids):
            c = cmds[t][i]
            central = compute_cell(pb.env, allp[k], np.delete(allp, k, 0))
            assert c["certified"]
            assert np.abs(np.array(c["centroid"]) - central.centroid).max() <= 1e-9


@pytest.mark.integration
def test_slow_agent_slows_lockstep_but_never_desynchronises(tmp_path):
    from viscover.worldsim.simulate import simulate
    from viscover.control.problem import parse_scenario

    launch, mcap, d = _launch(tmp_path, steps=12)
    launch.opts.agent_args = {1: ["--delay-ms", "200"]}
    with launch:
        code = launch.wait_world(timeout=300)
    summary = launch.summary()
    launch.cleanup()
    assert code == 0
    assert summary["wall_time_s"] >= 13 * 0.2  # every tick waited for the slow agent
    ref = simulate(parse_scenario(d), steps=12)
    assert np.abs(np.array(summary["trajectory"]) - np.array(ref.positions)).max() <= 1e-9


@pytest.mark.integration
def test_slow_agent_in_realtime_mode_does_not_hold_the_others(tmp_path):
    d = scenario_dict("scene_a_convex")
    launch, mcap, _ = _launch(tmp_path, name="scene_a_convex", steps=150, mode="realtime",
                              hz=20.0, time_scale=4.0)
    launch.opts.agent_args = {1: ["--delay-ms", "200"]}
    with launch:
        code = launch.wait_world(timeout=300)
    launch.cleanup()
    assert code == 0
    counts = {}
    for r in read_run(mcap).by_kind("cmd"):
        s = r.json()["sender"]
        counts[s] = counts.get(s, 0) + 1
    others = [counts[i] for i in counts if i != 1]
    print("realtime commands per agent (agent 1 is 200 ms slow):", counts)
    # the slow agent manages < 5 commands per second, the others run at ~20 Hz
    assert min(others) > 2.5 * counts[1]
