"""Reading scenario files: JSON -> pydantic model -> geometric checks -> Environment.

All failures become :class:`ScenarioError`, whose message is one line naming the file,
the field and the reason; the CLI prints it and exits with status 2.
"""

from __future__ import annotations

import json
import logging

from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from viscover.geometry import Density, Environment, build_environment

from .cliargs import UsageError, read_json
from .options import density_of, weighs_nothing
from viscover.geometry.checks import InputError, check_agents, check_delta, check_region
from viscover.protocol.scenario import Scenario

__all__ = ["ScenarioError", "Problem", "load_scenario", "parse_scenario", "prepare"]


class ScenarioError(UsageError):
    """A scenario that cannot be used; ``str()`` is a single line."""


@dataclass(frozen=True, eq=False)
class Problem:
    """A validated scenario with its prepared environment and density."""

    scenario: Scenario
    env: Environment
    density: Density

    @property
    def penalty(self) -> float:
        return self.scenario.penalty(self.env.scale)


#: a tolerance above this fraction of the map's size draws a warning at load
TOLERANCE_WARN = 0.01


def _loc(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("uniform", "gaussian_mixture", "function-after[_not_zero()]"):
            continue  # discriminator tags and validator names are not fields
        else:
            out += ("." if out else "") + str(part)
    return out or "scenario"


def _as_json(value) -> str:
    """A value as the file spelled it (true, "0.5"), for an error line."""
    try:
        return json.dumps(value)[:80]
    except (TypeError, ValueError):
        return repr(value)[:80]


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    field = _loc(err["loc"])
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown field (typo?)"
    elif err["type"] == "finite_number":
        msg = f"must be a finite number, got {err.get('input')!r}"
    elif err["type"] == "float_type":
        msg = f"must be a JSON number, got {_as_json(err.get('input'))}"
    elif err["type"] == "int_type":
        msg = f"must be a whole JSON number (no decimal point), got {_as_json(err.get('input'))}"
    msg = msg.removeprefix("Value error, ")
    return f"{field}: {msg}"


def parse_scenario(data, *, source: str = "scenario") -> Problem:
    """Validate a decoded JSON object and prepare it."""
    try:
        scn = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {_first_error(exc)}") from None
    return prepare(scn, source=source)


def prepare(scn: Scenario, *, source: str = "scenario") -> Problem:
    try:
        region = check_region(scn.boundary, scn.obstacles)
        check_delta(scn.delta, region)
        env = build_environment(region.exterior.coords, [h.coords for h in region.interiors],
                                delta=scn.delta, arc_segments=scn.arc_segments)
        check_agents(env, scn.agents)
        density = density_of(scn.density)
        if weighs_nothing(env, density):
            raise InputError("density", "its mass over Q_delta is 0: every component lies "
                                        "too far from the map to weigh")
    except InputError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    size = env.scale
    if scn.tolerance > TOLERANCE_WARN * size:
        # the tolerance is in the map's units: a small map with the default 1e-3 stops
        # at once (measured: a map 0.015 across "converged" at step 0)
        logging.getLogger("viscover").warning(
            "%s: tolerance %g is %.1f %% of the map's size (%.3g): a run stops as soon as "
            "every agent is that near its centroid; give a smaller \"tolerance\"",
            source, scn.tolerance, 100 * scn.tolerance / size, size)
    return Problem(scenario=scn, env=env, density=density)


def load_scenario(path) -> Problem:
    """Read, validate and prepare a scenario file (or a shipped scenario by name)."""
    from viscover.scenarios import resolve

    path = resolve(str(path))
    if path.is_dir():
        raise ScenarioError(f"{path}: cannot read: is a folder")
    try:  # not UTF-8, nested too deep, not JSON: one line each
        data = read_json(path)
    except UsageError as exc:
        raise ScenarioError(str(exc)) from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: scenario must be a JSON object")
    return parse_scenario(data, source=str(path))
