"""Real distributed runs: agents and worldsim as OS processes over a zenoh router on
loopback. Compared with the in-process simulation and with central cell computations."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, scenario_dict
from viscover.geometry import compute_cell
from runtime_helpers import (commands_by_tick, load_per_tick,
                             load_per_tick_window, position_traffic, positions_by_tick, run)
from viscover.tools.launcher import Launch, RunOptions
from viscover.tools.mcap_io import read_run
from viscover.control.problem import load_scenario, parse_scenario
from viscover.tools.scenegen import swarm_scenario
from viscover.worldsim.simulate import simulate


pytestmark = pytest.mark.integration  # starts routers and processes


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory):
    out = {}
    for name in ("scene_b", "scene_b_range"):
        tmp = tmp_path_factory.mktemp(name)
        out[name] = run(tmp, ROOT / "scenarios" / f"{name}.json", name=name)
    return out


@pytest.mark.parametrize("name", ["scene_b", "scene_b_range"])
def test_lockstep_equals_in_process(lockstep_runs, name):
    summary, log = lockstep_runs[name]
    ref = simulate(load_scenario(ROOT / "scenarios" / f"{name}.json"))
    pos = positions_by_tick(log)
    n = len(ref.positions[0])
    assert summary["ticks"] == ref.steps
    assert summary["converged"] == ref.converged is True
    assert summary["violations"] == 0 and summary["unsafe_commands"] == 0
    for t, expect in enumerate(ref.positions):
        got = np.array([pos[t][i] for i in range(n)])
        assert np.abs(got - expect).max() <= 1e-9, t
    assert np.abs(np.array(summary["final_positions"]) - ref.positions[-1]).max() <= 1e-9


@pytest.mark.parametrize("name", ["scene_b", "scene_b_range"])
def test_local_cells_equal_central_cells_every_tick(lockstep_runs, name):
    summary, log = lockstep_runs[name]
    pb = load_scenario(ROOT / "scenarios" / f"{name}.json")
    pos = positions_by_tick(log)
    cmds = commands_by_tick(log)
    checked = 0
    for t, by_agent in cmds.items():
        allp = np.array([pos[t][i] for i in sorted(pos[t])])
        for i, c in by_agent.items():
            central = compute_cell(pb.env, allp[i], np.delete(allp, i, 0), density=pb.density,
                                   sensing_range=pb.scenario.sensing_range)
            assert c["certified"], (t, i)
            assert np.abs(np.array(c["centroid"]) - central.centroid).max() <= 1e-9, (t, i)
            assert c["mass"] == pytest.approx(central.mass, rel=1e-9, abs=1e-12)
            checked += 1
    assert checked == (summary["ticks"] + 1) * len(pb.scenario.agents)


def test_range_limited_never_talks_beyond_2r(lockstep_runs):
    summary, log = lockstep_runs["scene_b_range"]
    r = scenario_dict("scene_b_range")["sensing_range"]
    pos = positions_by_tick(log)
    traffic = position_traffic(log)
    assert traffic, "no position messages at all"
    for t, s, to in traffic:
        assert math.dist(pos[t][s], pos[t][to]) <= 2 * r + 1e-9, (t, s, to)


def test_mcap_is_readable_without_the_project(lockstep_runs):
    """With the plain mcap reader: who sent positions to whom, per tick."""
    from mcap.reader import make_reader

    summary, log = lockstep_runs["scene_b"]
    counts = {}
    with open(log.path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        schemas = set()
        for schema, channel, message in reader.iter_messages():
            schemas.add((schema.name if schema else None, channel.message_encoding))
            parts = channel.topic.split("/")
            if parts[2] == "pos":
                tick = json.loads(message.data)["tick"]
                key = (tick, int(parts[4]), int(parts[3]))
                counts[key] = counts.get(key, 0) + 1
                assert message.publish_time <= message.log_time + 10**9
    assert "scenario" in meta and json.loads(meta["scenario"]["json"])["name"] == "scene_b"
    assert ("viscover.Position", "json") in schemas
    assert set(counts.values()) == {1}
    with open(log.path, "rb") as f:
        summ = make_reader(f).get_summary()
    # the bus traffic and the views derived from it (the Foxglove scene)
    assert summ is not None and summ.statistics.message_count == len(log.records) + len(log.views)
    # chunks are zstd-compressed
    assert {c.compression for c in summ.chunk_indexes} == {"zstd"}


def test_same_run_twice_is_identical(tmp_path):
    d = scenario_dict("scene_b_range")
    a, _ = run(tmp_path, d, name="a", steps=25)
    b, _ = run(tmp_path, d, name="b", steps=25)
    assert a["final_positions"] == b["final_positions"]


def test_load_near_degree_and_flat_in_n_while_broadcast_grows(tmp_path):
    """Strips of fixed height whose length grows with N (same agent density), over zenoh.

    Each agent hears its VLVC neighbours and not much more (the issue's target: at most
    1.35x the mean degree), at both sizes; the broadcast baseline grows as N - 1. (The
    short 8-agent strip has fewer neighbours per agent than the 32-agent one, so the
    raw load is compared relative to the degree; `viscover bench swarm` shows the load
    flat from 64 to 1,024 agents.)"""
    rows = {}
    for n in (8, 32):
        d = swarm_scenario(n, layout="strip", seed=1)
        s, log = run(tmp_path, d, name=f"n{n}", steps=60)
        msgs, deg = load_per_tick_window(log, n, 30)
        s, blog = run(tmp_path, d, name=f"n{n}b", steps=5, comm="broadcast")
        rows[n] = (msgs, deg, load_per_tick(blog, n)[0])
        print(f"N={n:>2}: {msgs:.2f} position messages per agent per tick, VLVC degree "
              f"{deg:.2f} ({msgs / deg:.2f}x); broadcast {rows[n][2]:.2f}")
    for n, (msgs, deg, bcast) in rows.items():
        assert deg <= msgs <= 1.35 * deg  # everyone hears its neighbours, and not much more
        assert bcast == pytest.approx(n - 1), bcast
    ratio = (rows[32][0] / rows[32][1]) / (rows[8][0] / rows[8][1])
    assert abs(ratio - 1) < 0.15, ratio


def test_killed_agent_does_not_stall_and_others_recover(tmp_path):
    d = scenario_dict("scene_b")
    path = tmp_path / "s.json"
    path.write_text(json.dumps(d))
    mcap = tmp_path / "k.mcap"
    opts = RunOptions(scenario=str(path), record=str(mcap), steps=400)
    launch = Launch(opts, len(d["agents"]))
    killed = []
    with launch:
        import zenoh

        from viscover.protocol import messages as m

        def cb(sample):
            msg = launch.tick_summary(sample.payload.to_bytes())
            if msg.tick == 20 and not killed:
                os.kill(launch.agents[1].pid, signal.SIGKILL)
                killed.append(msg.tick)

        sub = launch.observer().declare_subscriber(launch.keys.tick(), cb)
        code = launch.wait_world(timeout=300)
        sub.undeclare()
    summary = launch.summary()
    launch.cleanup()
    assert code == 0 and killed == [20]
    assert summary["converged"] and summary["live_agents"] == [0, 2, 3]
    assert summary["violations"] == 0
    log = read_run(mcap)  # finished and valid
    assert not log.truncated
    pb = parse_scenario(d)
    pos = positions_by_tick(log)
    last = summary["ticks"]
    survivors = [0, 2, 3]
    allp = np.array([pos[last][i] for i in survivors])
    final = [compute_cell(pb.env, allp[k], np.delete(allp, k, 0)) for k in range(3)]
    at_kill = np.array([pos[20][i] for i in sorted(pos[20])])
    before = [compute_cell(pb.env, at_kill[i], np.delete(at_kill, i, 0)) for i in survivors]
    # the survivors took over the dead agent's area: they cover more than before
    assert sum(c.area for c in final) > sum(c.area for c in before) + 1.0
    # and their local cells (recorded) match the central ones without the dead agent
    cmds = commands_by_tick(log)[last]
    for k, i in enumerate(survivors):
        assert np.abs(np.array(cmds[i]["centroid"]) - final[k].centroid).max() <= 1e-9
    # against a run that started without that agent (in-process): the same coverage
    from viscover.geometry.objective import coverage_cost, free_space_mass
    from viscover.worldsim.simulate import simulate

    d3 = dict(d, agents=[a for i, a in enumerate(d["agents"]) if i != 1])
    pb3 = parse_scenario(d3)
    fresh = simulate(pb3, steps=400)
    h_killed = coverage_cost(final, penalty=pb.penalty, total_mass=free_space_mass(pb.env, pb.density))
    assert fresh.converged
    assert h_killed == pytest.approx(fresh.H_vis[-1], rel=0.01)
    print(f"agent 1 killed at tick 20: the others converged again after {last - 20} ticks; "
          f"H_vis {h_killed:.2f} vs {fresh.H_vis[-1]:.2f} for a run started without it "
          f"({fresh.steps} ticks)")


def _children_of_run(run_id):
    out = subprocess.run(["pgrep", "-f", run_id], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupting_viscover_run_leaves_nothing_behind(tmp_path, sig):
    mcap = tmp_path / "i.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "viscover", "run",
                             str(ROOT / "scenarios" / "forest.json"), "--record", str(mcap),
                             "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    # wait until ticks are recorded
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if mcap.exists() and mcap.stat().st_size > 20_000:
            break
        time.sleep(0.2)
    assert mcap.exists()
    # the launcher's own children (not other runs on this machine) carry its run id
    ps = subprocess.run(["pgrep", "-a", "-P", str(proc.pid)], capture_output=True, text=True).stdout
    run_ids = {line.split("--run ")[1].split()[0] for line in ps.splitlines() if "--run " in line}
    assert run_ids, ps
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode in (130, 0), err
    assert "Traceback" not in err
    for rid in run_ids:
        assert _children_of_run(rid) == []
    log = read_run(mcap)
    assert not log.truncated and log.by_kind("state")


def test_realtime_mode_converges(tmp_path):
    d = scenario_dict("scene_a_convex")
    d["tolerance"] = 5e-3
    s, log = run(tmp_path, d, name="rt", mode="realtime", steps=3000, time_scale=8.0,
                 hz=20.0, timeout=240)
    assert s["converged"], s["max_error"]
    assert s["violations"] == 0 and s["unsafe_commands"] == 0
    # nobody waited: agents' command ticks are their own loop counters, not in step
    ticks = {}
    for c in log.by_kind("cmd"):
        d2 = c.json()
        ticks.setdefault(d2["sender"], []).append(d2["tick"])
    assert len(ticks) == 5
