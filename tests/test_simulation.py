"""The paper's claims on every shipped scenario, in-process: Theorem 1 (no Q_delta
violation, checked with the true delta), convergence, H_vis decreasing on scene A."""

import json

import numpy as np
import pytest

from conftest import ROOT, scenario_dict
from viscover.geometry import compute_cell
from viscover.cli import main
from viscover.control.problem import load_scenario, parse_scenario
from viscover.worldsim.simulate import simulate

SCENES = ["scene_a_convex", "scene_a", "scene_b", "scene_b_range", "scene_c", "office", "forest"]


@pytest.fixture(scope="module")
def converged_runs():
    return {name: (load_scenario(ROOT / "scenarios" / f"{name}.json"),
                   simulate(load_scenario(ROOT / "scenarios" / f"{name}.json"), steps=1500))
            for name in SCENES}


@pytest.mark.parametrize("name", SCENES)
def test_theorem1_and_convergence(converged_runs, name):
    pb, res = converged_runs[name]
    assert res.violations == 0
    assert res.converged, f"{name}: max|c-p| = {res.errors[-1]}"
    # independent check of Theorem 1 on every recorded configuration (exact GEOS distance)
    allp = np.concatenate(res.positions)
    clearance = pb.env.clearance(allp)
    assert clearance.min() >= pb.scenario.delta - 1e-9
    # at the end each agent sits at its centroid
    final = res.positions[-1]
    for i, p in enumerate(final):
        cell = compute_cell(pb.env, p, np.delete(final, i, 0), density=pb.density,
                            sensing_range=pb.scenario.sensing_range)
        assert np.hypot(*(cell.centroid - p)) < pb.scenario.tolerance


@pytest.mark.parametrize("name", ["scene_a_convex", "scene_a"])
def test_h_vis_decreases_on_scene_a(converged_runs, name):
    _, res = converged_runs[name]
    H = np.asarray(res.H_vis)
    assert np.all(np.diff(H) <= 1e-9 * H[0]), np.diff(H).max()
    assert H[-1] < 0.2 * H[0]


def test_violations_are_counted_not_clamped(monkeypatch):
    """A configuration closer than delta to a wall is counted, and left where it is."""
    import viscover.worldsim.simulate as sim

    pb = load_scenario(ROOT / "scenarios" / "scene_b.json")
    real = sim.integrate

    def faulty(p, u, dt):  # a broken integrator shoves agent 0 into the wall at x = 0
        out = real(p, u, dt)
        out[0] = [0.05, 1.0]
        return out

    monkeypatch.setattr(sim, "integrate", faulty)
    res = sim.simulate(pb, steps=3)
    assert res.violations == 3 and {v[1] for v in res.violation_log} == {0}
    assert all(np.allclose(p[0], [0.05, 1.0]) for p in res.positions[1:])
    assert all(abs(v[2] - 0.05) < 1e-12 for v in res.violation_log)


def test_deterministic():
    pb = load_scenario(ROOT / "scenarios" / "scene_b_range.json")
    a = simulate(pb, steps=40)
    b = simulate(pb, steps=40)
    assert np.array_equal(np.asarray(a.positions), np.asarray(b.positions))


