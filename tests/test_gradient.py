"""The exact gradient of H_vis against central finite differences of H_vis itself.

H_vis is computed the project's way (its cells, the polygonal Q_delta, D = problem.penalty
or a given D); the reference is (H(p + h e) - H(p - h e)) / 2h with h = 1e-6 of the scene.
Its error is ~h^2 H''' + eps H / h: measured <= 1.3e-8 of the largest gradient component
on the shipped scenes, so the tolerance below (1e-6 of it) leaves a margin of ~80 while
the approximate gradient (eq. 10) misses by ~1, and dropping any single frontier term that
is not negligible misses by far more than the tolerance.
"""

import json
import math

import numpy as np
import pytest
import shapely

from conftest import scenario_dict
from viscover.cli import main
from viscover.control.problem import parse_scenario
from viscover.geometry.density import Density
from viscover.geometry.gradient import (BisectorPieces, all_cells, approx_gradient,
                                        bisector_pieces, exact_gradient, gradient_angles,
                                        gradient_terms, local_gradient, mean_angle_deg,
                                        objective)
from viscover.geometry.objective import free_space_mass

GAUSS = {"kind": "gaussian_mixture", "base": 0.1,
         "components": [{"mean": [4.0, 2.0], "variance": [1.5, 2.5], "peak": 0.8},
                        {"mean": [1.0, 3.0], "variance": [0.7, 0.7], "peak": 0.5}]}
FD_REL = 1e-6


def problem(name, **changes):
    d = scenario_dict(name)
    d.update(changes)
    return parse_scenario(d)


def random_positions(pb, n, seed, *, margin=0.05):
    """n points of Q_delta, at least ``margin`` from its boundary and from each other."""
    env = pb.env
    rng = np.random.default_rng(seed)
    minx, miny, maxx, maxy = env.free.bounds
    bnd = env.free.boundary
    out = []
    while len(out) < n:
        q = rng.uniform([minx, miny], [maxx, maxy])
        if not shapely.contains_xy(env.free, *q):
            continue
        if shapely.distance(shapely.Point(*q), bnd) < margin:
            continue
        if out and np.hypot(*(np.array(out) - q).T).min() < margin:
            continue
        out.append(q)
    return np.array(out)


def fd_gradient(pb, pos, *, penalty, sensing_range):
    env = pb.env
    total = free_space_mass(env, pb.density)
    h = 1e-6 * env.scale
    g = np.zeros_like(pos)
    for i in range(len(pos)):
        for c in range(2):
            vals = []
            for sgn in (1, -1):
                p = pos.copy()
                p[i, c] += sgn * h
                vals.append(objective(env, p, density=pb.density, penalty=penalty,
                                      sensing_range=sensing_range, total_mass=total))
            g[i, c] = (vals[0] - vals[1]) / (2 * h)
    return g


def fd_error(g, fd):
    """Worst component error, relative to the largest FD component."""
    return float(np.abs(np.asarray(g) - fd).max() / np.abs(fd).max())


# scene, density ("gauss": GAUSS, "scenario": its own, None: uniform), sensing range,
# penalty (None: the scenario's, i.e. r with a range)
CASES = [
    ("scene_a", None, None, None),
    ("scene_a", "gauss", None, None),
    ("scene_a", None, 1.5, None),
    ("scene_a", "gauss", 1.5, 2.5),        # D != r: the arc terms count
    ("scene_c", None, None, None),
    ("scene_c", None, 3.0, 1.0),
    ("scene_b", None, None, None),
    ("scene_b_range", "scenario", 3.0, None),   # its own Gaussian, D = r
    ("scene_b_range", "scenario", 3.0, 5.0),
    ("office", None, None, None),
]


@pytest.fixture(scope="module")
def fd_cases():
    """Per case and seed: (problem, positions, D, r, FD gradient, terms, exact gradient)."""
    out = {}
    for case in CASES:
        name, dens, r, pen = case
        changes = {"sensing_range": r}
        if dens == "gauss":
            changes["density"] = GAUSS
        elif dens is None:
            changes["density"] = {"kind": "uniform"}
        pb = problem(name, **changes)
        D = pb.penalty if pen is None else pen
        for seed in (0, 1):
            pos = random_positions(pb, len(pb.scenario.agents), seed)
            fd = fd_gradient(pb, pos, penalty=D, sensing_range=r)
            cells = all_cells(pb.env, pos, density=pb.density, sensing_range=r)
            terms = gradient_terms(pb.env, pos, density=pb.density, penalty=D, cells=cells)
            central = exact_gradient(pb.env, pos, density=pb.density, penalty=D, cells=cells)
            out[case, seed] = (pb, pos, D, r, fd, terms, central, cells)
    return out


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}-{c[1] or 'uniform'}"
                         f"-r{c[2]}-D{c[3]}")
