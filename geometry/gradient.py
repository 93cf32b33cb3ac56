"""H_vis and its exact gradient, frontier terms included (paper eq. 8-10).

Write the objective (eq. 7, or eq. 13 with a sensing range) as

    H(P) = sum_j int_{C_j} g_j dq + D^2 M(Q_delta),    g_j(q) = (|q - p_j|^2 - D^2) phi(q),

with C_j the project's cell of agent j (:func:`geometry.cell.compute_cell`) and M(Q_delta)
the (constant) mass of the polygonal Q_delta. By the Leibniz/Reynolds rule

    dH/dp_m = int_{C_m} -2 (q - p_m) phi dq                                  (9a)
            + sum_j oint_{dC_j} g_j(q) (dq/dp_m)^T n_j ds,

n_j the outward unit normal of C_j. The pieces of dC_j and their normal velocities:

* edges on dQ_delta: static, no term;
* the bisector with neighbour k, {|q - p_j| = |q - p_k|}, d = |p_k - p_j|
  (Cortes et al. 2004): (dq/dp_j)^T n_j = (q - p_j) / d, (dq/dp_k)^T n_j = -(q - p_k) / d.
  Where the other side of the piece is C_k the two cells' terms cancel (g_j = g_k on the
  bisector, n_k = -n_j); where it is invisible to k they do not: that is (9c) for k and
  part of (9b) for j;
* shadow ("frontier") edges of C_j: on the ray from p_j through an occluding vertex w of
  Q_delta, they pivot about w. A point s beyond w, L = |w - p_j|, has
  (dq/dp_j)^T n_j = -(s / L) n_j (9b); nobody else moves them;
* range arcs (radius r around p_j) move with p_j: (dq/dp_j)^T n_j = n_j, integrand
  (r^2 - D^2) phi, zero when D = r as the paper says, computed when D != r.

Summing every cell's boundary terms (:func:`cell_boundary_terms`) does the bookkeeping
centrally. The same gradient from local data (:func:`local_gradient`): an agent adds (9a)
of its own cell, its own frontier terms, and the :class:`BisectorPieces` its neighbours
send it; it trims both against each other on the common bisector, so only the pieces that
border area invisible to one side are integrated (the rest cancels), see there.

Line integrals use 12-node Gauss-Legendre panels, one per piece for uniform density
(whose integrands are cubic: exact), no longer than the smallest standard deviation of a
Gaussian component otherwise (~1e-14 relative, as in :mod:`geometry.density`).

Non-differentiable configurations (Remark 1: p on the extension of an edge of Q_delta
through a reflex vertex, on a line through two reflex vertices, a bisector through a
reflex vertex, ...) have measure zero; there the result is that of whichever smooth piece
the cell computation lands on, not a generalized gradient. An agent on dQ_delta gets the
one-sided derivatives for the directions that stay in Q_delta (tested).

No I/O; inputs are never modified.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .cell import OBSTACLE, Cell, compute_cell
from .density import Density
from .environment import Environment
from .local import coincident_radius
from .objective import coverage_cost, free_space_mass

__all__ = [
    "WALL", "SHADOW", "BISECTOR", "BisectorPieces", "GradientTerms", "all_cells",
    "objective", "shadow_edges", "edge_kinds", "cell_boundary_terms", "bisector_pieces",
    "local_gradient", "exact_gradient", "gradient_terms", "approx_gradient",
    "gradient_angles", "mean_angle_deg", "assumption1_angle",
]

#: Edge kinds of a cell boundary (see :func:`edge_kinds`).
WALL, SHADOW, BISECTOR = 0, 1, 2

_GL_X, _GL_W = np.polynomial.legendre.leggauss(12)
_GL_S = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


#: Edges whose ends subtend less than this angle (radians) at the agent are tested for
#: being shadow edges (radial to ~1e-16; wall pieces subtend more than 1e-12, the sweep's
#: merge threshold, and a narrower one is still recognised as a wall by its distance).
_RADIAL = 1e-6


# --------------------------------------------------------------------------- quadrature

def _panel_length(density: Density) -> float:
    if density.is_uniform:
        return math.inf
    return float(np.sqrt(np.min(density.variances)))


def _segment_rule(a: np.ndarray, b: np.ndarray, h: float):
    """Nodes on segments [a_k, b_k]: (points (m, 2), weights ds (m,), owner k (m,),
    arc length from a_k (m,)). Panels no longer than ``h``."""
    if len(a) == 0:
        z = np.zeros(0)
        return np.zeros((0, 2)), z, np.zeros(0, dtype=int), z
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    npan = np.ones(len(a), dtype=int) if not math.isfinite(h) else \
        np.clip(np.ceil(length / h), 1, 100_000).astype(int)
    seg = np.repeat(np.arange(len(a)), npan)
    first = np.repeat(np.cumsum(npan) - npan, npan)
    k = np.arange(len(seg)) - first                     # panel number within its segment
    t = (k[:, None] + _GL_S[None, :]) / npan[seg][:, None]   # (panels, 12) in [0, 1]
    w = (length[seg] / npan[seg])[:, None] * _GL_W[None, :]
    owner = np.repeat(seg, len(_GL_S))
    t = t.ravel()
    pts = a[owner] + t[:, None] * d[owner]
    return pts, w.ravel(), owner, t * length[owner]


# --------------------------------------------------------------------------- cells, H

def all_cells(env: Environment, positions, *, density: Density,
              sensing_range: float | None = None) -> list[Cell]:
    """Every agent's cell, each computed with all the other agents as neighbours
    (cell ``j``'s labels index ``np.delete(positions, j, 0)``)."""
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    return [compute_cell(env, pos[j], np.delete(pos, j, axis=0), density=density,
                         sensing_range=sensing_range) for j in range(len(pos))]


def objective(env: Environment, positions, *, density: Density, penalty: float,
              sensing_range: float | None = None, cells: Sequence[Cell] | None = None,
              total_mass: float | None = None) -> float:
    """H_vis (eq. 7; eq. 13 with ``sensing_range`` and ``penalty = r``) as the project
    computes it: the project's cells, the polygonal Q_delta, penalty D."""
    if cells is None:
        cells = all_cells(env, positions, density=density, sensing_range=sensing_range)
    if total_mass is None:
        total_mass = free_space_mass(env, density)
    return coverage_cost(cells, penalty=penalty, total_mass=total_mass)


# --------------------------------------------------------------------------- edge kinds

def shadow_edges(env: Environment, cell: Cell):
    """The shadow ("frontier") parts of a cell's boundary, each on a ray from the agent
    through an occluding vertex w of Q_delta, from w outwards.

    Returns ``(pivot, far, normal, edge)``: (m, 2) arrays relative to the agent (w, the
    far end, the outward unit normal) and (m,) the index of the straight edge each lies
    on. A visibility (OBSTACLE) edge is a wall where it lies on dQ_delta (its midpoint
    within ``env.tol``, 1e-9 of the scene) and shadow where it crosses the free space.
    Wall edges of a visibility polygon are exact intersections with the wall (measured:
    <= 1e-14 of the scene off over 120 random configurations of the shipped scenes; the
    nearest shadow midpoint was 1e-6 of the scene from a wall); a shadow piece shorter
    than ~2 tol taken for a wall loses a term of order tol^2.

    An agent on dQ_delta sees along the wall it stands on, and past the wall's end the
    same edge of its visibility polygon continues as a shadow edge: such an edge is cut
    at the vertices of Q_delta on it, and only the part from the first piece off the
    wall outwards pivots (about that vertex). A shadow part that would pivot about the agent itself
    (the agent at the occluding vertex: Remark 1's non-differentiable case) is left out.
    """
    empty = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=int))
    obst = np.flatnonzero(cell.seg_labels == OBSTACLE)
    if len(obst) == 0 or env.n_edges == 0:
        return empty
    # shadow edges are radial by construction (both ends at one event angle, clipped by
    # interpolation): only nearly radial edges need a closer look
    a, b = cell.seg_a[obst], cell.seg_b[obst]
    sin = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    obst = obst[sin <= _RADIAL * np.hypot(*a.T) * np.hypot(*b.T)]
    tol = env.tol
    verts = env.edge_a - cell.position
    out = []
    for k in obst:
        a, b = cell.seg_a[k], cell.seg_b[k]
        near, far = (a, b) if np.hypot(*a) <= np.hypot(*b) else (b, a)
        d = far - near
        length = float(np.hypot(*d))
        if length <= tol:
            continue
        rel = verts - near
        t = rel @ d / length ** 2
        off = np.abs(d[0] * rel[:, 1] - d[1] * rel[:, 0]) / length
        inner = (off <= tol) & (t * length > tol) & ((1.0 - t) * length > tol)
        breaks = np.concatenate([[0.0], np.sort(t[inner]), [1.0]])
        mids = near + 0.5 * (breaks[:-1] + breaks[1:])[:, None] * d
        shadow = _distance_to_edges(mids + cell.position, env.edge_a, env.edge_b) > tol
        if not shadow.any():
            continue
        pivot = near + breaks[int(np.argmax(shadow))] * d
        if np.hypot(*pivot) <= tol:
            continue
        e = b - a
        normal = np.array([e[1], -e[0]]) / np.hypot(*e)      # outward: the ring is CCW
        out.append((pivot, far, normal, k))
    if not out:
        return empty
    piv, far, nrm, idx = zip(*out)
    return np.array(piv), np.array(far), np.array(nrm), np.array(idx, dtype=int)