def test_simulate_cli_outputs(tmp_path, capsys):
    out = tmp_path / "run.json"
    png = tmp_path / "run.png"
    assert main(["simulate", str(ROOT / "scenarios" / "scene_a.json"), "--steps", "50",
                 "--out", str(out), "--plot", str(png), "--quiet"]) == 0
    data = json.loads(out.read_text())
    assert set(data) >= {"positions", "H_vis", "converged", "steps", "violations"}
    assert len(data["positions"]) == data["steps"] + 1 == len(data["H_vis"])
    assert data["positions"][0] == scenario_dict("scene_a")["agents"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # unwritable output: error, exit 2, nothing left behind
    assert main(["simulate", str(ROOT / "scenarios" / "scene_a.json"), "--steps", "2",
                 "--out", str(tmp_path / "nodir" / "x.json"), "--quiet"]) == 2
    assert not (tmp_path / "nodir").exists()


def test_cells_cli_json(tmp_path, capsys):
    from viscover.geometry import compute_cell

    pos = tmp_path / "pos.json"
    pos.write_text(json.dumps([[1, 1], [1.5, 8.5], [6, 4], [14, 1]]))
    assert main(["cells", str(ROOT / "scenarios" / "scene_b.json"), "--positions", str(pos),
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert len(rep["agents"]) == 4
    pb = load_scenario(ROOT / "scenarios" / "scene_b.json")
    P = np.array([a["position"] for a in rep["agents"]])
    for a in rep["agents"]:
        assert set(a) >= {"id", "area", "mass", "centroid", "neighbors", "rho"}
        assert a["area"] > 0 and a["rho"] > 0
        # independently of the cell's labels: j is a neighbour iff an edge of i's cell
        # boundary of positive length lies on the bisector of i and j (VLVC neighbours
        # need not be mutual)
        i = a["id"]
        ring = np.asarray(compute_cell(pb.env, P[i], np.delete(P, i, 0)).outline().exterior.coords)
        edges = np.stack([ring[:-1], ring[1:]], 1)
        expect = []
        for j in range(len(P)):
            if j == i:
                continue
            mid, d = (P[i] + P[j]) / 2, (P[j] - P[i]) / np.hypot(*(P[j] - P[i]))
            on = np.abs((edges - mid) @ d).max(axis=1) <= 1e-9
            if (np.hypot(*(edges[:, 1] - edges[:, 0]).T)[on] > 1e-9).any():
                expect.append(j)
        assert a["neighbors"] == expect, (i, a["neighbors"], expect)
    assert rep["H_vis"] > 0
    # bad positions file: one line, exit 2
    pos.write_text(json.dumps([[1, 1], [4, 4], [6, 4], [14, 1]]))
    assert main(["cells", str(ROOT / "scenarios" / "scene_b.json"), "--positions", str(pos)]) == 2
    assert "positions[1]" in capsys.readouterr().err


def test_simulate_on_two_workers_is_bit_identical_to_one():
    from viscover.tools.scenegen import swarm_scenario

    pb = parse_scenario(swarm_scenario(48, layout="strip", seed=2))
    a = simulate(pb, steps=4, workers=1)
    b = simulate(pb, steps=4, workers=2)
    assert len(a.positions) == len(b.positions) == 5
    assert all(np.array_equal(x, y) for x, y in zip(a.positions, b.positions))
    assert a.H_vis == b.H_vis and a.errors == b.errors
    # the workers send slim commands back; the last step's come in full, the same cells
    from viscover.control.law import Command

    assert all(isinstance(c, Command) for c in b.final_commands)
    assert all(np.array_equal(x.cell.ring, y.cell.ring) and np.array_equal(x.velocity, y.velocity)
               and x.cell.mass == y.cell.mass for x, y in zip(a.final_commands, b.final_commands))


def test_simulate_with_robots_on_two_workers_is_bit_identical_to_one():
    """The pipelined loop (step t + 1's cells on the workers while step t is booked)
    with the paths that reorder most: unicycles (headings, lookahead points), the
    barrier and localization noise (drawn per step)."""
    from viscover.control.robot import RobotModel
    from viscover.tools.scenegen import swarm_scenario

    pb = parse_scenario(swarm_scenario(40, layout="strip", seed=5))
    rb = RobotModel(dynamics="unicycle", vmax=0.3, wmax=2.0, safety="barrier",
                    position_noise=0.01, noise_seed=7)
    a = simulate(pb, steps=5, workers=1, robot=rb)
    b = simulate(pb, steps=5, workers=2, robot=rb)
    assert a.steps == b.steps == 5
    for xs, ys in ((a.positions, b.positions), (a.headings, b.headings),
                   (a.controlled, b.controlled), (a.centroids, b.centroids),
                   (a.masses, b.masses)):
        assert len(xs) == len(ys) == 6 and all(np.array_equal(x, y) for x, y in zip(xs, ys))
    assert a.H_vis == b.H_vis and a.errors == b.errors and a.barrier_acts == b.barrier_acts
    # and the pipeline books what the serial loop would: the step's H_vis from its cells
    from viscover.geometry.objective import coverage_cost, free_space_mass
    from viscover.control.robot import agent_problem

    plan = agent_problem(pb, rb.agent_margin)
    last = [c.cell for c in b.final_commands if c is not None]
    assert b.H_vis[-1] == coverage_cost(last, penalty=plan.penalty,
                                        total_mass=free_space_mass(plan.env, pb.density))


def _square(_context, x):
    return x * x


def test_pool_map_async_defers_inline_work_and_keeps_the_order():
    from viscover.control.pool import WorkerPool

    calls = []

    def counted(context, x):
        calls.append(x)
        return context + x

    with WorkerPool(10, workers=1) as pool:
        pending = pool.map_async(counted, [1, 2, 3])
        assert calls == []                      # inline work waits for get()
        assert pending.get() == [11, 12, 13] and calls == [1, 2, 3]
        assert pending.get() == [11, 12, 13] and calls == [1, 2, 3]   # computed once
    with WorkerPool(None, workers=2) as pool:
        items = list(range(50))
        assert pool.map_async(_square, items).get() == [x * x for x in items]
        assert pool.map(_square, items[:3]) == [0, 1, 4]   # few items: inline


def _fails_on_seven(_context, x):
    if x == 7:
        raise ValueError("seven")
    return x


def test_pool_maps_in_flight_together_each_get_their_own_items():
    """Workers claim items from a counter per map in shared memory: maps started
    before the earlier ones are collected keep their own results, in order, even past
    the number of counters (a reused counter's leftovers are computed at get())."""
    from viscover.control import pool as pool_mod
    from viscover.control.pool import WorkerPool

    with WorkerPool(None, workers=2) as pool:
        maps = [(k, pool.map_async(_square, list(range(k, k + 20)), shared=True))
                for k in range(pool_mod._SLOTS + 6)]
        for k, pending in reversed(maps):
            assert pending.get() == [x * x for x in range(k, k + 20)], k
        with pytest.raises(ValueError, match="seven"):
            pool.map_async(_fails_on_seven, list(range(12)), shared=True).get()
        assert pool.map_async(_square, list(range(8)), shared=True).get() == \
            [x * x for x in range(8)]  # still works
