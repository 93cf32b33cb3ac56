"""What the CLI's commands read: a scenario, a positions file. Errors are one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["load_problem", "load_positions"]


def load_problem(path):
    """A scenario file (or a shipped scenario's name) as a prepared Problem."""
    from viscover.control.problem import load_scenario

    return load_scenario(path)


def load_positions(path, problem):
    """A JSON list of [x, y], one per agent, all inside Q_delta and distinct."""
    from viscover.geometry.checks import InputError, check_agents
    from viscover.tools.fileio import CliError

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise CliError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise CliError(f"{path}: not valid JSON: {exc}") from None
    try:
        pos = np.asarray(data, dtype=float)
    except (TypeError, ValueError):
        raise CliError(f"{path}: positions must be a JSON list of [x, y]") from None
    if pos.ndim != 2 or pos.shape[1] != 2 or len(pos) == 0:
        raise CliError(f"{path}: positions must be a non-empty JSON list of [x, y]")
    if not np.all(np.isfinite(pos)):
        i = int(np.flatnonzero(~np.all(np.isfinite(pos), axis=1))[0])
        raise CliError(f"{path}: positions[{i}]: must be finite numbers")
    uniq, inv, counts = np.unique(pos, axis=0, return_inverse=True, return_counts=True)
    if (counts > 1).any():
        dup = np.flatnonzero(counts[inv.ravel()] > 1)[:2]
        raise CliError(f"{path}: positions[{dup[1]}]: same point as positions[{dup[0]}]")
    try:
        check_agents(problem.env, pos)
    except InputError as exc:
        raise CliError(f"{path}: {str(exc).replace('agents[', 'positions[')}") from None
    return pos
