"""From points to robots: limits, unicycles, robot-robot clearance, noise, a lossy network.

What each test compares against:
* the default: golden trajectories recorded before any of this existed (bit for bit);
* physics: an RK4 integration of the unicycle's ODE, the commanded ray, exact distances;
* Theorem 1: ``Environment.in_true_free_space`` (exact GEOS distances) on every scene;
* the barrier: the constraints it promises, checked directly on random configurations;
* noise and faults: the in-process simulation, the lossless run, and the true VLVC of
  every agent computed centrally from everybody's true positions.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from viscover.bus.faults import FaultInjector
from viscover.control.problem import load_scenario, parse_scenario
from viscover.control.robot import (NetFaults, RobotModel, agent_problem, noise_margin,
                                    parse_delay)
from viscover.control.options import OptionError
from viscover.geometry import compute_cell, radial_extent
from viscover.protocol import messages as m
from viscover.tools.inmemory import MemoryRun, run_in_memory
from viscover.tools.launcher import RunOptions
from viscover.worldsim.barrier import barrier_filter, walls_of
from viscover.worldsim.dynamics import (lookahead_points, min_separation, pair_distances,
                                        saturate, unicycle_step)
from viscover.worldsim.simulate import simulate
from viscover.benchmarks.bench_robots import CROWD


GOLDEN = json.loads((Path(__file__).parent / "data" / "point_robot_golden.json").read_text())
SCENES = ["scene_a_convex", "scene_a", "scene_b", "scene_b_range", "scene_c", "office", "forest"]


def opts(scene, **kw):
    return RunOptions(scenario=scene, transport="memory", **kw)


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level("ERROR")  # a lossy run logs every tick timeout


# -- the default is today's point robot, bit for bit ---------------------------------------
@pytest.mark.parametrize("scene", sorted(GOLDEN["simulate"]))
def test_default_simulation_is_the_trajectory_of_before(scene):
    res = simulate(load_scenario(scene), steps=GOLDEN["steps"])
    assert [p.tolist() for p in res.positions] == GOLDEN["simulate"][scene]
    res = simulate(load_scenario(scene), steps=GOLDEN["steps"], robot=RobotModel())
    assert [p.tolist() for p in res.positions] == GOLDEN["simulate"][scene]


@pytest.mark.parametrize("scene", sorted(GOLDEN["memory"]))
def test_default_distributed_run_is_the_trajectory_of_before(scene):
    s = run_in_memory(opts(scene, steps=GOLDEN["steps"]), workers=1)
    assert s["trajectory"] == GOLDEN["memory"][scene]["trajectory"]
    assert s["final_positions"] == GOLDEN["memory"][scene]["final_positions"]
    assert s["ticks"] == GOLDEN["memory"][scene]["ticks"]


# -- speed limits ------------------------------------------------------------------------------
def test_saturate_keeps_the_direction_and_caps_the_magnitude():
    rng = np.random.default_rng(0)
    u = rng.normal(size=(200, 2)) * 3
    s = saturate(u, 1.0)
    assert np.all(np.hypot(*s.T) <= 1.0 + 1e-15)
    assert np.allclose(u[:, 0] * s[:, 1] - u[:, 1] * s[:, 0], 0.0, atol=1e-15)  # same ray
    assert np.all(np.einsum("ij,ij->i", u, s) >= 0)
    assert saturate(u, None) is not None and np.array_equal(saturate(u, None), u)


def test_a_speed_limited_run_moves_at_most_vmax_dt_and_stays_in_q_delta():
    pb = load_scenario("scene_a")
    res = simulate(pb, robot=RobotModel(vmax=0.2), steps=150)
    steps = np.hypot(*np.diff(np.array(res.positions), axis=0).transpose(2, 0, 1))
    assert steps.max() <= 0.2 * pb.scenario.dt * (1 + 1e-12)
    assert res.violations == 0
    s = run_in_memory(opts("scene_a", steps=60, robot=RobotModel(vmax=0.2)), workers=1)
    sim = simulate(pb, robot=RobotModel(vmax=0.2), steps=60)
    assert np.abs(np.array(s["trajectory"]) - np.array(sim.positions)).max() <= 1e-9


# -- unicycles ---------------------------------------------------------------------------------
def _rk4(p, th, u, dt, l, vmax, wmax, n=4000):
    def f(x):
        c, s = math.cos(x[2]), math.sin(x[2])
        v, w = c * u[0] + s * u[1], (-s * u[0] + c * u[1]) / l
        k = 1.0
        if vmax and v:
            k = min(k, vmax / abs(v))
        if wmax and w:
            k = min(k, wmax / abs(w))
        return np.array([k * v * c, k * v * s, k * w])
    x, h = np.array([p[0], p[1], th]), dt / n
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("vmax,wmax", [(None, None), (0.5, None), (None, 3.0), (0.4, 2.0)])
def test_the_unicycle_step_is_the_ode_and_its_lookahead_point_stays_on_the_ray(vmax, wmax):
    rng = np.random.default_rng(7)
    l, dt = 0.05, 0.1
    for _ in range(4):
        p, th, u = rng.normal(size=2), rng.uniform(-math.pi, math.pi), rng.normal(size=2)
        P, T = unicycle_step(p[None], np.array([th]), u[None], dt, lookahead=l, vmax=vmax, wmax=wmax)
        x = _rk4(p, th, u, dt, l, vmax, wmax)
        assert np.abs(P[0] - x[:2]).max() < 1e-5
        assert abs(math.remainder(T[0] - x[2], 2 * math.pi)) < 1e-4
        dz = lookahead_points(P, T, l)[0] - lookahead_points(p[None], [th], l)[0]
        assert abs(dz[0] * u[1] - dz[1] * u[0]) < 1e-12 and dz @ u >= 0  # on the ray
        assert np.hypot(*dz) <= np.hypot(*u) * dt * (1 + 1e-12)
        if vmax is None and wmax is None:
            assert np.allclose(dz, u * dt, atol=1e-14)  # the diffeomorphism is exact


@pytest.mark.parametrize("scene", SCENES)
def test_unicycle_axle_centres_never_leave_q_delta(scene):
    """Theorem 1 for a disc robot of radius delta centred on its axle: its agent keeps
    the lookahead point in Q_(delta + l), so the axle centre keeps clearance >= delta."""
    pb = load_scenario(scene)
    rb = RobotModel(dynamics="unicycle", vmax=0.5, wmax=4.0)
    res = simulate(pb, robot=rb, steps=120)
    pos = np.concatenate(res.positions)
    assert res.violations == 0
    assert pb.env.in_true_free_space(pos).all()
    z = np.concatenate(res.controlled)
    assert agent_problem(pb, rb.agent_margin).env.in_true_free_space(z).all()


def test_a_distributed_unicycle_run_equals_the_simulation():
    rb = RobotModel(dynamics="unicycle", vmax=0.3, wmax=3.0)
    s = run_in_memory(opts("scene_a", steps=50, robot=rb), workers=1)
    sim = simulate(load_scenario("scene_a"), robot=rb, steps=50)
    assert np.abs(np.array(s["trajectory"]) - np.array(sim.positions)).max() <= 1e-9
    assert np.abs(np.array(s["final_headings"]) - sim.headings[-1]).max() <= 1e-9
    assert s["violations"] == 0 and s["unsafe_commands"] == 0


# -- robot-robot clearance and the barrier -----------------------------------------------------------
def _crowd():
    """Six robots drawn to a narrow peak: their centroids end closer than 2R = 0.3."""
    return parse_scenario(CROWD)


def test_min_separation_and_pairs_are_brute_force():
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 5, size=(60, 2))
    d = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert min_separation(p) == pytest.approx(d.min(), abs=1e-12)
    pairs, dist = pair_distances(p, 0.7)
    want = {(i, j) for i in range(60) for j in range(i + 1, 60) if d[i, j] < 0.7}
    assert {tuple(x) for x in pairs} == want


def test_random_configurations_the_barrier_keeps_its_promises():
    """Every corrected step: each pair's half-constraint, inside Q_delta along the whole
    segment, and untouched where the nominal command was safe."""
    pb = load_scenario("scene_a")
    walls = walls_of(pb.env)
    rng = np.random.default_rng(11)
    dt, sep, gain = 0.1, 0.3, 0.5
    acted = 0
    for _ in range(30):
        pts = []
        while len(pts) < 8:
            q = rng.uniform([0.3, 0.3], [5.7, 3.7])
            if pb.env.in_true_free_space(q[None])[0] and pb.env.distance_to_free(q[None])[0] == 0 \
                    and all(np.hypot(*(q - r)) >= sep for r in pts) and \
                    pb.env.clearance(q[None])[0] >= walls.clearance:
                pts.append(q)
        p = np.array(pts)
        cmds = [compute_cell(pb.env, p[i], np.delete(p, i, 0), density=pb.density)
                for i in range(len(p))]
        u = np.array([(c.centroid - p[i]) * 3.0 for i, c in enumerate(cmds)])
        for i, c in enumerate(cmds):   # the law's clipping: inside the cell
            ext = radial_extent(c, u[i], 1e-12)
            n = np.hypot(*u[i]) * dt
            if n > ext:
                u[i] *= ext / n
        out, rep = barrier_filter(p, u, dt, separation=sep, gain=gain, walls=walls)
        acted += len(rep.acted)
        for i in range(len(p)):
            if i not in rep.acted:
                assert np.array_equal(out[i], u[i])
            for j in range(len(p)):
                if i != j:
                    dp = p[i] - p[j]
                    h = dp @ dp - sep * sep
                    assert 2 * dt * dp @ out[i] >= -gain * h / 2 - 1e-9
            seg = p[i] + np.linspace(0, 1, 11)[:, None] * (dt * out[i])
            assert pb.env.in_true_free_space(seg).all()
            assert (pb.env.distance_to_free(seg) <= 1e-9).all()
        new = p + dt * out
        assert min_separation(new) >= sep - 1e-9
    assert acted > 0


def test_without_the_barrier_robots_touch_with_it_they_do_not():
    pb = _crowd()
    free = simulate(pb, steps=150)
    assert free.contacts > 0 and min(free.min_separation) < 0.3
    safe = simulate(pb, steps=150, robot=RobotModel(safety="barrier"))
    assert safe.contacts == 0 and min(safe.min_separation) >= 0.3 - 1e-9
    assert safe.barrier_acts > 0 and safe.violations == 0


def test_the_barrier_runs_in_worldsim_the_same_as_in_the_simulation(tmp_path):
    path = tmp_path / "crowd.json"
    path.write_text(json.dumps(CROWD))
    rb = RobotModel(safety="barrier", vmax=0.8)
    seen = []
    s = MemoryRun(opts(str(path), steps=80, robot=rb), workers=1, on_tick=seen.append).run()
    sim = simulate(load_scenario(path), steps=80, robot=rb)
    assert np.abs(np.array(s["trajectory"]) - np.array(sim.positions)).max() <= 1e-9
    assert s["contacts"] == 0 and s["barrier_acts"] == sim.barrier_acts > 0
    assert min(t.min_separation for t in seen) == pytest.approx(min(sim.min_separation[:81]))
    assert sum(t.barrier for t in seen) == s["barrier_acts"]


def test_unicycle_barrier_keeps_axle_centres_2r_apart():
    pb = _crowd()
    rb = RobotModel(dynamics="unicycle", safety="barrier", vmax=0.8, wmax=4.0)
    res = simulate(pb, steps=200, robot=rb)
    assert res.contacts == 0 and res.violations == 0 and res.barrier_acts > 0


# -- noisy positions ---------------------------------------------------------------------------------
def test_noise_is_seeded_and_the_distributed_run_equals_the_simulation():
    rb = RobotModel(position_noise=0.02, noise_seed=5)
    a = simulate(load_scenario("scene_a"), steps=40, robot=rb)
    b = simulate(load_scenario("scene_a"), steps=40, robot=rb)
    c = simulate(load_scenario("scene_a"), steps=40, robot=rb.replace(noise_seed=6))
    assert [p.tolist() for p in a.positions] == [p.tolist() for p in b.positions]
    assert [p.tolist() for p in a.positions] != [p.tolist() for p in c.positions]
    s = run_in_memory(opts("scene_a", steps=40, robot=rb), workers=1)
    assert np.abs(np.array(s["trajectory"]) - np.array(a.positions)).max() <= 1e-9


def test_noise_pushes_robots_out_and_the_margin_bound_keeps_them_in():
    """sigma = 0.05 is a third of delta: robots sliding along walls leave Q_delta; with
    delta' = delta + noise_margin(...) none does."""
    pb = load_scenario("scene_c")
    sigma, steps = 0.05, 300
    bare = simulate(pb, steps=steps, robot=RobotModel(position_noise=sigma, noise_seed=1))
    assert bare.violations > 0
    margin = noise_margin(sigma, agents=len(pb.scenario.agents), ticks=steps + 1, risk=1e-2)
    kept = simulate(pb, steps=steps, robot=RobotModel(position_noise=sigma, noise_seed=1,
                                                       delta_margin=margin))
    assert kept.violations == 0


