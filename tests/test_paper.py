"""Baselines, the paper report (reduced settings), and Fig. 3's concave corner."""

import json
import math
import re

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from conftest import ROOT
from viscover.control.problem import load_scenario
from viscover.geometry.gradient import all_cells, approx_gradient, exact_gradient, objective
from viscover.tools.mcap_io import read_run
from viscover.tools.paper import PaperSettings, corner_problem, run_paper, symmetric_equilibrium
from viscover.tools.sweep import SweepSettings, run_start
from viscover.worldsim.simulate import simulate


@pytest.mark.parametrize("controller", ["vlvc", "lloyd", "projected"])
def test_each_controller_runs_on_a_small_scene(controller):
    pb = load_scenario(ROOT / "scenarios" / "scene_a_convex.json")
    res = simulate(pb, steps=40, controller=controller)
    assert res.steps == 40 or res.converged
    # in a convex room every controller behaves: no collision, H_vis goes down
    assert res.collisions == 0 and res.violations == 0
    assert res.H_vis[-1] < res.H_vis[0]


def test_lloyd_collides_on_a_nonconvex_scene_and_vlvc_never_does():
    pb = load_scenario(ROOT / "scenarios" / "scene_b.json")
    lloyd = simulate(pb, steps=150, controller="lloyd")
    vlvc = simulate(pb, steps=150, controller="vlvc")
    assert lloyd.collisions > 0 and lloyd.violations > 0
    assert vlvc.collisions == 0 and vlvc.violations == 0
    # a Lloyd agent really goes inside an obstacle (outside Q), not just near a wall
    allp = np.concatenate(lloyd.positions)
    assert (pb.env.clearance(allp) < 0).any()


# --------------------------------------------------------------------------- Fig. 3

AXIS = np.array([1.0, 1.0]) / math.sqrt(2)     # towards the concave corner (1, 1)
ACROSS = np.array([1.0, -1.0]) / math.sqrt(2)


@pytest.fixture(scope="module")
def corner():
    pb = corner_problem()
    return pb, symmetric_equilibrium(pb)


def _H(pb, p):
    return objective(pb.env, np.asarray(p, float).reshape(1, 2), density=pb.density,
                     penalty=pb.penalty)


def test_corner_scene_has_one_concave_corner_and_an_arc(corner):
    pb, _ = corner
    import shapely

    q = pb.env.region
    assert len(q.interiors) == 0
    xy = np.asarray(q.exterior.coords)[:-1]
    prev, nxt = np.roll(xy, 1, 0), np.roll(xy, -1, 0)
    e1, e2 = xy - prev, nxt - xy
    turn = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) * (1 if q.exterior.is_ccw else -1)
    assert (turn < 0).sum() == 1 and np.allclose(xy[turn < 0], [[1.0, 1.0]])
    # Q_delta rounds that corner: its points near (1, 1) keep a distance delta from it
    near = [p for p in np.asarray(pb.env.free.exterior.coords)
            if math.dist(p, (1, 1)) < 2 * pb.env.delta]
    assert len(near) > 4
    assert all(math.dist(p, (1, 1)) >= pb.env.delta - 1e-12 for p in near)
    assert shapely.Point(1, 1).distance(pb.env.free) >= pb.env.delta - 1e-12


def test_symmetric_point_approx_vanishes_exact_points_to_the_corner(corner):
    pb, p = corner
    pos = p.reshape(1, 2)
    cells = all_cells(pb.env, pos, density=pb.density)
    a = approx_gradient(cells)[0]
    g = exact_gradient(pb.env, pos, density=pb.density, penalty=pb.penalty, cells=cells)[0]
    assert p[0] == p[1] and 0 < math.dist(p, (1, 1)) - pb.env.delta < 0.05   # near the arc
    # eq. (10) vanishes there (p is its VLVC's centroid) ...
    assert np.hypot(*a) < 1e-9 * cells[0].mass
    # ... the exact gradient does not: along the axis, pointing to the corner (so exact
    # descent goes back along the axis, away from it), with no component across it
    assert g @ AXIS > 100
    assert abs(g @ ACROSS) < 1e-9 * np.hypot(*g)
    # the gradient is that of H_vis: central differences along the axis and across it
    h = 1e-5
    fd_axis = (_H(pb, p + h * AXIS) - _H(pb, p - h * AXIS)) / (2 * h)
    fd_across = (_H(pb, p + h * ACROSS) - _H(pb, p - h * ACROSS)) / (2 * h)
    assert fd_axis == pytest.approx(g @ AXIS, rel=1e-4)
    assert abs(fd_across) < 1e-6 * abs(fd_axis)
    # H_vis falls across the axis on both sides: p is unstable for the exact gradient too
    assert _H(pb, p + 0.01 * ACROSS) < _H(pb, p) > _H(pb, p - 0.01 * ACROSS)


