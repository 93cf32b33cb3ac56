"""viscover sweep: starts, runs, counts and statistics against independent computations."""

import json
import math

import numpy as np
import pytest
import shapely
from scipy import stats
from shapely.geometry import Point

from conftest import ROOT
from viscover.cli import main
from viscover.control.exact import adapt_step_limit, exact_command
from viscover.control.lu import agent_view
from viscover.control.problem import load_scenario, parse_scenario
from viscover.geometry import compute_cell
from viscover.geometry.gradient import bisector_pieces
from viscover.protocol import messages as m
from viscover.protocol.codec import PLAIN
from viscover.tools.sweep import (STAMP_NS, ExactStep, StartsError, SweepSettings, draw_starts,
                                  position_body, run_start, summarize, sweep, t_interval)
from viscover.worldsim.simulate import simulate

CONTROLLERS = ["vlvc", "lloyd", "projected", "exact", "lu"]


def _pb(name):
    return load_scenario(ROOT / "scenarios" / f"{name}.json")


# --------------------------------------------------------------------------- starts

@pytest.mark.parametrize("scene", ["scene_b", "office", "scene_b_range"])
@pytest.mark.parametrize("mode", ["uniform", "corner"])
def test_starts_lie_in_q_delta_spaced_and_reproducible(scene, mode):
    pb = _pb(scene)
    starts = draw_starts(pb, 6, seed=11, mode=mode)
    region = shapely.Polygon(pb.scenario.boundary, pb.scenario.obstacles)   # Q, from the file
    delta = pb.scenario.delta
    for pts in starts:
        assert pts.shape == (len(pb.scenario.agents), 2)
        for x, y in pts:
            pt = Point(x, y)
            # GEOS on the scenario's own polygon: inside Q, at least delta from dQ
            assert region.contains(pt) and region.boundary.distance(pt) >= delta - 1e-9
            assert pb.env.free.covers(pt)          # and in the polygonal Q_delta
        d = np.hypot(*(pts[:, None] - pts[None]).transpose(2, 0, 1))
        assert d[np.triu_indices(len(pts), 1)].min() >= 2 * delta
    again = draw_starts(pb, 8, seed=11, mode=mode)
    assert all(np.array_equal(a, b) for a, b in zip(starts, again))   # prefix-stable
    other = draw_starts(pb, 6, seed=12, mode=mode)
    assert not all(np.array_equal(a, b) for a, b in zip(starts, other))


def test_corner_starts_are_clustered_near_a_corner():
    pb = _pb("forest")
    x0, y0, x1, y1 = pb.env.free.bounds
    corners = np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
    for pts in draw_starts(pb, 8, seed=3, mode="corner"):
        # every agent within the disc whose Q_delta piece covers ~5 % of Q_delta
        spread = np.hypot(*(pts - pts.mean(0)).T).max()
        assert spread < 0.35 * pb.env.scale
        near = np.hypot(*(corners - pts.mean(0)).T).min()
        assert near < 0.3 * pb.env.scale


def _tiny(n_agents):
    # a 1 x 1 room: Q_delta is 0.7 x 0.7
    return parse_scenario({"name": "tiny", "boundary": [[0, 0], [1, 0], [1, 1], [0, 1]],
                           "obstacles": [], "delta": 0.15,
                           "agents": [[0.2 + 0.03 * i, 0.5] for i in range(n_agents)]})


def test_no_start_fits_by_area_and_by_jamming():
    with pytest.raises(StartsError, match="need .* of area"):
        draw_starts(_tiny(20), 1, seed=0)            # 20 discs of radius 0.15 > the room
    with pytest.raises(StartsError, match="jammed"):
        draw_starts(_tiny(9), 1, seed=0)             # fits by area, not by random placement
    assert len(draw_starts(_tiny(3), 4, seed=0)) == 4


# --------------------------------------------------------------------------- runs

