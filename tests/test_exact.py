"""The ``exact`` controller (gradient descent on H_vis, after Marier et al.)."""

import dataclasses

import numpy as np
import pytest
import shapely

from test_gradient import problem
from viscover.control.exact import exact_command, exact_commands
from viscover.control.law import CONTROLLERS, control
from viscover.geometry.gradient import all_cells, bisector_pieces, exact_gradient
from viscover.worldsim.simulate import simulate, step_all
from viscover.cli import main


@pytest.mark.integration  # a whole run, many steps: not in the fast subset
def test_exact_decreases_h_where_vlvc_raises_it():
    """scene_c, the paper's Fig. 10: over the first 1.2 s vlvc's H_vis rises; gradient
    descent with dt = 0.002 decreases it at every step (agent 4, pulled to the bottom
    wall by its frontier terms, slides along it: projected gradient descent)."""
    vlvc = simulate(problem("scene_c"), steps=12, controller="vlvc")
    assert np.diff(vlvc.H_vis).max() > 0
    res = simulate(problem("scene_c", dt=0.002), steps=600, controller="exact")
    H = np.asarray(res.H_vis)
    assert res.projections > 0 and res.violations == 0 and res.collisions == 0
    assert np.all(np.diff(H) < 0), np.diff(H).max()
    assert H[-1] < 0.5 * H[0] and H[-1] < min(vlvc.H_vis)


@pytest.mark.integration  # a whole run, many steps: not in the fast subset
def test_exact_fixed_point_is_stationary():
    """scene_b_range (D = r): the run converges, and where it stops dH/dp ~ 0 (the
    convergence test is |dH/dp| / 2M < tolerance), far below where it started."""
    pb = problem("scene_b_range")
    res = simulate(pb, steps=600, controller="exact")
    assert res.converged and res.projections == 0 and res.violations == 0
    assert np.all(np.diff(res.H_vis) <= 1e-9 * res.H_vis[0])
    final = res.positions[-1]
    r = pb.scenario.sensing_range
    cells = all_cells(pb.env, final, density=pb.density, sensing_range=r)
    g = exact_gradient(pb.env, final, density=pb.density, penalty=pb.penalty, cells=cells)
    g0 = exact_gradient(pb.env, res.positions[0], density=pb.density, penalty=pb.penalty,
                        sensing_range=r)
    mass = np.array([c.mass for c in cells])
    assert np.all(np.hypot(*g.T) / (2 * mass) < pb.scenario.tolerance)
    assert np.abs(g).max() < 1e-2 * np.abs(g0).max()


def test_projection_acts_and_is_counted():
    pb = problem("scene_c")
    pos = np.asarray(pb.scenario.agents, float)
    cmds = step_all(pb, pos, controller="exact")
    assert any(c.projected for c in cmds)
    scn = pb.scenario
    for p, c in zip(pos, cmds):
        free_step = p - scn.dt * scn.gain * c.gradient.total / (2 * c.cell.mass)
        nxt = p + scn.dt * c.velocity
        if c.projected:
            assert c.clipped
            assert pb.env.distance_to_free(free_step)[0] > 0
            assert shapely.distance(shapely.Point(*nxt), pb.env.free.boundary) < 1e-9
            assert np.hypot(*(nxt - free_step)) == pytest.approx(
                pb.env.distance_to_free(free_step)[0], rel=1e-9)
        else:
            assert np.allclose(nxt, free_step, rtol=0, atol=1e-12)
        assert c.error == pytest.approx(np.hypot(*c.velocity) / scn.gain)
    res = simulate(pb, steps=30, controller="exact")
    manual, P = 0, pos
    for _ in range(30):
        step = step_all(pb, P, hold_outside=True, controller="exact")
        manual += sum(c.projected for c in step)
        P = P + scn.dt * np.array([c.velocity for c in step])
    assert res.projections == manual > 0
    assert res.to_json()["projections"] == manual


def test_exact_command_from_local_messages_matches_central():
    pb = problem("scene_b")
    pos = np.asarray(pb.scenario.agents, float)
    scn = pb.scenario
    central = exact_commands(pb.env, pos, density=pb.density, penalty=pb.penalty,
                             gain=scn.gain, dt=scn.dt)
    cells = all_cells(pb.env, pos, density=pb.density)
    g = exact_gradient(pb.env, pos, density=pb.density, penalty=pb.penalty, cells=cells)
    for i, c in enumerate(central):
        inbox = [bisector_pieces(cells[j])[i - (j < i)] for j in range(len(pos))
                 if j != i and (i - (j < i)) in bisector_pieces(cells[j])]
        mine = exact_command(pb.env, cells[i], np.delete(pos, i, 0), inbox,
                             density=pb.density, penalty=pb.penalty, gain=scn.gain, dt=scn.dt)
        assert np.array_equal(mine.velocity, c.velocity)
        assert np.allclose(c.gradient.total, g[i], rtol=1e-12, atol=1e-12 * np.abs(g).max())
    assert "exact" in CONTROLLERS and "lu" in CONTROLLERS
    with pytest.raises(ValueError, match="exact_command"):
        control(pb.env, pos[0], pos[1:], density=pb.density, gain=1.0, dt=0.1,
                controller="exact")


def test_massless_cell_holds_still():
    pb = problem("scene_b")
    pos = np.asarray(pb.scenario.agents, float)
    cell = all_cells(pb.env, pos, density=pb.density)[0]
    empty = dataclasses.replace(cell, moments=dataclasses.replace(cell.moments, mass=0.0))
    c = exact_command(pb.env, empty, pos[1:], [], density=pb.density, penalty=pb.penalty,
                      gain=1.0, dt=0.1)
    assert np.array_equal(c.velocity, [0.0, 0.0]) and not c.projected


@pytest.mark.parametrize("controller", ["exact", "lu"])
def test_simulate_cli_new_controllers(controller, capsys):
    assert main(["simulate", "scene_a", "--steps", "3", "--quiet",
                 "--controller", controller]) == 0
    out = capsys.readouterr().out
    assert "violations 0" in out
    assert ("projections" in out) == (controller == "exact")


@pytest.mark.parametrize("controller", ["exact", "lu"])
def test_agent_outside_q_delta_holds_still(controller):
    """As for vlvc: an agent pushed into a wall gets None with hold_outside, else raises."""
    from viscover.geometry import OutsideFreeSpaceError

    pb = problem("scene_b")
    pos = np.asarray(pb.scenario.agents, float)
    pos[0] = [0.05, 1.0]          # inside the wall's delta-band
    cmds = step_all(pb, pos, hold_outside=True, controller=controller)
    assert cmds[0] is None and all(c is not None for c in cmds[1:])
    with pytest.raises(OutsideFreeSpaceError):
        step_all(pb, pos, controller=controller)
