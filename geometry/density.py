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
  Gauss-Legendre panels no longer than the component's smallest standard deviation, which
  converges to ~1e-14 relative, far below the 1e-9 required. F is taken relative to the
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
    area = 0.5 * c.sum()
    mx = (c * (a[:, 0] + b[:, 0])).sum() / 6.0
    my = (c * (a[:, 1] + b[:, 1])).sum() / 6.0
    polar = (c * ((a * a).sum(1) + (a * b).sum(1) + (b * b).sum(1))).sum() / 12.0
    if len(th1):
        dth = th2 - th1
        area += 0.5 * r * r * dth.sum()
        mx += r ** 3 / 3.0 * (np.sin(th2) - np.sin(th1)).sum()
        my += r ** 3 / 3.0 * (np.cos(th1) - np.cos(th2)).sum()
        polar += 0.25 * r ** 4 * dth.sum()
    return area, np.array([mx, my]), polar


def _nodes(a, b, r, th1, th2, h_panel, window=None):
    """Gauss-Legendre nodes (x, y, w*dy/ds) on all boundary pieces.

    Panels are at most ``h_panel`` long. With ``window = (my, half_width)`` the straight
    pieces are only sampled where |y - my| <= half_width: outside, the component's
    factor exp(-(y-my)^2/2vy) is exactly zero in double precision, so narrow Gaussians
    on long walls cost panels only where they matter.
    """
    xs, ys, ws = [], [], []
    if len(a):
        d = b - a
        length = np.hypot(d[:, 0], d[:, 1])
        s0 = np.zeros(len(a))
        s1 = np.ones(len(a))
        if window is not None:
            my, half = window
            with np.errstate(divide="ignore", invalid="ignore"):
                lo = (my - half - a[:, 1]) / d[:, 1]
                hi = (my + half - a[:, 1]) / d[:, 1]
            flat = d[:, 1] == 0
            inside_flat = np.abs(a[:, 1] - my) <= half
            s0 = np.where(flat, np.where(inside_flat, 0.0, 1.0), np.clip(np.minimum(lo, hi), 0, 1))
            s1 = np.where(flat, np.where(inside_flat, 1.0, 1.0), np.clip(np.maximum(lo, hi), 0, 1))
        span = s1 - s0
        keep = span > 0
        a, d, length, s0, span = a[keep], d[keep], length[keep], s0[keep], span[keep]
        npan = np.clip(np.ceil(span * length / h_panel), 1, _MAX_PANELS).astype(int)
        seg = np.repeat(np.arange(len(a)), npan)
        rep = np.repeat(npan, npan)
        start = s0[seg] + span[seg] * np.concatenate([np.arange(n) for n in npan] or [[]]) / rep
        width = span[seg] / rep
        s = start[:, None] + width[:, None] * _GL_S[None, :]
        xs.append((a[seg, 0][:, None] + s * d[seg, 0][:, None]).ravel())
        ys.append((a[seg, 1][:, None] + s * d[seg, 1][:, None]).ravel())
        ws.append((width[:, None] * _GL_W[None, :] * d[seg, 1][:, None]).ravel())
    if len(th1):
        dth = th2 - th1
        npan = np.clip(np.ceil(np.abs(dth) * r / h_panel), 1, _MAX_PANELS).astype(int)
        arc = np.repeat(np.arange(len(th1)), npan)
        start = np.concatenate([np.arange(n) for n in npan]) / np.repeat(npan, npan)
        width = 1.0 / np.repeat(npan, npan)
        th = th1[arc][:, None] + (start[:, None] + width[:, None] * _GL_S[None, :]) * dth[arc][:, None]
        xs.append((r * np.cos(th)).ravel())
        ys.append((r * np.sin(th)).ravel())
        # dy = r cos(theta) dtheta, dtheta = dth * ds
        ws.append((width[:, None] * _GL_W[None, :] * dth[arc][:, None] * r * np.cos(th)).ravel())
    if not xs:
        z = np.zeros(0)
        return z, z, z
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)


def _gaussian_green(x, y, w, mean, var, peak):
    """oint F dy for mass, first moments and polar moment of one Gaussian component."""
    from scipy.special import erfc  # lazy: 20 MB of RSS that uniform-density agents never need

    mx, my = mean
    vx, vy = var
    sx = math.sqrt(2.0 * vx)
    z = (x - mx) / sx
    side = 1.0 if float(np.mean(x)) >= mx else -1.0
    # E0 = int_{+-inf}^{x} exp(-(s-mx)^2/(2vx)) ds, anchored on the region's side
    if side > 0:
        e0 = -math.sqrt(math.pi * vx / 2.0) * erfc(z)
    else:
        e0 = math.sqrt(math.pi * vx / 2.0) * erfc(-z)
    ex = np.exp(-z * z)
    e1 = mx * e0 - vx * ex
    e2 = (vx + mx * mx) * e0 - vx * (x + mx) * ex
    gy = peak * np.exp(-((y - my) ** 2) / (2.0 * vy))
    mass = float(np.dot(w, gy * e0))
    fx = float(np.dot(w, gy * e1))
    fy = float(np.dot(w, y * gy * e0))
    polar = float(np.dot(w, gy * (e2 + y * y * e0)))
    return mass, np.array([fx, fy]), polar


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
    if not density.is_uniform:
        for m, v, h in zip(density.means, density.variances, density.peaks):
            sig = float(np.sqrt(min(v)))
            x, y, w = _nodes(a, b, radius, th1, th2, sig,
                             window=(float(m[1] - o[1]), _WINDOW * float(np.sqrt(v[1]))))
            if len(x) == 0:
                continue
            gm, gf, gp = _gaussian_green(x, y, w, m - o, v, h)
            mass += gm
            first = first + gf
            polar += gp
    return Moments(mass=float(mass), first=first, polar=float(polar), area=float(area))
