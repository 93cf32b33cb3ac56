"""Run options that both daemons, the launcher and the in-memory transport parse the same way.

One format per option, parsed once, here:

* ``--spawn TICK:X,Y``: an agent that joins at tick TICK at (X, Y). Spawned agents get the
  ids after the scenario's, in the order given.
* ``--retire TICK:ID``: agent ID leaves cleanly at tick TICK.
* ``--density-schedule FILE``: ``{"changes": [{"tick": T, "density": {...}}, ...]}``.
* a density in the scenario format becomes a :class:`geometry.Density` through
  :func:`density_from_spec` only.

Every parser raises :class:`OptionError` (a ``ValueError``) whose message is one line
naming the option and the problem; the CLIs print it and exit with status 2.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

from pydantic import TypeAdapter, ValidationError

from .cliargs import UsageError, read_json

from viscover.geometry import Density
from viscover.protocol.scenario import (DensitySchedule, DensitySpec, GaussianMixtureDensity,
                                        UniformDensity)

__all__ = ["Mode", "Comm", "MapMode", "OptionError", "Spawn", "Retire", "parse_spawn", "parse_retire", "parse_spawns",
           "parse_retires", "load_density_schedule", "density_from_spec", "density_of",
           "weighs_nothing",
           "check_spawns", "check_retires"]


class OptionError(UsageError):
    """A command-line option that cannot be used; ``str()`` is one line."""


class Mode(str, enum.Enum):
    """How a run advances: ``lockstep`` (a tick barrier, deterministic) or ``realtime``
    (free-running loops in wall-clock time)."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class Comm(str, enum.Enum):
    """Whom an agent tells its position: ``neighbors`` (only who needs it, the paper's
    point) or ``broadcast`` (everyone: the baseline)."""

    NEIGHBORS = "neighbors"
    BROADCAST = "broadcast"


class MapMode(str, enum.Enum):
    """``known``: agents load the scenario's map; ``sensed``: they see only the scans
    worldsim sends them (map-free, uniform density only)."""

    KNOWN = "known"
    SENSED = "sensed"


@dataclass(frozen=True)
class Spawn:
    """An agent that joins at ``tick`` at ``position``."""

    tick: int
    position: tuple[float, float]


@dataclass(frozen=True)
class Retire:
    """Agent ``agent`` leaves at ``tick``."""

    tick: int
    agent: int


def _finite(x: float) -> bool:
    return x == x and abs(x) != float("inf")


def parse_spawn(text: str) -> Spawn:
    """``TICK:X,Y`` -> Spawn."""
    try:
        tick_s, xy = text.split(":")
        x_s, y_s = xy.split(",")
        tick, x, y = int(tick_s), float(x_s), float(y_s)
    except ValueError:
        raise OptionError(f"--spawn: expected TICK:X,Y, got {text!r}") from None
    if tick < 0:
        raise OptionError(f"--spawn {text}: TICK must be >= 0")
    if not (_finite(x) and _finite(y)):
        raise OptionError(f"--spawn {text}: X and Y must be finite numbers")
    return Spawn(tick, (x, y))


def parse_retire(text: str) -> Retire:
    """``TICK:ID`` -> Retire."""
    try:
        tick_s, ident_s = text.split(":")
        tick, ident = int(tick_s), int(ident_s)
    except ValueError:
        raise OptionError(f"--retire: expected TICK:ID, got {text!r}") from None
    if tick < 0 or ident < 0:
        raise OptionError(f"--retire {text}: TICK and ID must be >= 0")
    return Retire(tick, ident)


def parse_spawns(items) -> list[Spawn]:
    return [parse_spawn(s) for s in items or []]


def parse_retires(items) -> list[Retire]:
    return [parse_retire(s) for s in items or []]