@pytest.mark.parametrize("controller", CONTROLLERS)
def test_a_run_is_the_in_process_simulation(controller):
    """The sweep's loop (timed, counted) reproduces simulate() bit for bit."""
    pb = _pb("scene_a")
    rec = run_start(pb, pb.scenario.agents, controller,
                    SweepSettings(steps=12, exact_step=ExactStep.OFF, angles=False,
                                  keep_trajectory=True))
    ref = simulate(pb, steps=12, controller=controller)
    assert np.array_equal(np.array(rec["trajectory"]), np.array(ref.positions))
    assert rec["H_vis"] == ref.H_vis
    for key, want in (("violations", ref.violations), ("collisions", ref.collisions),
                      ("projections", ref.projections), ("converged", ref.converged),
                      ("ticks", ref.steps)):
        assert rec[key] == want, key


def _strip(runs):
    return [{k: v for k, v in r.items() if k != "compute_ms_per_agent_step"} for r in runs]


def test_results_bit_identical_for_one_and_two_workers():
    pb = _pb("scene_b_range")
    starts = draw_starts(pb, 2, seed=5)
    st = SweepSettings(steps=8)
    one = sweep(pb, starts, CONTROLLERS, st, workers=1)
    two = sweep(pb, starts, CONTROLLERS, st, workers=2)
    assert json.dumps(_strip(one)) == json.dumps(_strip(two))
    assert [(r["start"]["index"], r["controller"]) for r in one] == \
        [(k, c) for k in range(2) for c in CONTROLLERS]


def test_exact_step_limit():
    pb = _pb("scene_b")
    pos = np.asarray(pb.scenario.agents, float)
    cell = compute_cell(pb.env, pos[0], pos[1:], density=pb.density)
    kw = dict(density=pb.density, penalty=pb.penalty, gain=1.0, dt=0.1)
    free = exact_command(pb.env, cell, pos[1:], [], **kw)
    capped = exact_command(pb.env, cell, pos[1:], [], max_step=1e-3, **kw)
    assert np.hypot(*free.velocity) * 0.1 > 1e-3
    assert np.hypot(*capped.velocity) * 0.1 == pytest.approx(1e-3, rel=1e-12)
    # the direction is kept
    assert free.velocity @ capped.velocity == pytest.approx(
        np.hypot(*free.velocity) * np.hypot(*capped.velocity), rel=1e-12)
    with pytest.raises(ValueError, match="max_step"):
        exact_command(pb.env, cell, pos[1:], [], max_step=0.0, **kw)
    assert adapt_step_limit(0.1, [1, 0], [-1, 0], ceiling=0.15) == 0.05


# --------------------------------------------------------------------------- traffic

def test_position_bytes_equal_the_encoded_message():
    pb = _pb("scene_b")
    p = np.asarray(pb.scenario.agents, float)
    cell = compute_cell(pb.env, p[2], np.delete(p, 2, 0), density=pb.density)
    from viscover.agentd.compute import cell_support

    sup = cell_support(cell)
    msg = m.Position(sender=2, tick=17, position=(float(p[2, 0]), float(p[2, 1])),
                     listen=[float(a) for a in sup], stamp_ns=STAMP_NS)
    wire = PLAIN.encode(msg, key="viscover/run/pos/0/2")
    assert position_body(2, 17, p[2], sup) == wire
    back = m.decode(wire, m.Position)
    assert back.listen == msg.listen and back.stamp_ns == STAMP_NS