# -- a lossy, late network ------------------------------------------------------------------------------
def test_the_fault_injector_is_deterministic_per_key_and_leaves_other_traffic_alone():
    a = FaultInjector(loss=0.3, delay=0.2, seed=9)
    b = FaultInjector(loss=0.3, delay=0.2, seed=9)
    keys = [f"viscover/r/pos/{i}/{j}" for i in range(3) for j in range(3)] * 40
    da = [a.decide(k) for k in keys]
    b.decide("viscover/r/pos/9/9")      # other traffic does not shift anybody's draws
    assert da == [b.decide(k) for k in keys]
    lost = sum(x is None for x in da)
    assert 0.2 < lost / len(da) < 0.4
    assert all(x is None or 0.0 <= x <= 0.2 for x in da)
    assert a.decide("viscover/r/state/0") == 0.0 and a.decide("viscover/r/cmd/0") == 0.0


def test_parse_delay():
    assert parse_delay("150ms", dt=0.1) == 0.15
    assert parse_delay("2t", dt=0.1) == 0.2
    with pytest.raises(OptionError):
        parse_delay("3", dt=0.1)


def test_lossy_lockstep_with_discovery_keeps_the_lossless_trajectory():
    """A lost position makes the receiver wait one control period, then ask who is
    there: its cell is certified again and nothing it commands changes."""
    base = run_in_memory(opts("scene_b", steps=60), workers=1)
    s = run_in_memory(opts("scene_b", steps=60, faults=NetFaults(loss=0.2, delay=0.05, seed=1)),
                      workers=1)
    assert s["trajectory"] == base["trajectory"]
    assert s["faults"]["lost"] > 0 and s["uncertified_commands"] == 0
    per = [a for a in s["agents"].values() if a]
    assert sum(a["tick_timeouts"] for a in per) > 0
    # the wait is a control period, not 30 s: virtual time stays near ticks x (delay + dt)
    assert s["virtual_time_s"] < 61 * (0.05 + 0.1) + 1


