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

__all__ = ["ExactCommand", "exact_command", "exact_commands"]


@dataclass(frozen=True, eq=False)
class ExactCommand(Command):
    """A :class:`~viscover.control.law.Command` with the gradient it followed.

    ``centroid`` is the point the step aims at, p + velocity / k (p - dH/dp / 2M when not
    projected), so that ``error`` = |velocity| / k is the analogue of |c* - p|.
    ``clipped`` and ``projected`` are both True when the projection acted.
    """

    gradient: GradientTerms
    projected: bool


def exact_command(env: Environment, cell: Cell, neighbors,
                  received: Sequence[BisectorPieces], *, density: Density, penalty: float,
                  gain: float, dt: float) -> ExactCommand:
    """Velocity command of one agent from its cell and its neighbours' bisector pieces.

    Parameters
    ----------
    env : Environment
    cell : the agent's cell (``compute_cell`` with ``neighbors``).
    neighbors : (n, 2) the neighbour positions the cell was computed with.
    received : what the neighbours sent (:func:`geometry.gradient.bisector_pieces` of their
        cells, the entry for this agent); missing senders count as empty.
    density, penalty, gain, dt : keyword-only; phi, D, k and the time step (seconds).
    """
    terms = local_gradient(env, cell, neighbors, received, density=density, penalty=penalty)
    p = cell.position
    mass = cell.mass
    u = -gain * terms.total / (2.0 * mass) if mass > 0 else np.zeros(2)
    nxt = p + dt * u
    projected = bool(env.distance_to_free(nxt)[0] > 0)
    if projected:
        nxt = _nearest_free(env, nxt)
    velocity = (nxt - p) / dt
    return ExactCommand(cell=cell, centroid=p + velocity / gain, velocity=velocity,
                        clipped=projected, gradient=terms, projected=projected)


def exact_commands(env: Environment, positions, *, density: Density, penalty: float,
                   gain: float, dt: float, sensing_range: float | None = None,
                   hold_outside: bool = False) -> list[ExactCommand | None]:
    """Every agent's :func:`exact_command`, both phases done centrally.

    With ``hold_outside`` an agent outside Q_delta gets ``None`` (it holds still, sends
    nothing, and stays in the others' neighbour lists); otherwise that raises
    :class:`~viscover.geometry.OutsideFreeSpaceError`.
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
                          penalty=penalty, gain=gain, dt=dt)
            for i, cell in enumerate(cells)]