def _expected_tick(pb, pos, tick, listen_cells):
    """Independent count of one tick: Positions (and exact's pieces, lu's views)."""
    n = len(pos)
    cells = [compute_cell(pb.env, pos[i], np.delete(pos, i, 0), density=pb.density,
                          sensing_range=pb.scenario.sensing_range) for i in range(n)]
    from viscover.agentd.compute import cell_support

    receivers = {i: [] for i in range(n)}
    for j, c in enumerate(cells):
        others = [k for k in range(n) if k != j]
        for k in c.neighbor_index:
            receivers[others[k]].append(j)
    pos_msgs = sum(len(r) for r in receivers.values())
    pos_bytes = 0
    for i, r in receivers.items():
        sup = cell_support((listen_cells or cells)[i])
        msg = m.Position(sender=i, tick=tick, position=tuple(map(float, pos[i])),
                         listen=[float(a) for a in sup], stamp_ns=STAMP_NS)
        pos_bytes += len(r) * len(m.encode(msg))
    # exact: a Frontier to every plain Voronoi neighbour (within 2r), as the runtime
    # sends them; neighbours from shapely's Voronoi diagram (cells sharing an edge)
    r = pb.scenario.sensing_range
    x0, y0, x1, y1 = pb.env.free.bounds
    vor = shapely.voronoi_polygons(shapely.MultiPoint([tuple(q) for q in pos]),
                                   extend_to=shapely.box(x0 - 1, y0 - 1, x1 + 1, y1 + 1))
    vcells = [next(g for g in vor.geoms if g.contains(Point(*q))) for q in pos]
    box = shapely.box(x0, y0, x1, y1)
    vcells = [c.intersection(box) for c in vcells]
    pieces = [bisector_pieces(c) for c in cells]
    piece_msgs = piece_bytes = 0
    for i in range(n):
        others = [k for k in range(n) if k != i]
        by_id = {others[k]: pc for k, pc in pieces[i].items()}
        for j in range(n):
            shared = vcells[i].intersection(vcells[j]).length if j != i else 0.0
            near = r is None or math.dist(pos[i], pos[j]) <= 2 * r
            if not ((shared > 1e-9 and near) or j in by_id):
                continue
            segs = by_id[j].segments.tolist() if j in by_id else []
            body = {"kind": "frontier", "stamp_ns": STAMP_NS, "sender": i, "tick": tick,
                    "owner": [float(x) for x in pos[i]], "segments": segs}
            piece_msgs += 1
            piece_bytes += len(m.encode(m.Frontier.model_validate(body)))
    views = [agent_view(pb.env, q, sensing_range=pb.scenario.sensing_range) for q in pos]
    shapes = [shapely.Polygon(v.polygon) for v in views]
    view_msgs = view_bytes = 0
    for i in range(n):
        k = sum(1 for j in range(n) if j != i and shapes[i].intersects(shapes[j]))
        view_msgs += k
        msg = m.View(sender=i, tick=tick, owner=tuple(float(x) for x in views[i].owner),
                     polygon=[tuple(q) for q in views[i].polygon.tolist()], stamp_ns=STAMP_NS)
        view_bytes += k * len(m.encode(msg))
    return cells, (pos_msgs, pos_bytes), (piece_msgs, piece_bytes), (view_msgs, view_bytes)


@pytest.mark.parametrize("scene", ["scene_b", "scene_b_range"])
def test_traffic_counts_against_encoded_messages(scene):
    pb = _pb(scene)
    n = len(pb.scenario.agents)
    st = SweepSettings(steps=1, exact_step=ExactStep.OFF, angles=False, keep_trajectory=True)
    for ctl in ("vlvc", "exact", "lu"):
        rec = run_start(pb, pb.scenario.agents, ctl, st)
        assert rec["ticks"] == 1 and not rec["converged"]
        traj = np.array(rec["trajectory"])
        cells0, p0, e0, v0 = _expected_tick(pb, traj[0], 0, None)
        _, p1, e1, v1 = _expected_tick(pb, traj[1], 1, cells0)   # listen: the last cell
        denom = n * 2
        if ctl == "lu":
            assert rec["position_msgs_per_agent_tick"] == 0
            assert rec["extra_msgs_per_agent_tick"] * denom == pytest.approx(v0[0] + v1[0])
            assert rec["extra_bytes_per_agent_tick"] * denom == pytest.approx(v0[1] + v1[1])
            continue
        assert rec["position_msgs_per_agent_tick"] * denom == pytest.approx(p0[0] + p1[0])
        assert rec["position_bytes_per_agent_tick"] * denom == pytest.approx(p0[1] + p1[1])
        if ctl == "exact":
            assert rec["extra_msgs_per_agent_tick"] * denom == pytest.approx(e0[0] + e1[0])
            assert rec["extra_bytes_per_agent_tick"] * denom == pytest.approx(e0[1] + e1[1])
        else:
            assert rec["extra_bytes_per_agent_tick"] == 0
        assert rec["bytes_per_agent_tick"] == pytest.approx(
            rec["position_bytes_per_agent_tick"] + rec["extra_bytes_per_agent_tick"])