def _collector():
    """{tick: {agent: State}}, {tick: {agent: Command}} and the tap that fills them."""
    states, cmds = {}, {}

    def tap(key, payload, _):
        kind = key.split("/")[2]
        if kind == "state":
            st = m.decode(payload, m.State)
            states.setdefault(st.tick, {})[st.agent] = st
        elif kind == "cmd":
            c = m.decode(payload, m.Command)
            cmds.setdefault(c.tick, {})[c.sender] = c
    return states, cmds, tap


def _true_cells_contain_every_uncertified_step(pb, states, cmds, dt):
    checked = 0
    for t, by in cmds.items():
        truth = {i: np.asarray(st.position, float) for i, st in states[t].items()}
        ids = sorted(truth)
        P = np.array([truth[i] for i in ids])
        for i, c in by.items():
            if c.certified:
                continue
            u = np.asarray(c.velocity)
            step = dt * np.hypot(*u)
            if step == 0:
                continue
            k = ids.index(i)
            cell = compute_cell(pb.env, P[k], np.delete(P, k, 0), density=pb.density,
                                sensing_range=pb.scenario.sensing_range)
            assert radial_extent(cell, u, 1e-12) >= step * (1 - 1e-9), (t, i)
            checked += 1
    return checked


@pytest.mark.parametrize("comm,on_loss", [("neighbors", "justified"), ("broadcast", "query")])
def test_an_uncertified_cell_never_moves_beyond_the_true_cell(comm, on_loss):
    """The agent's promise: a command from a cell it could not certify moves only inside
    its *true* VLVC (computed here from everybody's true positions)."""
    pb = load_scenario("scene_a")
    states, cmds, tap = _collector()
    s = MemoryRun(opts("scene_a", steps=80, comm=comm, on_loss=on_loss,
                       faults=NetFaults(loss=0.3, seed=2)), workers=1, tap=tap).run()
    assert s["uncertified_commands"] > 0
    _true_cells_contain_every_uncertified_step(pb, states, cmds, pb.scenario.dt)
    per = [a for a in s["agents"].values() if a]
    if comm == "broadcast":  # knowing nobody's whereabouts for sure: hold still
        assert sum(a["held"] for a in per) == s["uncertified_commands"]
        assert all(np.hypot(*c.velocity) == 0 for by in cmds.values() for c in by.values()
                   if not c.certified)