def edge_kinds(env: Environment, cell: Cell) -> np.ndarray:
    """WALL, SHADOW or BISECTOR for each straight edge ``seg_a[k] -> seg_b[k]``: SHADOW
    for the visibility edges with a shadow part (:func:`shadow_edges`), WALL for the
    other visibility edges (on dQ_delta; static)."""
    kinds = np.where(cell.seg_labels >= 0, BISECTOR, WALL)
    kinds[shadow_edges(env, cell)[3]] = SHADOW
    return kinds


def _distance_to_edges(pts: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest segment [a_k, b_k], (m,)."""
    d = b - a
    dd = np.einsum("ij,ij->i", d, d)
    w = pts[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum("mij,ij->mi", w, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    c = w - t[:, :, None] * d[None, :, :]
    return np.sqrt(np.einsum("mij,mij->mi", c, c).min(axis=1))


# --------------------------------------------------------------------------- integrands

def _g(density: Density, pts: np.ndarray, p: np.ndarray, penalty: float) -> np.ndarray:
    """g(q) = (|q - p|^2 - D^2) phi(q)."""
    rel = pts - p
    return ((rel * rel).sum(1) - penalty ** 2) * density(pts)


def _bisector_terms(density, a, b, p_own, p_other, penalty, h):
    """int over the segments (absolute) of g_own (q - p_own)/d and of -g_own (q - p_other)/d:
    the terms of a bisector piece of p_own's cell for p_own and for p_other."""
    if len(a) == 0:
        return np.zeros(2), np.zeros(2)
    d = float(np.hypot(*(p_other - p_own)))
    pts, w, _, _ = _segment_rule(a, b, h)
    gw = _g(density, pts, p_own, penalty) * w / d
    own = (gw[:, None] * (pts - p_own)).sum(0)
    other = -(gw[:, None] * (pts - p_other)).sum(0)
    return own, other


def _shadow_terms(density, cell: Cell, shadows, penalty, h) -> np.ndarray:
    """(9b) of the shadow parts: int g (-s/L) n ds, s the distance beyond the pivot."""
    pivot, far, normal, _ = shadows
    if len(pivot) == 0:
        return np.zeros(2)
    L = np.hypot(*pivot.T)
    p = cell.position
    pts, w, owner, s = _segment_rule(pivot + p, far + p, h)
    val = _g(density, pts, p, penalty) * w * (-s / L[owner])
    return (val[:, None] * normal[owner]).sum(0)


def _arc_terms(density, cell: Cell, penalty, h) -> np.ndarray:
    """Range arcs: int (r^2 - D^2) phi n r dtheta (zero for D = r)."""
    if len(cell.arc_theta1) == 0:
        return np.zeros(2)
    r = float(cell.sensing_range)
    coef = r * r - penalty ** 2
    if coef == 0.0:
        return np.zeros(2)
    t1, t2 = cell.arc_theta1, cell.arc_theta2
    if density.is_uniform:
        return coef * density.base * r * np.array(
            [(np.sin(t2) - np.sin(t1)).sum(), (np.cos(t1) - np.cos(t2)).sum()])
    npan = np.clip(np.ceil(np.abs(t2 - t1) * r / h), 1, 100_000).astype(int)
    arc = np.repeat(np.arange(len(t1)), npan)
    first = np.repeat(np.cumsum(npan) - npan, npan)
    k = np.arange(len(arc)) - first
    frac = (k[:, None] + _GL_S[None, :]) / npan[arc][:, None]
    th = t1[arc][:, None] + frac * (t2 - t1)[arc][:, None]
    w = ((t2 - t1)[arc] / npan[arc])[:, None] * _GL_W[None, :] * r
    n = np.stack([np.cos(th.ravel()), np.sin(th.ravel())], 1)
    phi = density(cell.position + r * n)
    return ((coef * phi * w.ravel())[:, None] * n).sum(0)


# --------------------------------------------------------------------------- central

def cell_boundary_terms(env: Environment, cell: Cell, neighbors, *, density: Density,
                        penalty: float) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """The contribution of one cell's moving boundary to every agent's gradient.

    Parameters
    ----------
    env : Environment
    cell : the cell of agent j, computed with ``neighbors``.
    neighbors : (n, 2) the neighbour positions the cell was computed with.
    density : Density, keyword-only.
    penalty : float, keyword-only; D of eq. (7) (r for eq. 13).

    Returns
    -------
    (own, others): ``own`` (2,) is oint_{dC_j} g_j (dq/dp_j)^T n_j ds (whole bisector
    pieces, shadow edges, arcs); ``others[k]`` (2,) is the same with dq/dp_k for neighbour
    index k (its bisector pieces). Summed over all cells, plus (9a), this is dH/dp.
    Not trimmed: on a piece both cells see, the two cells' terms cancel in the sum.
    """
    nb = np.asarray(neighbors, dtype=float).reshape(-1, 2)
    p = cell.position
    h = _panel_length(density)
    own = _shadow_terms(density, cell, shadow_edges(env, cell), penalty, h)
    own = own + _arc_terms(density, cell, penalty, h)
    others: dict[int, np.ndarray] = {}
    for k in np.unique(cell.seg_labels[cell.seg_labels >= 0]):
        sel = cell.seg_labels == k
        o, t = _bisector_terms(density, cell.seg_a[sel] + p, cell.seg_b[sel] + p, p,
                               nb[int(k)], penalty, h)
        own = own + o
        others[int(k)] = t
    return own, others


def _global(j: int, k: int) -> int:
    """Neighbour index k of cell j (labels into np.delete(positions, j)) -> agent index."""
    return k if k < j else k + 1


def exact_gradient(env: Environment, positions, *, density: Density, penalty: float,
                   sensing_range: float | None = None,
                   cells: Sequence[Cell] | None = None) -> np.ndarray:
    """dH_vis/dp for every agent, (N, 2), by summing every cell's boundary terms.

    ``cells`` (from :func:`all_cells`) saves recomputing them. See the module docstring.
    """
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    if cells is None:
        cells = all_cells(env, pos, density=density, sensing_range=sensing_range)
    grad = approx_gradient(cells)
    for j, cell in enumerate(cells):
        own, others = cell_boundary_terms(env, cell, np.delete(pos, j, axis=0),
                                          density=density, penalty=penalty)
        grad[j] += own
        for k, v in others.items():
            grad[_global(j, k)] += v
    return grad


def approx_gradient(cells: Sequence[Cell]) -> np.ndarray:
    """The gradient the control law follows (eq. 10): 2 M_i (p_i - c_i), (N, 2)."""
    if len(cells) == 0:
        return np.zeros((0, 2))
    return np.array([-2.0 * np.asarray(c.moments.first, dtype=float) for c in cells])


# --------------------------------------------------------------------------- local

@dataclass(frozen=True, eq=False)
class BisectorPieces:
    """What agent j sends neighbour i for i's exact gradient (the (9c) input).

    ``owner`` is p_j (absolute, (2,)); ``segments`` (k, 2, 2) are the pieces of j's cell
    boundary on the bisector of p_j and p_i, absolute coordinates ``[[ax, ay], [bx, by]]``
    (oriented CCW around p_j; the receiver does not rely on it). Usually one segment,
    often none. D, phi and the sensing range are the scenario's, not sent.

    j sends *all* of its boundary on that bisector; the receiver subtracts the parts its
    own cell also has there (where it sees the other side, the terms cancel). So j needs
    nothing of i but its position, and nobody exchanges visibility polygons.

    JSON (:meth:`to_json`): ``{"owner": [x, y], "segments": [[[ax, ay], [bx, by]], ...]}``.
    """

    owner: np.ndarray
    segments: np.ndarray

    def to_json(self) -> dict:
        return {"owner": [float(self.owner[0]), float(self.owner[1])],
                "segments": np.asarray(self.segments, dtype=float).reshape(-1, 2, 2).tolist()}

    @classmethod
    def from_json(cls, obj: Mapping) -> "BisectorPieces":
        owner = np.asarray(obj["owner"], dtype=float).reshape(2)
        seg = np.asarray(obj["segments"], dtype=float).reshape(-1, 2, 2)
        if not (np.all(np.isfinite(owner)) and np.all(np.isfinite(seg))):
            raise ValueError("bisector pieces must be finite numbers")
        return cls(owner=owner, segments=seg)

    @property
    def nbytes(self) -> int:
        """Size of the compact JSON encoding, bytes."""
        return len(json.dumps(self.to_json(), separators=(",", ":")))


def bisector_pieces(cell: Cell) -> dict[int, BisectorPieces]:
    """What the owner of ``cell`` sends: neighbour index k (into the neighbours the cell
    was computed with) -> its pieces on the bisector with that neighbour, for every k
    labelled on the cell boundary (the agents whose gradient this cell's boundary moves).
    A neighbour not in the result gets nothing (or an empty message: the same)."""
    p = cell.position
    out: dict[int, BisectorPieces] = {}
    for k in np.unique(cell.seg_labels[cell.seg_labels >= 0]):
        sel = cell.seg_labels == k
        seg = np.stack([cell.seg_a[sel] + p, cell.seg_b[sel] + p], axis=1)
        out[int(k)] = BisectorPieces(owner=p.copy(), segments=seg)
    return out


@dataclass(frozen=True)
class GradientTerms:
    """One agent's exact gradient, by the paper's terms (each (2,)).

    ``cell`` is (9a) = 2 M (p - c), the approximate gradient (eq. 10); ``frontier`` is
    (9b): the agent's own shadow edges and the parts of its bisector pieces that border
    area invisible to the neighbour; ``arcs`` the range arcs (0 when D = r);
    ``neighbors`` is (9c): the neighbours' bisector pieces that border area invisible to
    this agent.
    """

    cell: np.ndarray
    frontier: np.ndarray
    arcs: np.ndarray
    neighbors: np.ndarray

    @property
    def total(self) -> np.ndarray:
        return self.cell + self.frontier + self.arcs + self.neighbors


def _line_param(pts: np.ndarray, mid: np.ndarray, tau: np.ndarray) -> np.ndarray:
    return (pts - mid) @ tau


def _intervals(seg: np.ndarray, mid, tau) -> np.ndarray:
    """(k, 2, 2) segments on the line -> sorted, merged (m, 2) parameter intervals."""
    if len(seg) == 0:
        return np.zeros((0, 2))
    t = np.sort(np.stack([_line_param(seg[:, 0], mid, tau), _line_param(seg[:, 1], mid, tau)],
                         1), axis=1)
    t = t[np.argsort(t[:, 0])]
    out = [list(t[0])]
    for lo, hi in t[1:]:
        if lo <= out[-1][1]:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return np.array(out)


def _difference(a: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    """Union of intervals ``a`` minus union of ``b`` (both merged), pieces > eps."""
    out = []
    for lo, hi in a:
        cur = lo
        for blo, bhi in b:
            if bhi <= cur or blo >= hi:
                continue
            if blo > cur:
                out.append((cur, blo))
            cur = max(cur, bhi)
            if cur >= hi:
                break
        if cur < hi:
            out.append((cur, hi))
    return np.array([iv for iv in out if iv[1] - iv[0] > eps]).reshape(-1, 2)


def local_gradient(env: Environment, cell: Cell, neighbors,
                   received: Sequence[BisectorPieces], *, density: Density,
                   penalty: float) -> GradientTerms:
    """An agent's exact gradient from what it has: its cell and its neighbours' pieces.

    Parameters
    ----------
    env : Environment
    cell : this agent's cell, computed with ``neighbors``.
    neighbors : (n, 2) the neighbour positions the cell was computed with.
    received : the :class:`BisectorPieces` the neighbours sent this agent (an agent that
        sent nothing counts as empty). Each is matched to ``neighbors`` by its owner
        position (nearest, within 1e-9 of the scene); an owner this agent does not know
        is used on its own (its position gives the bisector).
    density, penalty : keyword-only; phi and D.

    On the bisector with neighbour k the agent takes the union of its own pieces and of
    k's, parametrised along the line: where both have it, the terms cancel and nothing is
    integrated; its own pieces alone give (9b) (k does not see the other side); k's alone
    give (9c) (this agent does not see the other side).
    """
    nb = np.asarray(neighbors, dtype=float).reshape(-1, 2)
    p = cell.position
    h = _panel_length(density)
    frontier = _shadow_terms(density, cell, shadow_edges(env, cell), penalty, h)
    arcs = _arc_terms(density, cell, penalty, h)
    neighbor_terms = np.zeros(2)
    eps = 1e-12 * env.scale
    by_owner: dict[int, list[BisectorPieces]] = {}
    unknown: list[BisectorPieces] = []
    same = coincident_radius(env.free.bounds)
    for msg in received:
        if np.hypot(*(msg.owner - p)) <= same:
            continue  # on this agent: no bisector, and the cell ignored it
        if len(nb):
            dist = np.hypot(*(nb - msg.owner).T)
            k = int(np.argmin(dist))
            if dist[k] <= 1e-9 * env.scale:
                by_owner.setdefault(k, []).append(msg)
                continue
        unknown.append(msg)
    labels = set(int(k) for k in np.unique(cell.seg_labels[cell.seg_labels >= 0]))
    for k in sorted(labels | set(by_owner)):
        q = nb[k]
        if np.hypot(*(q - p)) <= same:
            continue
        own_seg = np.stack([cell.seg_a + p, cell.seg_b + p], 1)[cell.seg_labels == k]
        theirs = [m.segments.reshape(-1, 2, 2) for m in by_owner.get(k, [])]
        their_seg = np.concatenate(theirs) if theirs else np.zeros((0, 2, 2))
        f, c = _trimmed(density, p, q, own_seg, their_seg, penalty, h, eps)
        frontier = frontier + f
        neighbor_terms = neighbor_terms + c
    for msg in unknown:
        _, c = _trimmed(density, p, msg.owner, np.zeros((0, 2, 2)),
                        msg.segments.reshape(-1, 2, 2), penalty, h, eps)
        neighbor_terms = neighbor_terms + c
    return GradientTerms(cell=-2.0 * np.asarray(cell.moments.first, dtype=float),
                         frontier=frontier, arcs=arcs, neighbors=neighbor_terms)


def _trimmed(density, p, q, own_seg, their_seg, penalty, h, eps):
    """(9b) of own pieces not in theirs, (9c) of theirs not in own, on bisector(p, q)."""
    d = q - p
    dist = float(np.hypot(*d))
    mid = 0.5 * (p + q)
    tau = np.array([-d[1], d[0]]) / dist
    own = _intervals(own_seg, mid, tau)
    theirs = _intervals(their_seg, mid, tau)
    mine_only = _difference(own, theirs, eps)
    theirs_only = _difference(theirs, own, eps)
    f = np.zeros(2)
    c = np.zeros(2)
    if len(mine_only):
        f, _ = _bisector_terms(density, mid + mine_only[:, :1] * tau, mid + mine_only[:, 1:] * tau,
                               p, q, penalty, h)
    if len(theirs_only):
        # the owner's term for this agent: -int g_q (x - p)/d, g_q = g_p on the bisector
        _, c = _bisector_terms(density, mid + theirs_only[:, :1] * tau,
                               mid + theirs_only[:, 1:] * tau, q, p, penalty, h)
    return f, c


def gradient_terms(env: Environment, positions, *, density: Density, penalty: float,
                   sensing_range: float | None = None,
                   cells: Sequence[Cell] | None = None) -> list[GradientTerms]:
    """Every agent's :func:`local_gradient`, routing each cell's pieces to its neighbours
    centrally (what the runtime does over the network)."""
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    if cells is None:
        cells = all_cells(env, pos, density=density, sensing_range=sensing_range)
    inbox: list[list[BisectorPieces]] = [[] for _ in pos]
    for j, cell in enumerate(cells):
        for k, msg in bisector_pieces(cell).items():
            inbox[_global(j, k)].append(msg)
    return [local_gradient(env, cells[i], np.delete(pos, i, axis=0), inbox[i],
                           density=density, penalty=penalty) for i in range(len(pos))]


# --------------------------------------------------------------------------- angles

def gradient_angles(exact, approx) -> np.ndarray:
    """Angle (degrees, in [0, 180]) between exact and approximate gradient, per agent;
    NaN where either vector is zero."""
    g = np.asarray(exact, dtype=float).reshape(-1, 2)
    a = np.asarray(approx, dtype=float).reshape(-1, 2)
    ng = np.hypot(*g.T)
    na = np.hypot(*a.T)
    # atan2(|cross|, dot): accurate near 0 and 180 degrees, where arccos is not
    ang = np.degrees(np.arctan2(np.abs(g[:, 0] * a[:, 1] - g[:, 1] * a[:, 0]), (g * a).sum(1)))
    return np.where((ng > 0) & (na > 0), ang, np.nan)


def mean_angle_deg(exact, approx) -> float:
    """Assumption 1 in one number: the mean over agents of the angle between the exact
    and the approximate gradient at one configuration (degrees; NaN if none defined)."""
    ang = gradient_angles(exact, approx)
    ok = np.isfinite(ang)
    return float(ang[ok].mean()) if ok.any() else math.nan


def assumption1_angle(env: Environment, positions, *, density: Density, penalty: float,
                      sensing_range: float | None = None,
                      cells: Sequence[Cell] | None = None) -> float:
    """:func:`mean_angle_deg` of the exact and the approximate gradient at ``positions``
    (degrees): 0 where Assumption 1 is exact, 90 where eq. (10) is blind to the gradient."""
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    if cells is None:
        cells = all_cells(env, pos, density=density, sensing_range=sensing_range)
    exact = exact_gradient(env, pos, density=density, penalty=penalty, cells=cells)
    return mean_angle_deg(exact, approx_gradient(cells))