def test_with_a_range_nobody_farther_than_2r_is_a_receiver():
    pb = _pb("scene_b_range")
    r = pb.scenario.sensing_range
    for pts in draw_starts(pb, 5, seed=2):
        cells, *_ = _expected_tick(pb, pts, 0, None)
        for j, c in enumerate(cells):
            others = [k for k in range(len(pts)) if k != j]
            for k in c.neighbor_index:
                assert math.dist(pts[j], pts[others[k]]) <= 2 * r


# --------------------------------------------------------------------------- statistics

@pytest.mark.parametrize("n", [2, 3, 7, 40])
def test_t_interval_against_scipy(n):
    x = np.random.default_rng(n).normal(3.0, 2.0, n)
    got = t_interval(list(x))
    lo, hi = stats.t.interval(0.95, n - 1, loc=np.mean(x), scale=stats.sem(x))
    assert got["n"] == n
    assert got["mean"] == pytest.approx(np.mean(x), rel=1e-14)
    assert got["sd"] == pytest.approx(np.std(x, ddof=1), rel=1e-14)
    assert got["ci95"] == pytest.approx([lo, hi], rel=1e-12)


def test_t_interval_degenerate():
    assert t_interval([]) == {"n": 0, "mean": None, "sd": None, "ci95": None}
    assert t_interval([2.5, None, float("nan")]) == {"n": 1, "mean": 2.5, "sd": None,
                                                     "ci95": None}


def test_summary_gap_is_paired_per_start():
    runs = []
    for k, (hv, he) in enumerate([(11.0, 10.0), (30.0, 20.0), (8.0, 10.0)]):
        for ctl, h in (("vlvc", hv), ("exact", he)):
            runs.append({"controller": ctl, "start": {"index": k}, "failed": None,
                         "converged": True, "violations": 0, "collisions": 0,
                         "projections": 0, "H_vis_final": h, "ticks": 5,
                         **{key: 1.0 for key in (
                             "compute_ms_per_agent_step", "position_msgs_per_agent_tick",
                             "position_bytes_per_agent_tick", "extra_msgs_per_agent_tick",
                             "extra_bytes_per_agent_tick", "msgs_per_agent_tick",
                             "bytes_per_agent_tick", "sealed_bytes_per_agent_tick")}})
    s = summarize(runs, ["vlvc", "exact"])
    gaps = np.array([10.0, 50.0, -20.0])   # an array: another test may stub torch, which scipy probes lists for
    lo, hi = stats.t.interval(0.95, 2, loc=np.mean(gaps), scale=stats.sem(gaps))
    assert s["vlvc"]["gap_to_exact_pct"]["mean"] == pytest.approx(np.mean(gaps))
    assert s["vlvc"]["gap_to_exact_pct"]["ci95"] == pytest.approx([lo, hi])
    assert s["exact"]["gap_to_exact_pct"]["mean"] == 0


# --------------------------------------------------------------------------- CLI