def test_approximate_law_is_unstable_across_the_axis(corner):
    pb, p = corner
    for side in (+1, -1):
        q = (p + side * 1e-3 * ACROSS).reshape(1, 2)
        c = all_cells(pb.env, q, density=pb.density)[0].centroid
        # the centroid lies farther off the axis than the agent: it is pushed away
        assert (c - p) @ ACROSS * side > 1e-3


def test_trajectories_from_both_sides(corner):
    pb, p = corner
    st = SweepSettings(steps=1000, angles=False)
    vl = [run_start(pb, [s], "vlvc", st) for s in ([0.5, 0.49], [0.49, 0.5])]
    ex = [run_start(pb, [s], "exact", st) for s in ([0.5, 0.49], [0.49, 0.5])]
    a, b = (np.array(r["final_positions"][0]) for r in vl)
    assert all(r["converged"] and r["violations"] == 0 for r in vl + ex)
    # two stable minima of eq. (10), mirror images, one in each arm (Fig. 3c)
    assert np.allclose(a, b[::-1], atol=1e-9)
    assert a[0] > 1.5 and a[1] < 1.0
    # exact from either side converges on the axis near the symmetric point (Fig. 3b),
    # to a configuration with a much lower H_vis than vlvc's minima
    for r in ex:
        q = np.array(r["final_positions"][0])
        assert abs((q - p) @ ACROSS) < 0.01 and math.dist(q, p) < 0.1
        assert r["H_vis_final"] < 0.5 * vl[0]["H_vis_final"]


# --------------------------------------------------------------------------- the report

def _table(text, heading, key=1):
    block = text.split(heading)[1]
    lines = [ln for ln in block.splitlines() if ln.startswith("|")]
    start = block.splitlines().index(lines[0])
    rows = []
    for ln in block.splitlines()[start:]:
        if not ln.startswith("|"):
            break
        rows.append(ln)
    return {r.split("|")[key].strip(): r for r in rows[2:]}, rows


def test_quick_report_without_the_runtime(tmp_path):
    st = PaperSettings.quick(distributed=False, scenes=("scene_a",), starts=2,
                             convergence_starts=4)
    robots = json.loads((ROOT / "docs" / "robots.json").read_text())
    text = run_paper(tmp_path, settings=st, robots=robots).read_text()
    # every number also in report.json; the robots' recorded tables as a section
    doc = json.loads((tmp_path / "report.json").read_text())
    assert set(doc["table1"]) == {"scene_a"}
    assert {k: len(v) for k, v in doc["robots"].items() if isinstance(v, list)} == \
        {k: len(v) for k, v in robots.items() if isinstance(v, list)}  # (NaN -> null)
    assert "## From points to robots" in text and "### Robot-robot contacts" in text
    crowd = [r for r in robots["contacts"] if r.get("safety") == "none"]
    assert crowd and all(f"| {r['scene']} |" in text for r in crowd)
    for heading in ["## Table I, measured", "### Table I per scene", "### Assumption 1",
                    "### Fig. 3", "### Convergence of 1,000 random starts",
                    "### H_vis progression of scenes A and C", "## Claims",
                    "## What agrees with the paper"]:
        assert heading in text
    rows, _ = _table(text, "## Table I, measured")
    assert set(rows) == {"vlvc", "lu", "exact", "lloyd", "projected"}
    # exact's own gap is 0; vlvc never violates Q_delta
    assert rows["exact"].split("|")[2].strip().startswith("0 [0, 0]")
    assert rows["vlvc"].split("|")[9].strip() == "0 (0)"
    # over the runtime: only exact and lu have a second exchange; sealing adds bytes; the
    # sweep's run of the same start followed the runtime's trajectory
    tr, _ = _table(text, "### Traffic over the runtime, measured", key=2)
    for ctl in ("vlvc", "exact", "lu"):
        cols = [c.strip() for c in tr[ctl].split("|")]
        extra_msgs, extra_bytes = (float(x) for x in cols[3].split(","))
        sent_msgs, sent_bytes = (float(x) for x in cols[4].split(","))
        assert (extra_msgs > 0) == (ctl != "vlvc") and (extra_bytes > 0) == (ctl != "vlvc")
        assert sent_msgs > extra_msgs and sent_bytes > float(cols[5])   # auth > plain
        assert float(cols[9]) <= 1e-9
    assert re.search(r"\*\*\d+ of 4 starts did not converge", text)
    for png in ("fig3-profiles.png", "fig3-trajectories.png", "hvis-scene_a.png"):
        assert (tmp_path / png).stat().st_size > 10_000


