"""A changing world over zenoh: agents joining and leaving, a density that moves."""

import json
import math

import numpy as np
import pytest

from conftest import ROOT
from viscover.geometry import compute_cell, Density
from runtime_helpers import commands_by_tick, positions_by_tick
from viscover.tools.launcher import RunOptions, run_distributed
from viscover.tools.mcap_io import read_run
from viscover.control.problem import parse_scenario
from viscover.tools.scenegen import swarm_scenario


pytestmark = pytest.mark.integration  # starts routers and processes


def _run(tmp_path, d, **kw):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(d))
    mcap = tmp_path / "r.mcap"
    s = run_distributed(RunOptions(scenario=str(path), record=str(mcap), **kw), timeout=400)
    assert s.get("worldsim_exit") == 0, s
    return s, read_run(mcap)


def test_spawn_and_retire_keep_local_cells_exact_and_reconverge(tmp_path):
    d = swarm_scenario(12, layout="strip", seed=2)
    length = d["boundary"][1][0]
    newcomer = (length / 2 + 0.3, 2.1)
    s, log = _run(tmp_path, d, steps=700, spawn=[(20, *newcomer)], retire=[(35, 0)])
    assert s["converged"] and s["violations"] == 0
    assert s["live_agents"] == sorted(set(range(13)) - {0})
    pb = parse_scenario(d)
    pos = positions_by_tick(log)
    cmds = commands_by_tick(log)
    joined = min(t for t in pos if 12 in pos[t])
    assert joined >= 20  # the new process needs a second or two to start
    checked = 0
    for t in sorted(cmds):
        if t < joined:
            continue
        # the live agents of the tick: those that answered it (a retiring agent's last
        # state may go out while it is already stopping)
        ids = sorted(i for i in cmds[t] if i in pos[t])
        allp = np.array([pos[t][i] for i in ids])
        for i, c in cmds[t].items():
            if i not in ids:
                continue
            k = ids.index(i)
            central = compute_cell(pb.env, allp[k], np.delete(allp, k, 0))
            assert c["certified"], (t, i)
            assert np.abs(np.array(c["centroid"]) - central.centroid).max() <= 1e-9, (t, i)
            checked += 1
    assert checked > 1000
    # the newcomer was found by a spatially scoped query, not by a broadcast
    discs = [r.json() for r in log.by_kind("disc") if r.json()["sender"] == 12]
    first = min(discs, key=lambda x: x["tick"])
    from viscover.agentd.tiles import TileGrid, tile_size_for

    grid = TileGrid(pb.env.region.bounds, tile_size_for(pb))
    assert first["tick"] == joined and first["found"]
    assert len(first["tiles"]) < grid.nx * grid.ny
    sent_to = {int(r.topic.split("/")[3]) for r in log.by_kind("pos")
               if r.topic.endswith("/12")}
    assert 0 < len(sent_to) < 11
    # the retired agent stopped cleanly (exit 0) and never talked again
    assert s["agent_exits"]["0"] == 0
    assert not [r for r in log.by_kind("pos") if r.topic.endswith("/0") and r.json()["tick"] > 36]


def test_swarm_tracks_a_moving_density_peak(tmp_path):
    d = json.loads((ROOT / "scenarios" / "scene_b.json").read_text())
    path = [(3.0, 3.0), (7.0, 1.0), (12.0, 3.0), (12.0, 8.0)]
    changes = [{"tick": 60 * k, "density": {"kind": "gaussian_mixture", "base": 0.02,
                                             "components": [{"mean": list(c), "variance": [4, 4],
                                                             "peak": 1.0}]}}
               for k, c in enumerate(path)]
    sched = tmp_path / "sched.json"
    sched.write_text(json.dumps({"changes": changes}))
    s, log = _run(tmp_path, d, steps=240, density_schedule=str(sched))
    assert s["violations"] == 0
    pos = positions_by_tick(log)
    cmds = commands_by_tick(log)
    dist = []
    for k, c in enumerate(path):
        t = 60 * k + 55  # end of each segment: the swarm had time to follow
        w = np.array([cmds[t][i]["mass"] for i in sorted(cmds[t])])
        p = np.array([pos[t][i] for i in sorted(cmds[t])])
        centre = (w[:, None] * p).sum(0) / w.sum()
        dist.append(math.dist(centre, c))
    print("distance from the mass-weighted centroid of the agents to the peak:",
          [round(x, 2) for x in dist])
    assert max(dist) < 3.5
    # and the agents really use the new density: recorded masses match a central computation
    pb = parse_scenario(d)
    t = 125
    spec = changes[2]["density"]["components"][0]
    dens = Density.gaussian_mixture(0.02, [(spec["mean"], spec["variance"], spec["peak"])])
    allp = np.array([pos[t][i] for i in sorted(pos[t])])
    for i, c in cmds[t].items():
        central = compute_cell(pb.env, allp[i], np.delete(allp, i, 0), density=dens)
        assert c["mass"] == pytest.approx(central.mass, rel=1e-9)


def test_an_agent_spawned_as_the_run_ends_is_stopped_not_left_waiting(tmp_path):
    """Spawned two ticks before the last one, the agent's process starts after
    worldsim's "done" and its last token (a process takes a second to start): it never
    hears of worldsim, so its world timeout never starts. The launcher stops it once
    worldsim has exited (status 0 from SIGTERM, or the signal if it came before the
    agent's handler) and says so in the summary; it used to be left to the launcher's
    own 10 s wait and the SIGTERM of the clean-up, unreported."""
    d = json.loads((ROOT / "scenarios" / "scene_a.json").read_text())
    s, _ = _run(tmp_path, d, steps=40, spawn=[(38, 1.0, 1.0)])
    assert s["agents_stopped_after_run"] == ["5"], s.get("agents_stopped_after_run")
    assert s["agent_exits"]["5"] in (0, -15), s["agent_exits"]
    assert all(s["agent_exits"][str(i)] == 0 for i in range(5)), s["agent_exits"]