@pytest.mark.parametrize("argv, says", [
    (["--controllers", "vlvc,bogus"], "--controllers: unknown name 'bogus'"),
    (["--controllers", "vlvc,vlvc"], "--controllers: 'vlvc' is given twice"),
    (["--start", "middle"], "--start: invalid choice: 'middle'"),
    (["--starts", "0"], "--starts: must be an integer >= 1"),
    (["--starts", "-3"], "--starts: must be an integer >= 1"),
    (["--steps", "0"], "--steps: must be an integer >= 1"),
    (["--workers", "0"], "--workers: must be an integer >= 1"),
    (["--starts", "two"], "--starts: must be an integer >= 1 and <= 100000, got 'two'"),
    (["--exact-step", "sometimes"], "--exact-step: invalid choice: 'sometimes'"),
])
def test_bad_input_is_one_line_and_exit_2(argv, says, capsys):
    rc = main(["sweep", "scene_a", "--steps", "3", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and says in err, err


def test_no_start_fits_is_one_line_and_exit_2(tmp_path, capsys):
    scn = {"name": "tiny", "boundary": [[0, 0], [1, 0], [1, 1], [0, 1]], "obstacles": [],
           "delta": 0.15, "agents": [[0.2 + 0.02 * i, 0.5] for i in range(20)]}
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(scn))
    rc = main(["sweep", str(path), "--starts", "3", "--steps", "3"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "no start fits" in err, err


def test_cli_json(capsys, tmp_path):
    out = tmp_path / "sweep.json"
    rc = main(["sweep", "scene_a", "--starts", "2", "--seed", "4", "--steps", "6",
               "--controllers", "vlvc,exact,lu", "--workers", "1", "--json", "--out", str(out)])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep == json.loads(out.read_text())
    assert len(rep["runs"]) == 6 and rep["exact_step"]["rule"] == "adaptive"
    for r in rep["runs"]:
        for key in ("controller", "start", "converged", "ticks", "violations", "H_vis_final",
                    "final_positions", "compute_ms_per_agent_step",
                    "position_msgs_per_agent_tick", "bytes_per_agent_tick"):
            assert key in r
        assert len(r["start"]["positions"]) == 5
    s = rep["summary"]
    assert set(s) == {"vlvc", "exact", "lu"}
    assert s["vlvc"]["H_vis_final"]["n"] == 2 and len(s["vlvc"]["H_vis_final"]["ci95"]) == 2
    assert "angle_deg" in s["vlvc"] and "gap_to_exact_pct" in s["lu"]


def test_sealed_bytes_add_what_a_real_auth_codec_adds():
    """sealed = plain + per message the tag a real AuthCodec appends (pair key, per-agent
    scheme, the default): checked against sealing one tick's Positions by hand."""
    from viscover.protocol.auth import AuthCodec, RunSecrets, strip
    from viscover.protocol.keys import RunKeys
    from viscover.tools.sweep import seal_overhead

    pb = _pb("scene_b")
    n = len(pb.scenario.agents)
    rec = run_start(pb, pb.scenario.agents, "vlvc", SweepSettings(steps=0, angles=False))
    assert rec["ticks"] == 0
    secrets_ = RunSecrets("another-run-id", n)
    keys = RunKeys("another-run-id")
    cells = [compute_cell(pb.env, p, np.delete(np.asarray(pb.scenario.agents), i, 0),
                          density=pb.density)
             for i, p in enumerate(np.asarray(pb.scenario.agents, float))]
    from viscover.agentd.compute import cell_support

    plain = sealed = 0
    for j, c in enumerate(cells):
        others = [k for k in range(n) if k != j]
        for k in c.neighbor_index:
            i = others[k]               # i sends its Position to j
            body = position_body(i, 0, pb.scenario.agents[i], cell_support(cells[i]))
            wire = AuthCodec(secrets_.keyring(str(i))).seal(body, key=keys.pos(j, i))
            assert strip(wire) == body
            plain += len(body)
            sealed += len(wire)
    assert sealed > plain
    assert rec["bytes_per_agent_tick"] * n == pytest.approx(plain)
    assert rec["sealed_bytes_per_agent_tick"] * n == pytest.approx(sealed)
    assert seal_overhead(n)[0] == seal_overhead(n)[n - 1] == (sealed - plain) / (
        rec["msgs_per_agent_tick"] * n)