def test_exact_gradient_matches_finite_differences(fd_cases, case, seed):
    pb, pos, D, r, fd, terms, central, cells = fd_cases[case, seed]
    local = np.array([t.total for t in terms])
    assert fd_error(central, fd) < FD_REL
    assert fd_error(local, fd) < FD_REL
    # the central sum (untrimmed, cancelling) and the local one (trimmed) agree to fp
    assert np.abs(local - central).max() <= 1e-11 * np.abs(central).max()
    # the approximate gradient of eq. 10 is not the gradient here: the test can fail
    assert fd_error(approx_gradient(cells), fd) > 100 * FD_REL


def test_every_frontier_term_is_needed(fd_cases):
    """Dropping (9b), (9c) or the arc terms breaks the agreement wherever they are not
    negligible, and each of them is not negligible somewhere in the cases above."""
    seen = {"frontier": 0, "neighbors": 0, "arcs": 0}
    for (case, seed), (pb, pos, D, r, fd, terms, central, cells) in fd_cases.items():
        scale = np.abs(fd).max()
        for i, t in enumerate(terms):
            for name in seen:
                v = getattr(t, name)
                if np.abs(v).max() > 1e3 * FD_REL * scale:
                    seen[name] += 1
                    assert np.abs(t.total - v - fd[i]).max() > 100 * FD_REL * scale
    assert all(n >= 2 for n in seen.values()), seen


def test_convex_scene_has_no_frontier_terms():
    """A convex Q without range: every bisector piece is seen from both sides, so the
    exact gradient is eq. (3) of Cortes et al., the approximate one."""
    pb = problem("scene_a_convex")
    pos = random_positions(pb, 6, 3)
    cells = all_cells(pb.env, pos, density=pb.density)
    g = exact_gradient(pb.env, pos, density=pb.density, penalty=pb.penalty, cells=cells)
    a = approx_gradient(cells)
    assert np.abs(g - a).max() <= 1e-10 * np.abs(a).max()
    assert np.nanmax(gradient_angles(g, a)) < 1e-6


def test_local_gradient_from_json_messages():
    """What the runtime carries: each agent's pieces for each neighbour, through JSON,
    give the same gradient; an agent that sent nothing is the same as an empty message."""
    pb = problem("scene_b")
    pos = random_positions(pb, 6, 7)
    cells = all_cells(pb.env, pos, density=pb.density)
    ref = exact_gradient(pb.env, pos, density=pb.density, penalty=pb.penalty, cells=cells)
    inbox = [[] for _ in pos]
    sizes = []
    for j, cell in enumerate(cells):
        sent = bisector_pieces(cell)
        assert set(cell.neighbor_index) <= set(sent)
        for k, msg in sent.items():
            wire = json.dumps(msg.to_json(), separators=(",", ":"))
            sizes.append(len(wire))
            assert len(wire) == msg.nbytes
            back = BisectorPieces.from_json(json.loads(wire))
            inbox[k if k < j else k + 1].append(back)
    for i in range(len(pos)):
        nb = np.delete(pos, i, 0)
        empty = BisectorPieces(owner=nb[0], segments=np.zeros((0, 2, 2)))
        t = local_gradient(pb.env, cells[i], nb, inbox[i] + [empty], density=pb.density,
                           penalty=pb.penalty)
        assert np.allclose(t.total, ref[i], rtol=0, atol=1e-11 * np.abs(ref).max())
    assert max(sizes) < 1000  # a few segments per neighbour
    with pytest.raises(ValueError):
        BisectorPieces.from_json({"owner": [0, float("nan")], "segments": []})


def test_neighbor_terms_need_the_neighbors_messages():
    """Without the messages the (9c) part is missing and the gradient is wrong where a
    neighbour's cell borders area this agent cannot see."""
    pb = problem("scene_b")
    for seed in range(10):
        pos = random_positions(pb, 4, seed)
        terms = gradient_terms(pb.env, pos, density=pb.density, penalty=pb.penalty)
        i = int(np.argmax([np.abs(t.neighbors).max() for t in terms]))
        if np.abs(terms[i].neighbors).max() > 1e-3 * np.abs(terms[i].total).max():
            break
    else:
        pytest.fail("no configuration with a (9c) term")
    cells = all_cells(pb.env, pos, density=pb.density)
    alone = local_gradient(pb.env, cells[i], np.delete(pos, i, 0), [], density=pb.density,
                           penalty=pb.penalty)
    assert np.allclose(alone.neighbors, 0)
    assert np.abs(alone.total - terms[i].total).max() > 1e-3 * np.abs(terms[i].total).max()


def test_assumption1_angle(fd_cases):
    from viscover.geometry.gradient import assumption1_angle

    pb, pos, D, r, fd, terms, central, cells = fd_cases[CASES[6], 0]
    want = mean_angle_deg(central, approx_gradient(cells))
    assert assumption1_angle(pb.env, pos, density=pb.density, penalty=D) == want
    assert 0 < want < 180