def check_spawns(env, spawns: list[Spawn], *, agents=(), steps: int | None = None) -> None:
    """Every spawn position inside Q_delta (named, with its distance); with ``agents``
    (the scenario's starts), none at tick 0 on a start or on another spawn of tick 0
    (two agents on one point would share one cell for good, as the scenario refuses);
    with ``steps``, no spawn after the run's last tick (it would never join)."""
    import numpy as np

    from viscover.geometry.checks import InputError, check_agents
    from viscover.geometry.local import coincident_radius

    def spec(s):
        return f"--spawn {s.tick}:{s.position[0]!r},{s.position[1]!r}"

    for s in spawns:
        try:
            check_agents(env, [s.position], name="the point")
        except InputError as exc:
            raise OptionError(f"{spec(s)}: {exc.reason}") from None
        if steps is not None and s.tick > steps:
            raise OptionError(f"{spec(s)}: tick {s.tick} is after the run's last tick ({steps}): "
                              "the agent would never join")
    same = coincident_radius(env.free.bounds)
    taken = [(f"agent {i}'s start", np.asarray(p, float)) for i, p in enumerate(agents)]
    for s in spawns:
        if s.tick != 0:
            continue
        p = np.asarray(s.position, float)
        for what, q in taken:
            if float(np.hypot(*(p - q))) <= same:
                raise OptionError(f"{spec(s)}: on {what}: the two would share one cell")
        taken.append(("another spawn of tick 0", p))


def check_retires(retires: list[Retire], n_agents: int, *,
                  joins: dict[int, int] | None = None, steps: int | None = None) -> None:
    """Every retired id is an agent of the run (the scenario's or a spawned one), retired
    once, and after it joined (``joins``: spawned id -> the tick it joins at); with
    ``steps``, not after the run's last tick (it would never retire)."""
    seen = set()
    for r in retires:
        if steps is not None and r.tick > steps:
            raise OptionError(f"--retire {r.tick}:{r.agent}: tick {r.tick} is after the run's "
                              f"last tick ({steps}): the agent would never retire")
        if r.agent >= n_agents:
            raise OptionError(f"--retire {r.tick}:{r.agent}: no agent {r.agent} in this run "
                              f"(ids 0..{n_agents - 1})")
        if r.agent in seen:
            raise OptionError(f"--retire {r.tick}:{r.agent}: agent {r.agent} is retired twice")
        seen.add(r.agent)
        joined = (joins or {}).get(r.agent)
        if joined is not None and r.tick <= joined:
            raise OptionError(f"--retire {r.tick}:{r.agent}: agent {r.agent} joins at tick "
                              f"{joined} (its --spawn); retire it after that")


def load_density_schedule(path, *, env=None, steps: int | None = None) -> DensitySchedule:
    """Read and validate a density schedule file (the same JSON rules as a scenario's:
    ``cliargs.read_json``). With ``env`` (the run's Environment) a change whose density
    weighs nothing on Q_delta is refused too, as a scenario's is; with ``steps``, a
    change after the run's last tick (it would never happen)."""
    try:
        data = read_json(path)
    except UsageError as exc:
        raise OptionError(str(exc)) from None
    try:
        schedule = DensitySchedule.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"]) or "schedule"
        raise OptionError(f"{path}: {loc}: {err['msg']}") from None
    for k, change in enumerate(schedule.changes):
        if steps is not None and change.tick > steps:
            raise OptionError(f"{path}: changes.{k}.tick: {change.tick} is after the run's last "
                              f"tick ({steps}): the change would never happen")
    if env is not None:
        for k, change in enumerate(schedule.changes):
            if weighs_nothing(env, density_of(change.density)):
                raise OptionError(f"{path}: changes.{k}.density: its mass over Q_delta is 0: "
                                  "every component lies too far from the map to weigh")
    return schedule


def weighs_nothing(env, density: Density) -> bool:
    """True for a density that is 0 on all of Q_delta: a mixture without a base whose
    peaks lie so far from the map that phi underflows there (every cell would weigh
    nothing and a run "converge" at once). Computed only for such mixtures."""
    if density.is_uniform or density.base != 0:
        return False
    from viscover.geometry.objective import free_space_mass

    return not free_space_mass(env, density) > 0


_SPEC = TypeAdapter(DensitySpec)


def density_of(spec: UniformDensity | GaussianMixtureDensity) -> Density:
    """The geometry core's Density for a validated density spec."""
    if isinstance(spec, UniformDensity):
        return Density.uniform()
    return Density.gaussian_mixture(spec.base, [(c.mean, c.variance, c.peak)
                                                for c in spec.components])


def density_from_spec(spec: dict) -> Density:
    """A density in the scenario format (a dict, e.g. from the wire) -> Density.

    Raises OptionError with the first validation problem."""
    try:
        d = _SPEC.validate_python(spec)
    except ValidationError as exc:
        raise OptionError(str(exc.errors()[0]["msg"])) from None
    return density_of(d)
