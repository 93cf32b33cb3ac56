"""Map-free agents: the local delta-contraction from a scan equals the map's, and a
distributed sensed-mode run computes the same cells as the known map at every tick."""

import json
import math

import numpy as np
import pytest

from conftest import ROOT, scenario_dict
from viscover.geometry import compute_cell
from viscover.geometry.sensing import environment_of_region, local_environment, scan_exact, scan_lidar
from runtime_helpers import commands_by_tick, positions_by_tick, run
from viscover.cli import main
from viscover.control.problem import load_scenario
from viscover.worldsim.simulate import simulate

UNIFORM = ["scene_a_convex", "scene_a", "scene_b", "scene_c", "office", "forest"]


def _local(pb, p, sensor="exact", beams=360):
    q_env = environment_of_region(pb.env.region)
    if sensor == "exact":
        v, flags = scan_exact(q_env, p)
    else:
        v, flags = scan_lidar(q_env, p, beams)
    q = pb.scenario.arc_segments
    return local_environment(p, v, flags, delta=pb.env.delta,
                             offset=pb.env.delta / math.cos(math.pi / (4 * q)), arc_segments=q)


@pytest.mark.parametrize("name", UNIFORM)
def test_scan_cells_equal_map_cells(name):
    pb = load_scenario(ROOT / "scenarios" / f"{name}.json")
    pos = simulate(pb, steps=25).positions[-1]  # includes agents pressed onto arcs
    for i, p in enumerate(pos):
        others = np.delete(pos, i, 0)
        known = compute_cell(pb.env, p, others)
        sensed = compute_cell(_local(pb, p), p, others)
        assert sensed.area == pytest.approx(known.area, rel=2e-3)
        assert np.hypot(*(sensed.centroid - known.centroid)) < 2e-3
        # what the agent can reach in its local free space is >= delta from every wall
        # (F itself may come closer to walls it cannot see; it never sees those parts)
        import shapely
        from shapely.geometry import Polygon

        ring = shapely.get_coordinates(Polygon(sensed.ring).exterior.segmentize(0.05))
        assert pb.env.clearance(ring).min() >= pb.env.delta * (1 - 1e-9)


def test_lidar_error_shrinks_with_beams():
    pb = load_scenario(ROOT / "scenarios" / "scene_b.json")
    pos = np.asarray(pb.scenario.agents, float)
    err = {}
    for beams in (45, 180, 1440):
        worst = 0.0
        for i, p in enumerate(pos):
            others = np.delete(pos, i, 0)
            known = compute_cell(pb.env, p, others)
            lid = compute_cell(_local(pb, p, "lidar", beams), p, others)
            worst = max(worst, abs(lid.area - known.area) / known.area)
        err[beams] = worst
    print("lidar worst relative cell-area error by beam count:", err)
    assert err[1440] < err[180] < err[45]
    assert err[1440] < 0.02


def test_sensed_mode_rejects_a_non_uniform_density(capsys):
    assert main(["run", str(ROOT / "scenarios" / "scene_b_range.json"), "--map", "sensed"]) == 2
    assert "uniform" in capsys.readouterr().err


@pytest.mark.integration
@pytest.mark.parametrize("name", UNIFORM)
def test_distributed_sensed_cells_equal_known_map_every_tick(tmp_path, name):
    """Every shipped scene with a uniform density (scene_b_range's Gaussian is refused)."""
    pb = load_scenario(ROOT / "scenarios" / f"{name}.json")
    s, log = run(tmp_path, ROOT / "scenarios" / f"{name}.json", name=name,
                 steps=20 if name in ("scene_a", "office") else 6, map_mode="sensed")
    assert s["violations"] == 0 and s["unsafe_commands"] == 0
    pos = positions_by_tick(log)
    cmds = commands_by_tick(log)
    assert any(r.json().get("scan") for r in log.by_kind("state"))
    worst = 0.0
    for t, by in cmds.items():
        allp = np.array([pos[t][i] for i in sorted(pos[t])])
        for i, c in by.items():
            known = compute_cell(pb.env, allp[i], np.delete(allp, i, 0))
            worst = max(worst, float(np.hypot(*(np.array(c["centroid"]) - known.centroid))))
            assert c["certified"]
    print(f"{name}: worst sensed-vs-map centroid difference {worst:.2e}")
    assert worst < 2e-3


def test_range_limited_sensor_sees_nothing_beyond_its_range():
    pb = load_scenario(ROOT / "scenarios" / "scene_b.json")
    q_env = environment_of_region(pb.env.region)
    pos = np.asarray(pb.scenario.agents, float)
    r = 3.0
    q = pb.scenario.arc_segments
    offset = pb.env.delta / math.cos(math.pi / (4 * q))
    sensor = r + offset  # a sensor must reach delta beyond the cell to vouch for it
    for i, p in enumerate(pos):
        v, flags = scan_exact(q_env, p, max_range=sensor)
        assert np.hypot(*(v - p).T).max() <= sensor * (1 + 1e-9)
        vl, fl = scan_lidar(q_env, p, 360, max_range=sensor)
        assert np.hypot(*(vl - p).T).max() <= sensor * (1 + 1e-9)
        loc = local_environment(p, v, flags, delta=pb.env.delta, offset=offset,
                                arc_segments=q, sensor_range=sensor)
        # nothing the agent can reach is closer than delta to a wall, seen or not
        import shapely
        from shapely.geometry import Polygon

        cell = compute_cell(loc, p, np.delete(pos, i, 0))
        ring = shapely.get_coordinates(Polygon(cell.ring).exterior.segmentize(0.05))
        assert pb.env.clearance(ring).min() >= pb.env.delta * (1 - 1e-9)
        others = np.delete(pos, i, 0)
        known = compute_cell(pb.env, p, others, sensing_range=r)
        sensed = compute_cell(loc, p, others, sensing_range=r)
        # the range disc is polygonised in the scan (32 segments per quarter)
        assert sensed.area == pytest.approx(known.area, rel=2e-3)