@pytest.mark.integration  # runs vlvc and lloyd over zenoh
def test_report_has_every_section_with_numbers(tmp_path):
    st = PaperSettings.quick(starts=2, convergence_starts=2)
    report = run_paper(tmp_path, scenes=["scene_b"], controllers=["vlvc", "lloyd"], steps=60,
                       settings=st)
    text = report.read_text()
    for heading in ["## Claims", "### Theorem 1", "### Convergence", "### H_vis progression",
                    "### Range-limited pruning", "## Table I, measured", "## Figures"]:
        assert heading in text
    assert re.search(r"at commit `([0-9a-f]+(\+changes)?|unknown)`", text)
    # lloyd's violations (and collisions, counted by worldsim over zenoh); vlvc has none
    lloyd = [r for r in text.split("### Theorem 1")[1].split("### Convergence")[0].splitlines()
             if r.startswith("| scene_b | lloyd")][0]
    vlvc = [r for r in text.split("### Theorem 1")[1].split("### Convergence")[0].splitlines()
            if r.startswith("| scene_b | vlvc")][0]
    assert int(lloyd.split("|")[5]) + int(lloyd.split("|")[6]) > 0
    assert int(vlvc.split("|")[5]) == 0 and int(vlvc.split("|")[6]) == 0
    # the least robot-robot distance, against the recorded states (an independent pass)
    log = read_run(tmp_path / "scene_b-vlvc.mcap")
    by_tick = {}
    for r in log.by_kind("state"):
        d = json.loads(r.data)
        by_tick.setdefault(d["tick"], []).append(d["position"])
    least = min(float(np.min(pdist(np.array(ps)))) for ps in by_tick.values() if len(ps) > 1)
    assert float(vlvc.split("|")[7]) == pytest.approx(least, rel=1e-3)
    # contacts: pair-ticks closer than 2R, R = delta for point robots (a radius of None)
    delta = json.loads((ROOT / "scenarios" / "scene_b.json").read_text())["delta"]
    contacts, radius = vlvc.split("|")[8].split(" (R = ")
    assert float(radius.rstrip(") ")) == pytest.approx(delta)
    close = sum(int((pdist(np.array(ps)) < 2 * delta).sum())
                for ps in by_tick.values() if len(ps) > 1)
    assert int(contacts) == close
    table, _ = _table(text, "## Table I, measured")
    assert set(table) == {"vlvc", "lu", "exact", "lloyd", "projected"}
    for ctl in ("vlvc", "lloyd"):
        assert (tmp_path / f"scene_b-{ctl}.png").stat().st_size > 10_000
        assert (tmp_path / f"scene_b-{ctl}.mcap").exists()


def test_paper_refuses_a_robots_file_that_is_not_one(tmp_path, capsys):
    from viscover.cli import main

    bad = tmp_path / "summary.json"
    bad.write_text(json.dumps({"contacts": 0, "min_separation": 0.3}))  # a run's SUMMARY.json
    out = tmp_path / "paper"
    assert main(["paper", "--robots", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--robots" in err[0]
    assert not out.exists()
