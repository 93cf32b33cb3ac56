"""``exact``: gradient descent on H_vis with the exact gradient (after Marier et al. [21]).

The optimality side of the paper's Table I: u_i = -k dH_vis/dp_i / (2 M_i), with the
gradient of :mod:`geometry.gradient` (frontier terms (9b), (9c) included) and M_i the
mass of the agent's cell. Where the frontier terms vanish this is eq. (11),
k (c*_i - p_i), so the gains and steps of the two controllers compare one to one.

Where it departs from [21]:

* The objective is this paper's H_vis on the VLVCs (eq. 7, eq. 13 with a range), the
  project's cells and penalty D, not [21]'s visible Voronoi partition with disconnected
  cells: the comparison with ``vlvc`` then isolates Assumption 1 alone.
* The gradient is the classical one at the (almost all) configurations where H_vis is
  differentiable; [21]'s generalized gradient at the measure-zero rest is not built.
* Normalised by 2 M_i, not M_i: with 2 M_i it reduces to eq. (11) exactly, so dt and k
  mean the same for both controllers (with M_i every step would be twice vlvc's). An
  agent whose cell has no mass holds still.
* Like [21] the agent needs a projection to stay in Q_delta (the frontier terms pull it
  towards reflex vertices, and the exact gradient knows no walls): when the Euler step
  p + dt u ends outside the polygonal Q_delta, the next position is the closest point of
  Q_delta instead. The command says so (``projected``); simulate counts them. The
  straight chord between two ticks is not checked (simulate counts collisions with Q).
* Optionally (``max_step``, off by default) a speed limit: the step dt u is shortened to
  at most ``max_step``, direction kept, before the projection. With the default D the
  frontier terms are 10-100x the cell term and 1 / 2M_i explodes for an agent that sees
  little, so at dt = 0.1 a single step can be several units long (measured: 6.8 on the
  office scene at dt = 0.02), crossing walls between two ticks. With ``max_step`` = delta
  a step cannot cross a wall: every point of a chord of length <= delta between two
  points of Q_delta is >= delta / 2 from dQ. The sweep (``viscover sweep``) uses it.

``adapt_step_limit`` is an agent-local rule for ``max_step`` from one tick to the next
(halve it when the agent's step reverses, grow it back otherwise): H_vis has kinks where
the visibility changes combinatorially (the frontier terms jump there), and a fixed step
chatters across them forever; with the rule the chatter dies out geometrically. The price:
it also stops an agent in a valley of H_vis across which the gradient zig-zags (measured
on the office scene: an agent stopped with |dH/dp| / 2M = 67 while H_vis still fell
along the valley), so "converged" under it means that the steps vanished, not the
gradient; the sweep reports what is left (``final_gradient_speed``).

The agent's inputs are its cell and the :class:`~viscover.geometry.gradient.BisectorPieces`
that its neighbours send it (two phases per tick: compute the cell and send the pieces,
then receive and act); see :func:`exact_command`. :func:`exact_commands` does both
phases centrally for the in-process simulation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from viscover.geometry import Cell, Density, Environment, OutsideFreeSpaceError, compute_cell
from viscover.geometry.gradient import (BisectorPieces, GradientTerms, bisector_pieces,
                                        local_gradient)

from .law import Command, _nearest_free

__all__ = ["ExactCommand", "exact_command", "exact_commands", "adapt_step_limit"]


@dataclass(frozen=True, eq=False)
class ExactCommand(Command):
    """A :class:`~viscover.control.law.Command` with the gradient it followed.

    ``centroid`` is the point the step aims at, p + velocity / k (p - dH/dp / 2M when not
    projected), so that ``error`` = |velocity| / k is the analogue of |c* - p|.
    ``clipped`` is True when the projection or the step limit acted, ``projected`` when
    the projection did.
    """

    gradient: GradientTerms
    projected: bool


def exact_command(env: Environment, cell: Cell, neighbors,
                  received: Sequence[BisectorPieces], *, density: Density, penalty: float,
                  gain: float, dt: float, max_step: float | None = None) -> ExactCommand:
    """Velocity command of one agent from its cell and its neighbours' bisector pieces.

    Parameters
    ----------
    env : Environment
    cell : the agent's cell (``compute_cell`` with ``neighbors``).
    neighbors : (n, 2) the neighbour positions the cell was computed with.
    received : what the neighbours sent (:func:`geometry.gradient.bisector_pieces` of their
        cells, the entry for this agent); missing senders count as empty.
    density, penalty, gain, dt : keyword-only; phi, D, k and the time step (seconds).
    max_step : keyword-only; if given (> 0), the step dt u is shortened to this length
        (direction kept) before the projection: a speed limit max_step / dt. None (the
        default): no limit.
    """
    if max_step is not None and not max_step > 0:
        raise ValueError(f"max_step must be > 0 or None, got {max_step!r}")
    terms = local_gradient(env, cell, neighbors, received, density=density, penalty=penalty)
    p = cell.position
    mass = cell.mass
    u = -gain * terms.total / (2.0 * mass) if mass > 0 else np.zeros(2)
    limited = False
    if max_step is not None:
        length = float(np.hypot(*(dt * u)))
        if length > max_step:
            u = u * (max_step / length)
            limited = True
    nxt = p + dt * u
    projected = bool(env.distance_to_free(nxt)[0] > 0)
    if projected:
        nxt = _nearest_free(env, nxt)
    velocity = (nxt - p) / dt
    return ExactCommand(cell=cell, centroid=p + velocity / gain, velocity=velocity,
                        clipped=projected or limited, gradient=terms, projected=projected)


def exact_commands(env: Environment, positions, *, density: Density, penalty: float,
                   gain: float, dt: float, sensing_range: float | None = None,
                   hold_outside: bool = False,
                   max_step: float | None = None) -> list[ExactCommand | None]:
    """Every agent's :func:`exact_command`, both phases done centrally.

    With ``hold_outside`` an agent outside Q_delta gets ``None`` (it holds still, sends
    nothing, and stays in the others' neighbour lists); otherwise that raises
    :class:`~viscover.geometry.OutsideFreeSpaceError`. ``max_step``: see
    :func:`exact_command`.
    """
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    cells: list[Cell | None] = []
    for i in range(len(pos)):
        try:
            cells.append(compute_cell(env, pos[i], np.delete(pos, i, axis=0), density=density,
                                      sensing_range=sensing_range))
        except OutsideFreeSpaceError:
            if not hold_outside:
                raise
            cells.append(None)
    inbox: list[list[BisectorPieces]] = [[] for _ in pos]
    for j, cell in enumerate(cells):
        if cell is None:
            continue
        for k, msg in bisector_pieces(cell).items():
            inbox[k if k < j else k + 1].append(msg)
    return [None if cell is None else
            exact_command(env, cell, np.delete(pos, i, axis=0), inbox[i], density=density,
                          penalty=penalty, gain=gain, dt=dt, max_step=max_step)
            for i, cell in enumerate(cells)]


def adapt_step_limit(limit: float, previous, current, *, ceiling: float,
                     shrink: float = 0.5, grow: float = 1.2) -> float:
    """The next tick's ``max_step`` of one agent, from the last two steps it took.

    Rprop-like and local (the agent's own history only): ``limit * shrink`` when the
    step reversed (``previous . current < 0``: the agent crossed a kink or a minimum),
    else ``min(ceiling, limit * grow)``. A zero step counts as not reversed.

    >>> adapt_step_limit(0.1, [1.0, 0.0], [-1.0, 0.1], ceiling=0.15)
    0.05
    >>> round(adapt_step_limit(0.1, [1.0, 0.0], [1.0, 0.0], ceiling=0.15), 12)
    0.12
    >>> adapt_step_limit(0.14, [1.0, 0.0], [1.0, 0.0], ceiling=0.15)
    0.15
    """
    if not (ceiling > 0 and 0 < shrink < 1 <= grow):
        raise ValueError(f"need ceiling > 0 and 0 < shrink < 1 <= grow, got "
                         f"{ceiling!r}, {shrink!r}, {grow!r}")
    a = np.asarray(previous, dtype=float).reshape(2)
    b = np.asarray(current, dtype=float).reshape(2)
    if float(a @ b) < 0.0:
        return float(limit) * shrink
    return min(float(ceiling), float(limit) * grow)