# -- over zenoh ------------------------------------------------------------------------------------------
@pytest.mark.integration
def test_over_zenoh_a_lossy_unicycle_run_equals_the_lossless_memory_run(tmp_path):
    """The shell's fault injector draws what the memory bus draws; with discovery after
    each loss, lockstep over zenoh keeps the lossless trajectory."""
    from viscover.tools.launcher import RunOptions, run_distributed

    rb = RobotModel(dynamics="unicycle", vmax=0.3, wmax=3.0)
    mem = run_in_memory(opts("scene_a", steps=25, robot=rb), workers=1)
    z = run_distributed(RunOptions(scenario="scene_a", steps=25, robot=rb,
                                   faults=NetFaults(loss=0.2, seed=4)), timeout=300)
    assert z["worldsim_exit"] == 0
    assert z["trajectory"] == mem["trajectory"]
    assert z["final_headings"] == mem["final_headings"]
    assert z["uncertified_commands"] == 0
    assert sum(a["tick_timeouts"] for a in z["agents"].values() if a) > 0


@pytest.mark.integration
def test_over_zenoh_realtime_with_loss_and_delay_stays_in_q_delta(tmp_path):
    from viscover.tools.launcher import RunOptions, run_distributed

    z = run_distributed(RunOptions(scenario="scene_a", steps=150, mode="realtime",
                                   time_scale=2.0, robot=RobotModel(vmax=0.5),
                                   faults=NetFaults(loss=0.3, delay=0.05, seed=4)), timeout=300)
    assert z["worldsim_exit"] == 0
    assert z["violations"] == 0 and z["unsafe_commands"] == 0
    assert z["ticks"] > 0


