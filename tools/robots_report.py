"""The robots section of a report: markdown tables from ``benchmarks.bench_robots``.

``render(results) -> str`` turns the dict that ``bench_robots`` writes (``robots.json``)
into the four tables (dynamics, contacts, noise, loss). ``clearance_columns(run)`` gives
a recorded run's robot-robot clearance (for a per-run table such as ``viscover paper``'s).
Both are pure: no runs, no I/O.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

__all__ = ["render", "clearance_columns", "dynamics_table", "contacts_table", "noise_table",
           "loss_table"]


def _f(x, nd=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{nd}g}"
    return str(x)


def clearance_columns(run) -> dict:
    """min_separation, contacts, barrier_acts of a recorded run (``tools.analysis.Run``)."""
    from viscover.tools.analysis import clearance

    return clearance(run)


def dynamics_table(rows) -> list[str]:
    models = list(dict.fromkeys(r["model"] for r in rows))
    by = {(r["scene"], r["model"]): r for r in rows}
    out = ["| scene | " + " | ".join(models) + " |", "|---|" + "---|" * len(models)]
    for scene in dict.fromkeys(r["scene"] for r in rows):
        cells = []
        for mdl in models:
            r = by.get((scene, mdl))
            if r is None:
                cells.append("–")
                continue
            mark = "" if r["converged"] else " (not converged)"
            cells.append(f"{r['ticks']}{mark}, H {r['H_vis']:.4g}, viol {r['violations']}")
        out.append(f"| {scene} | " + " | ".join(cells) + " |")
    return out


def contacts_table(rows) -> list[str]:
    out = ["| scene | agents | safety | runs with a contact | contact pair-ticks (mean) | "
           "least distance (min) | barrier corrections (mean) | ticks (mean) | converged | "
           "final H_vis (mean) | Q_delta violations |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    groups = defaultdict(list)
    for r in rows:
        groups[(r["scene"], r["agents"], r["safety"])].append(r)
    for (scene, n, safety), rs in groups.items():
        out.append(
            f"| {scene} | {n} | {safety} | {sum(r['touched'] for r in rs)}/{len(rs)} | "
            f"{np.mean([r['contacts'] for r in rs]):.1f} | "
            f"{min(r['min_separation'] for r in rs):.3f} | "
            f"{np.mean([r['barrier_acts'] for r in rs]):.1f} | "
            f"{np.mean([r['ticks'] for r in rs]):.0f} | "
            f"{sum(r['converged'] for r in rs)}/{len(rs)} | "
            f"{np.mean([r['H_vis'] for r in rs]):.4g} | {sum(r['violations'] for r in rs)} |")
    return out


def noise_table(rows) -> list[str]:
    out = ["| scene | sigma | delta' - delta | robots starting outside Q_delta' (they never move) | "
           "ticks until true max\\|c − p\\| < 0.02 (mean) | "
           "true max\\|c − p\\|, last 50 ticks (mean) | final H_vis (mean) | least clearance | "
           "Q_delta violations (true positions) |", "|---|---|---|---|---|---|---|---|---|"]
    groups = defaultdict(list)
    for r in rows:
        groups[(r["scene"], r["sigma"], r["margin"] > 0)].append(r)
    for (scene, sigma, margin), rs in sorted(groups.items()):
        settle = [r["ticks_to_0.02"] for r in rs]
        st = "never" if all(s is None for s in settle) else \
            f"{np.mean([s for s in settle if s is not None]):.0f}" + \
            ("" if all(s is not None for s in settle) else
             f" ({sum(s is None for s in settle)} never)")
        out.append(f"| {scene} | {sigma:g} | {_f(float(np.mean([r['margin'] for r in rs])))} | "
                   f"{max(r.get('starts_outside', 0) for r in rs)} | {st} | {np.mean([r['late_error'] for r in rs]):.3g} | "
                   f"{np.mean([r['H_vis'] for r in rs]):.4g} | "
                   f"{min(r['min_clearance'] for r in rs):.4f} | "
                   f"{sum(r['violations'] for r in rs)} |")
    return out


def loss_table(rows) -> list[str]:
    out = ["| scene | after a loss | p | ticks | converged | largest deviation from the lossless run | "
           "uncertified cells / agent-tick | uncertified commands / agent-tick | held | "
           "shortened | timeouts / agent-tick | queries / agent-tick | virtual s / tick | "
           "final true max\\|c − p\\| |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(
            f"| {r['scene']} | {r['policy']} | {r['loss']:g} | {r['ticks']} | "
            f"{_f(r['converged'])} | {_dev(r)} | {r['uncertified_cells']:.3f} | "
            f"{r['uncertified_commands']:.3f} | {r['held']} | {r['shrunk']} | "
            f"{r['timeouts']:.3f} | {r['queries_per_agent_tick']:.2f} | "
            f"{r['virtual_s_per_tick']:.3f} | {r['final_error']:.3g} |")
    return out


def _dev(r) -> str:
    d = r.get("deviation_from_lossless")
    if d is None:
        return _f(r.get("same_as_lossless"))
    if d == 0:
        return "0 (equal)"
    return "ended at another tick" if not math.isfinite(d) else f"{d:.2g}"


#: The sections of ``render``: (key in robots.json, heading, what the rows are, table).
_SECTIONS = (
    ("dynamics", "Speed limit and unicycles: ticks to converge",
     "In-process (equal to the lockstep runtime), each scene's own start. The "
     "unicycle's agents plan in Q_(delta+l) (l = 0.05), so their axle centres "
     "keep delta; H_vis is the paper's (true delta) at the controlled points.",
     dynamics_table),
    ("contacts", "Robot-robot contacts (R = delta), random starts",
     "Seeded random starts, uniform in Q_delta and at least 2R apart; point "
     "robots; without and with the barrier certificate (gain 0.5).", contacts_table),
    ("noise", "Position noise",
     "Each robot's own estimate is the truth + N(0, sigma^2 I); it computes its "
     "cell from it and sends it to the others. delta' - delta > 0: the agents "
     "contract by delta' = delta + sigma sqrt(2 ln(N T / 1e-3)).", noise_table),
    ("loss", "A lossy network (memory transport, lockstep)",
     "Each position message between agents is lost with probability p (seeded); "
     "a receiver waits one control period (dt) for it. *query*: it then asks who "
     "is there (discovery is reliable); *justified*: it moves only as far as its "
     "certified knowledge justifies; *broadcast, hold*: the baseline without "
     "discovery holds still.", loss_table),
)


def render(results: dict) -> str:
    """The robots section as markdown (headings at level 2)."""
    lines = ["## From points to robots", ""]
    for key, heading, intro, table in _SECTIONS:
        if results.get(key):
            lines += [f"### {heading}", "", intro, ""]
            lines += table(results[key]) + [""]
    return "\n".join(lines) + "\n"
