"""``viscover grad``: H_vis and, per agent, the exact and the approximate gradient.

The exact gradient is the total derivative of H_vis as the project computes it,
frontier terms (9b), (9c) included (:mod:`geometry.gradient`); the approximate one is
2 M_i (p_i - c_i) (eq. 10), what the control law follows. The angle between them is
"Assumption 1 in one number".
"""

from __future__ import annotations

import json
import math

import numpy as np

__all__ = ["add_commands", "cmd_grad", "grad_report"]


def _num(x: float):
    """NaN has no JSON spelling: null."""
    return None if not math.isfinite(x) else float(x)


def grad_report(pb, positions) -> dict:
    """Everything ``viscover grad`` prints, as a JSON-ready dict (agent order)."""
    from viscover.geometry.gradient import (all_cells, gradient_angles, gradient_terms,
                                            mean_angle_deg, objective)

    scn = pb.scenario
    pos = np.asarray(positions, dtype=float)
    cells = all_cells(pb.env, pos, density=pb.density, sensing_range=scn.sensing_range)
    terms = gradient_terms(pb.env, pos, density=pb.density, penalty=pb.penalty, cells=cells)
    exact = np.array([t.total for t in terms])
    approx = np.array([t.cell for t in terms])
    ang = gradient_angles(exact, approx)
    return {
        "scenario": scn.name,
        "H_vis": objective(pb.env, pos, density=pb.density, penalty=pb.penalty, cells=cells),
        "penalty_D": pb.penalty,
        "sensing_range": scn.sensing_range,
        "positions": pos.tolist(),
        "gradient": exact.tolist(),
        "approx_gradient": approx.tolist(),
        "angle_deg": [_num(a) for a in ang],
        "mean_angle_deg": _num(mean_angle_deg(exact, approx)),
        "terms": {name: [getattr(t, name).tolist() for t in terms]
                  for name in ("cell", "frontier", "arcs", "neighbors")},
    }


def _vec(v) -> str:
    return f"({v[0]:12.5g}, {v[1]:12.5g})"


def cmd_grad(args) -> int:
    from viscover.tools.inputs import load_positions as _positions, load_problem as _load

    pb = _load(args.scenario)
    pos = (_positions(args.positions, pb) if args.positions
           else np.asarray(pb.scenario.agents, dtype=float))
    rep = grad_report(pb, pos)
    if args.json:
        print(json.dumps(rep, indent=1))
        return 0
    r = rep["sensing_range"]
    print(f"{rep['scenario']}: H_vis = {rep['H_vis']:.10g}  (D = {rep['penalty_D']:.6g}, "
          f"range {'unlimited' if r is None else f'{r:g}'})")
    width = len(_vec((0.0, 0.0)))
    print(f"{'id':>3}  {'exact dH/dp':^{width}}  {'approx 2M(p-c)':^{width}}  {'angle':>7}")
    for i, (g, a, ang) in enumerate(zip(rep["gradient"], rep["approx_gradient"],
                                        rep["angle_deg"])):
        shown = "    n/a" if ang is None else f"{ang:6.2f}°"
        print(f"{i:>3}  {_vec(g)}  {_vec(a)}  {shown}")
    m = rep["mean_angle_deg"]
    print(f"mean angle {'n/a' if m is None else f'{m:.2f}°'}")
    return 0


def add_commands(sub) -> None:
    g = sub.add_parser(
        "grad", help="H_vis, and per agent the exact and the approximate gradient",
        description="H_vis (eq. 7/13) and per agent dH_vis/dp_i with the frontier terms "
                    "(9b), (9c), next to the approximate gradient 2 M_i (p_i - c_i) of eq. 10 "
                    "and the angle between them, at the scenario's agents (or POS.json).")
    g.add_argument("scenario", help="scenario JSON file (or a shipped scenario's name)")
    g.add_argument("--positions", metavar="POS.json",
                   help="JSON list of [x, y], one per agent (default: the scenario's agents)")
    g.add_argument("--json", action="store_true",
                   help='print {"H_vis", "gradient", "approx_gradient", "angle_deg", ...}')
    g.set_defaults(func=cmd_grad)