def test_under_loss_every_certified_cell_is_the_central_one():
    """A lost position once left a contact 'known' (its discovery query had reached us)
    while the cell was computed without it, under a valid-looking certificate. Every
    certified command of a lossy office run is now the central one."""
    from viscover.worldsim.simulate import step_all

    pb = load_scenario("office")
    states, cmds, tap = _collector()
    MemoryRun(opts("office", steps=20, faults=NetFaults(loss=0.05, seed=1)), workers=1,
              tap=tap).run()
    checked = 0
    for t, by in cmds.items():
        P = np.array([states[t][i].position for i in sorted(states[t])])
        central = step_all(pb, P)
        for i, c in by.items():
            if c.certified:
                assert np.abs(np.asarray(c.velocity) - central[i].velocity).max() <= 1e-9, (t, i)
                checked += 1
    assert checked > 120


def test_the_robots_report_renders_the_recorded_measurements():
    from viscover.tools.robots_report import render

    res = json.loads((Path(__file__).parents[1] / "docs" / "robots.json").read_text())
    md = render(res)
    for title in ("Speed limit and unicycles", "Robot-robot contacts", "Position noise",
                  "A lossy network"):
        assert f"### {title}" in md
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    assert md.split("\n", 2)[2].strip().replace("\n### ", "\n#### ")[:400] in readme
