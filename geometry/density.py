"""Density functions phi and their exact integrals over regions bounded by segments and arcs.

Regions are given by their oriented boundary: straight pieces ``(a_k, b_k)`` and circular
arcs of radius ``r`` centred at the origin from ``theta1_k`` to ``theta2_k`` (coordinates
are relative to the agent, so the range disc is centred at 0). Counter-clockwise outer
boundaries count positive, clockwise ones negative, so rings with holes just add up.

* The constant part of phi is integrated exactly by the fan from the origin: triangles
  (0, a, b) for segments and circular sectors for arcs, in closed form.
* Each Gaussian component is integrated by Green's theorem, ``int_R f dA = oint F dy`` with
  ``dF/dx = f``. For a Gaussian, F is an error function times a Gaussian in y, in closed
  form, so the line integral has a smooth, entire integrand. We integrate it with
  12-point Gauss-Legendre panels no longer than twice the component's smallest standard
  deviation, which converges to ~1e-13 relative (roundoff), far below the 1e-9 required. F is taken relative to the
  side of the mean where the region lies (erfc instead of 1 + erf) to avoid cancellation
  for cells far out in the tail.

No I/O; inputs are never modified.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Density", "Moments", "region_moments"]

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(12)
_GL_S = 0.5 * (_GL_NODES + 1.0)
_GL_W = 0.5 * _GL_WEIGHTS
_MAX_PANELS = 200_000  # per piece; only reached for sigma ~ length / 1e5
_WINDOW = 40.0  # beyond 40 sigma in y a Gaussian is exactly 0 in double precision


@dataclass(frozen=True)
class Density:
    """phi(q) = base + sum_k peak_k * exp(-((x-mx)^2/vx + (y-my)^2/vy) / 2)."""

    base: float = 1.0
    means: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    variances: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    peaks: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def uniform(cls) -> "Density":
        return cls(1.0)

    @classmethod
    def gaussian_mixture(cls, base: float, components) -> "Density":
        comps = list(components)
        means = np.array([c[0] for c in comps], dtype=float).reshape(-1, 2)
        variances = np.array([c[1] for c in comps], dtype=float).reshape(-1, 2)
        peaks = np.array([c[2] for c in comps], dtype=float).reshape(-1)
        return cls(float(base), means, variances, peaks)

    @property
    def is_uniform(self) -> bool:
        return len(self.peaks) == 0

    def __call__(self, points) -> np.ndarray:
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        val = np.full(len(pts), self.base)
        for m, v, h in zip(self.means, self.variances, self.peaks):
            d = pts - m
            val += h * np.exp(-0.5 * (d[:, 0] ** 2 / v[0] + d[:, 1] ** 2 / v[1]))
        return val


@dataclass(frozen=True)
class Moments:
    """Integrals over a region, relative to an origin o.

    mass = int phi, first = int (q - o) phi, polar = int |q - o|^2 phi.
    """

    mass: float
    first: np.ndarray
    polar: float
    area: float

    def centroid(self, origin) -> np.ndarray:
        o = np.asarray(origin, dtype=float)
        if self.mass <= 0:
            return o.copy()
        return o + self.first / self.mass


def _fan(a: np.ndarray, b: np.ndarray, r: float, th1: np.ndarray, th2: np.ndarray):
    """Closed-form area, first moments and polar moment of the fan (constant phi = 1)."""
    c = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    area = 0.5 * float(c.sum())
    mx, my = (c @ (a + b)) / 6.0
    polar = float(c @ (a * a + a * b + b * b).sum(1)) / 12.0
    if len(th1):
        m = len(th1)
        th = np.concatenate((th1, th2))
        sn = np.sin(th)
        cs = np.cos(th)
        dth = float((th2 - th1).sum())
        area += 0.5 * r * r * dth
        mx += r ** 3 / 3.0 * (sn[m:] - sn[:m]).sum()
        my += r ** 3 / 3.0 * (cs[:m] - cs[m:]).sum()
        polar += 0.25 * r ** 4 * dth
    return area, np.array([mx, my]), polar


def _nodes(a, b, r, th1, th2, h_panel, window=None):
    """Gauss-Legendre nodes (x, y, w*dy/ds) on all boundary pieces.

    Panels are at most ``h_panel`` long. With ``window = (my, half_width)`` the straight
    pieces are only sampled where |y - my| <= half_width: outside, the component's
    factor exp(-(y-my)^2/2vy) is exactly zero in double precision, so narrow Gaussians
    on long walls cost panels only where they matter. Horizontal pieces (dy = 0) carry
    no weight in oint F dy and get no nodes.
    """
    n_arc = len(th1)
    if len(a):
        d = b - a
        tilted = d[:, 1] != 0
        if not tilted.all():
            a, d = a[tilted], d[tilted]
        length = np.hypot(d[:, 0], d[:, 1])
        if window is not None:
            my, half = window
            lo = (my - half - a[:, 1]) / d[:, 1]
            hi = (my + half - a[:, 1]) / d[:, 1]
            s0 = np.clip(np.minimum(lo, hi), 0, 1)
            span = np.clip(np.maximum(lo, hi), 0, 1) - s0
            keep = span > 0
            a, d, length, s0, span = a[keep], d[keep], length[keep], s0[keep], span[keep]
            length = span * length
    else:
        d = a
        length = np.zeros(0)
        window = None
    n_seg = len(a)
    if n_seg + n_arc == 0:
        z = np.zeros(0)
        return z, z, z
    dth = th2 - th1
    lengths = np.concatenate((length, np.abs(dth) * r)) if n_arc else length
    if window is None and float(lengths.max()) <= h_panel:
        return _single_panels(a, d, r, th1, dth)
    npan = np.minimum(np.maximum(np.ceil(lengths / h_panel), 1), _MAX_PANELS).astype(int)
    piece, start, width = _panels(npan)
    if window is not None:
        ps = piece[:int(npan[:n_seg].sum())] if n_arc else piece
        start = np.concatenate((s0[ps] + span[ps] * start[:len(ps)], start[len(ps):]))
        width = np.concatenate((span[ps] * width[:len(ps)], width[len(ps):]))
    s = start[:, None] + width[:, None] * _GL_S
    w = width[:, None] * _GL_W
    ns = int(npan[:n_seg].sum()) if n_arc else len(piece)
    xs, ys, ws = [], [], []
    if n_seg:
        pc = piece[:ns]
        ss = s[:ns]
        xs.append((a[pc, 0][:, None] + ss * d[pc, 0][:, None]).ravel())
        ys.append((a[pc, 1][:, None] + ss * d[pc, 1][:, None]).ravel())
        ws.append((w[:ns] * d[pc, 1][:, None]).ravel())
    if n_arc:
        pa = piece[ns:] - n_seg
        dt = dth[pa][:, None]
        th = th1[pa][:, None] + s[ns:] * dt
        c = np.cos(th)
        xs.append((r * c).ravel())
        ys.append((r * np.sin(th)).ravel())
        ws.append((w[ns:] * dt * r * c).ravel())
    if len(xs) == 1:
        return xs[0], ys[0], ws[0]
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)


def _single_panels(a, d, r, th1, dth):
    """_nodes when every piece is one panel (shorter than h_panel): the same nodes,
    without the panel bookkeeping."""
    xs, ys, ws = [], [], []
    if len(a):
        xs.append((a[:, 0][:, None] + _GL_S * d[:, 0][:, None]).ravel())
        ys.append((a[:, 1][:, None] + _GL_S * d[:, 1][:, None]).ravel())
        ws.append((_GL_W * d[:, 1][:, None]).ravel())
    if len(th1):
        dt = dth[:, None]
        th = th1[:, None] + _GL_S * dt
        c = np.cos(th)
        xs.append((r * c).ravel())
        ys.append((r * np.sin(th)).ravel())
        ws.append((_GL_W * dt * r * c).ravel())
    if len(xs) == 1:
        return xs[0], ys[0], ws[0]
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)


def _panels(npan: np.ndarray):
    """Piece index, start and width (fractions of the piece) of ``npan[k]`` equal panels
    on each piece k."""
    piece = np.repeat(np.arange(len(npan)), npan)
    count = npan[piece]
    first = np.cumsum(npan) - npan
    start = (np.arange(len(piece)) - first[piece]) / count
    return piece, start, 1.0 / count


#: A component is "flat" across a region when exp's exponent varies by at most this
#: along any segment from the origin to a boundary node (see _gaussian_green_flat).
_FLAT_SPREAD = 1.0


def _gaussian_green(x, y, w, mean, var, peak):
    """oint F dy for mass, first moments and polar moment of Gaussian components.

    ``mean``, ``var`` (k, 2) and ``peak`` (k,): the components, relative to the origin of
    the node coordinates. Returns the sums over the components (mass, (fx, fy), polar).

    F's x-antiderivative is anchored at -inf or +inf (erfc, :func:`_gaussian_green_erfc`)
    for components that vary across the region, and at the origin (inside the cell)
    for those that are flat across it (:func:`_gaussian_green_flat`): anchored at
    infinity, a component 1,000 times wider than the cell gave an antiderivative 1,000
    times the cell's, whose sum around the boundary cancels to leave the moments (the
    polar moment lost 5e-9 of itself at sigma = 250 x the cell, all of it at 1e5 x).
    """
    ext = float(np.abs(x).max(initial=0.0))
    spread = ext * (ext + 2.0 * np.abs(mean[:, 0])) / (2.0 * var[:, 0])
    flat = spread <= _FLAT_SPREAD
    if not flat.any():
        return _gaussian_green_erfc(x, y, w, mean, var, peak)
    mass, first, polar = _gaussian_green_flat(x, y, w, mean[flat], var[flat], peak[flat])
    if not flat.all():
        gm, gf, gp = _gaussian_green_erfc(x, y, w, mean[~flat], var[~flat], peak[~flat])
        mass, first, polar = mass + gm, first + gf, polar + gp
    return mass, first, polar


def _gaussian_green_flat(x, y, w, mean, var, peak):
    """_gaussian_green with F anchored at the origin: A_m(x) = int_0^x s^m e(s) ds
    (e the component's x-factor), by 12-point Gauss-Legendre on [0, x] for each
    boundary node. Along [0, x] the exponent of e varies by at most _FLAT_SPREAD, so the
    rule's error (a degree-23 polynomial fit of exp of a quadratic of that spread) is
    below 1e-17 relative, and A_m is no larger than the cell itself: no cancellation."""
    mx, my = mean[:, 0], mean[:, 1]
    vx, vy = var[:, 0], var[:, 1]
    s = x[:, None] * _GL_S                                    # (n, 12) inner nodes
    u = s[:, :, None] - mx                                    # (n, 12, k)
    e = np.exp(u * u * (-0.5 / vx)) * _GL_W[:, None]          # weighted e(s)
    a0 = x[:, None] * e.sum(1)                                # int_0^x e
    se = s[:, :, None] * e
    a1 = x[:, None] * se.sum(1)                               # int_0^x s e
    a2 = x[:, None] * (s[:, :, None] * se).sum(1)             # int_0^x s^2 e
    dy = y[:, None] - my
    g = np.exp(dy * dy * (-0.5 / vy)) * np.outer(w, peak)     # (n, k)
    ga0 = g * a0
    mass = float(ga0.sum())
    fx = float((g * a1).sum())
    fy = float(y @ ga0.sum(1))
    polar = float((g * a2).sum()) + float((y * y) @ ga0.sum(1))
    return mass, np.array([fx, fy]), polar


def _gaussian_green_erfc(x, y, w, mean, var, peak):
    """_gaussian_green with F anchored at -inf or +inf, on the region's side."""
    erfc = _erfc()
    if len(peak) == 1:
        return _gaussian_green_one(erfc, x, y, w, *mean[0].tolist(), *var[0].tolist(),
                                   float(peak[0]))
    mx, my = mean[:, 0], mean[:, 1]
    vx, vy = var[:, 0], var[:, 1]
    z = (x[:, None] - mx) * (1.0 / np.sqrt(2.0 * vx))
    # E0 = int_{+-inf}^{x} exp(-(s-mx)^2/(2vx)) ds, anchored on the region's side
    side = np.where(x.mean() >= mx, 1.0, -1.0)
    dy = y[:, None] - my
    g = np.exp(dy * dy * (-0.5 / vy)) * np.outer(w, peak)
    k = len(peak)
    both = np.empty((len(x), 2, k))
    both[:, 0] = g * erfc(side * z) * (-side * np.sqrt(0.5 * math.pi * vx))   # g E0
    both[:, 1] = g * np.exp(-z * z)                                           # g e^{-z^2}
    # one product gives every sum: rows 1, x, y, y^2 against g E0 and g e^{-z^2}
    sums = (np.stack([np.ones_like(x), x, y, y * y]) @ both.reshape(len(x), -1)).tolist()
    # with E1 = mx E0 - vx e^{-z^2} and E2 = (vx + mx^2) E0 - vx (x + mx) e^{-z^2}
    # (a handful of components: plain floats, summed in order as numpy would)
    mass = fx = fy = polar = 0.0
    for j, (cx, cv) in enumerate(zip(mx.tolist(), vx.tolist())):
        m0, ex0, ex1 = sums[0][j], sums[0][k + j], sums[1][k + j]
        mass += m0
        fx += cx * m0 - cv * ex0
        fy += sums[2][j]
        polar += (cv + cx * cx) * m0 - cv * ex1 - cv * cx * ex0
    polar += sum(sums[3][:k])
    return mass, np.array([fx, fy]), polar


def _gaussian_green_one(erfc, x, y, w, mx, my, vx, vy, peak):
    """_gaussian_green for one component (the same sums, on 1-d arrays)."""
    z = (x - mx) * (1.0 / math.sqrt(2.0 * vx))
    side = 1.0 if float(x.mean()) >= mx else -1.0
    dy = y - my
    g = np.exp(dy * dy * (-0.5 / vy)) * (w * peak)
    ge0 = g * erfc(side * z) * (-side * math.sqrt(0.5 * math.pi * vx))   # g E0
    gez = g * np.exp(-z * z)                                             # g e^{-z^2}
    m0, ex0 = float(ge0.sum()), float(gez.sum())
    ex1 = float(x @ gez)
    fy = float(y @ ge0)
    polar = (vx + mx * mx) * m0 - vx * ex1 - vx * mx * ex0 + float((y * y) @ ge0)
    return m0, np.array([mx * m0 - vx * ex0, fy]), polar


def _erfc():
    """scipy's erfc, imported on first use: 20 MB of RSS that uniform-density agents
    never need."""
    global _ERFC
    if _ERFC is None:
        from scipy.special import erfc

        _ERFC = erfc
    return _ERFC


_ERFC = None


#: Relative bound on what the skipped Gaussian components may add (see region_moments).
SKIP_TOLERANCE = 1e-13
#: Mixtures of up to this many components are integrated whole, without the tail bound.
_BOUND_MIN_COMPONENTS = 4
#: Gauss-Legendre panels are at most this many of the component's smallest standard
#: deviations long: 12 nodes on 2 sigma leave a quadrature error near 1e-19 of the peak
#: (the remainder of the rule for exp(-s^2/2)), below the roundoff of the sums (1e-13).
_PANEL_SIGMAS = 2.0
#: A component shares the common Gauss-Legendre nodes when its smallest standard deviation
#: allows at most this many panels along the boundary; narrower ones get their own.
_SHARED_PANELS = 256


def _box_mass(density: Density, o, lo, hi) -> np.ndarray:
    """Each component's integral over the box [lo, hi] (relative to o): closed form, a
    product of erfc differences, an upper bound of its integral over anything inside."""
    erfc = _erfc()
    s = np.sqrt(2.0 * density.variances)                    # (k, 2)
    z0 = (lo - (density.means - o)) / s
    z1 = (hi - (density.means - o)) / s
    # P = (erf(z1) - erf(z0)) / 2 on the side of the mean where the interval lies
    right = z0 >= 0
    left = z1 <= 0
    p = np.where(right, erfc(z0) - erfc(z1),
                 np.where(left, erfc(-z1) - erfc(-z0), 2.0 - erfc(-z0) - erfc(z1)))
    return density.peaks * (2.0 * math.pi) * np.sqrt(density.variances.prod(1)) * \
        (0.25 * p.prod(1))


def region_moments(density: Density, origin, seg_a, seg_b, *, radius: float = 0.0,
                   arc_theta1=None, arc_theta2=None) -> Moments:
    """Moments of the region bounded by the given pieces (coordinates relative to origin).

    Parameters
    ----------
    density : Density, in absolute coordinates.
    origin : (2,) the point the piece coordinates are relative to.
    seg_a, seg_b : (n, 2) arrays of oriented straight pieces, relative to origin.
    radius : float, keyword-only. Radius of the arcs (centred at origin).
    arc_theta1, arc_theta2 : (m,) arrays of arc start and end angles (CCW positive).

    An empty boundary gives zero moments.

    Components that cannot matter are skipped, provably: a component's integral over
    the region is at most its integral B_k over the region's bounding box (closed form),
    and its first and polar moments at most rho B_k and rho^2 B_k (rho: the box's
    farthest corner from the origin). Skipped components add up to at most
    ``SKIP_TOLERANCE`` (1e-13) of the computed mass and of the computed polar moment, so
    mass and polar moment are within 1e-13 relative, the centroid within 2e-13 rho.
    The rest are integrated together on shared nodes. (Mixtures of at most 4
    components are integrated whole.)
    """
    o = np.asarray(origin, dtype=float)
    a = np.asarray(seg_a, dtype=float).reshape(-1, 2)
    b = np.asarray(seg_b, dtype=float).reshape(-1, 2)
    th1 = np.zeros(0) if arc_theta1 is None else np.asarray(arc_theta1, dtype=float)
    th2 = np.zeros(0) if arc_theta2 is None else np.asarray(arc_theta2, dtype=float)
    area, first1, polar1 = _fan(a, b, radius, th1, th2)
    mass = density.base * area
    first = density.base * first1
    polar = density.base * polar1
    if density.is_uniform or (len(a) == 0 and len(th1) == 0):
        return Moments(mass=float(mass), first=first, polar=float(polar), area=float(area))
    k = len(density.peaks)
    if k <= _BOUND_MIN_COMPONENTS:  # bounding costs more than it saves
        gm, gf, gp = _components(density, o, a, b, radius, th1, th2, None)
        return Moments(mass=float(mass + gm), first=first + gf, polar=float(polar + gp),
                       area=float(area))
    lo = np.minimum(a.min(0, initial=np.inf), b.min(0, initial=np.inf))
    hi = np.maximum(a.max(0, initial=-np.inf), b.max(0, initial=-np.inf))
    if len(th1):
        lo, hi = np.minimum(lo, -radius), np.maximum(hi, radius)
    rho2 = float(np.maximum(lo * lo, hi * hi).sum())
    bound = _box_mass(density, o, lo, hi)
    done = np.zeros(k, dtype=bool)
    # first pass: every component that may hold 1e-6 of the largest bound
    todo = bound > SKIP_TOLERANCE * max(mass, 1e-6 * bound.max()) / k
    while True:
        if todo.any():
            gm, gf, gp = _components(density, o, a, b, radius, th1, th2, np.flatnonzero(todo))
            mass, first, polar = mass + gm, first + gf, polar + gp
            done |= todo
        rest = bound[~done].sum()
        limit = SKIP_TOLERANCE * min(mass, polar / rho2 if rho2 > 0 else mass)
        if rest <= limit:
            break
        # second pass: each remaining component may take an equal share of the budget
        todo = ~done & (bound > limit / k)
        if not todo.any():
            todo = ~done & (bound > 0)
            if not todo.any():
                break
    return Moments(mass=float(mass), first=first, polar=float(polar), area=float(area))


def _components(density, o, a, b, r, th1, th2, which):
    """Green's-theorem moments of the components ``which`` (indices; None: all): shared
    nodes for the wide ones, windowed nodes of their own for narrow ones."""
    if which is None:  # all of them
        means, var, peaks = density.means - o, density.variances, density.peaks
    else:
        means = density.means[which] - o
        var = density.variances[which]
        peaks = density.peaks[which]
    sig = np.sqrt(var.min(1))
    d = b - a
    perimeter = float(np.hypot(d[:, 0], d[:, 1]).sum())
    if len(th1):
        perimeter += float(np.abs(th2 - th1).sum()) * r
    wide = _PANEL_SIGMAS * sig * _SHARED_PANELS >= perimeter
    mass, first, polar = 0.0, np.zeros(2), 0.0
    if wide.all():
        x, y, w = _nodes(a, b, r, th1, th2, _PANEL_SIGMAS * float(sig.min()))
        if len(x):
            mass, first, polar = _gaussian_green(x, y, w, means, var, peaks)
        return mass, first, polar
    if wide.any():
        x, y, w = _nodes(a, b, r, th1, th2, _PANEL_SIGMAS * float(sig[wide].min()))
        if len(x):
            mass, first, polar = _gaussian_green(x, y, w, means[wide], var[wide], peaks[wide])
    for j in np.flatnonzero(~wide):
        x, y, w = _nodes(a, b, r, th1, th2, _PANEL_SIGMAS * float(sig[j]),
                         window=(float(means[j, 1]), _WINDOW * float(np.sqrt(var[j, 1]))))
        if len(x):
            gm, gf, gp = _gaussian_green(x, y, w, means[j:j + 1], var[j:j + 1], peaks[j:j + 1])
            mass, first, polar = mass + gm, first + gf, polar + gp
    return mass, first, polar