def test_gradient_angles():
    g = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [0.0, 0.0]])
    a = np.array([[2.0, 0.0], [0.0, -1.0], [1.0, 0.0], [1.0, 0.0]])
    ang = gradient_angles(g, a)
    assert ang[:3] == pytest.approx([0.0, 180.0, 45.0])
    assert math.isnan(ang[3])
    assert mean_angle_deg(g, a) == pytest.approx(75.0)
    assert math.isnan(mean_angle_deg(np.zeros((2, 2)), a[:2]))


def test_density_gaussian_tail_panels():
    """A narrow Gaussian far along a long wall: the panels resolve it (FD agrees)."""
    pb = problem("scene_c", density={"kind": "gaussian_mixture", "base": 0.05, "components": [
        {"mean": [3.0, 1.5], "variance": [0.05, 0.08], "peak": 2.0}]})
    assert isinstance(pb.density, Density)
    pos = random_positions(pb, 5, 11)
    fd = fd_gradient(pb, pos, penalty=pb.penalty, sensing_range=None)
    g = exact_gradient(pb.env, pos, density=pb.density, penalty=pb.penalty)
    assert fd_error(g, fd) < FD_REL


def test_grad_cli(tmp_path, capsys):
    assert main(["grad", "scene_b"]) == 0
    out = capsys.readouterr().out
    assert "H_vis =" in out and "mean angle" in out and len(out.splitlines()) == 3 + 4
    pos = tmp_path / "pos.json"
    pos.write_text(json.dumps([[1, 1], [1.5, 8.5], [6, 4], [14, 1], [10, 9]]))
    assert main(["grad", "scene_b", "--positions", str(pos)]) == 2  # scene_b has 4 agents
    assert "5 positions for the scenario's 4 agents" in capsys.readouterr().err
    pos.write_text(json.dumps([[1, 1], [1.5, 8.5], [6, 4], [10, 9]]))
    assert main(["grad", "scene_b", "--positions", str(pos), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    pb = problem("scene_b")
    P = np.array(json.loads(pos.read_text()), float)
    assert rep["H_vis"] == pytest.approx(objective(pb.env, P, density=pb.density,
                                                   penalty=pb.penalty), rel=1e-12)
    assert np.allclose(rep["gradient"], exact_gradient(pb.env, P, density=pb.density,
                                                       penalty=pb.penalty), rtol=1e-10)
    assert np.shape(rep["approx_gradient"]) == (4, 2) and len(rep["angle_deg"]) == 4
    pos.write_text(json.dumps([[1, 1], [4, 4], [6, 4], [10, 9]]))
    assert main(["grad", "scene_b", "--positions", str(pos)]) == 2
    assert "positions[1]" in capsys.readouterr().err


def test_agent_on_the_boundary_one_sided_derivatives():
    """An agent standing on a wall of Q_delta that ends in reflex vertices: its view runs
    along the wall and on past its end as a shadow edge pivoting about that vertex. The
    gradient gives the one-sided derivatives: along the wall and into the free space."""
    from viscover.geometry.gradient import shadow_edges

    pb = problem("scene_b")
    env = pb.env
    a, b, prev = env.edge_a, env.edge_b, env.edge_prev
    nxt = np.argsort(prev)                       # the edge that starts where k ends
    e = b - a

    def turn(k_in, k_out):
        return e[k_in, 0] * e[k_out, 1] - e[k_in, 1] * e[k_out, 0]

    ok = [k for k in range(env.n_edges) if turn(prev[k], k) < 0 and turn(k, nxt[k]) < 0]
    k = max(ok, key=lambda k: np.hypot(*e[k]))
    tau = e[k] / np.hypot(*e[k])
    inward = np.array([-tau[1], tau[0]])          # free space is on the left
    pos = np.asarray(pb.scenario.agents, float)
    pos[1] = a[k] + 0.3 * e[k]
    cells = all_cells(env, pos, density=pb.density)
    pivot, far, _, idx = shadow_edges(env, cells[1])
    rel_ends = np.concatenate([cells[1].seg_a[idx], cells[1].seg_b[idx]])
    assert np.hypot(*rel_ends.T).min() < 1e-12            # an edge from the agent itself
    assert np.hypot(*pivot.T).min() > 0.1                 # pivoting about the wall's end
    g = exact_gradient(env, pos, density=pb.density, penalty=pb.penalty, cells=cells)
    total = free_space_mass(env, pb.density)
    h = 1e-7 * env.scale

    def H(step):
        p = pos.copy()
        p[1] = p[1] + step
        return objective(env, p, density=pb.density, penalty=pb.penalty, total_mass=total)

    along = (H(h * tau) - H(-h * tau)) / (2 * h)
    into = (-3 * H(0 * tau) + 4 * H(h * inward) - H(2 * h * inward)) / (2 * h)
    scale = np.abs(g[1]).max()
    assert g[1] @ tau == pytest.approx(along, abs=1e-6 * scale)
    assert g[1] @ inward == pytest.approx(into, abs=1e-5 * scale)
