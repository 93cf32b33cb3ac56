"""The scenario file format (JSON), as pydantic v2 models.

This module checks everything that can be checked without geometry: types, unknown
fields (typos), finiteness, signs, ring sizes, coincident agents. The geometric checks
(self-intersections, obstacles outside or overlapping, agents outside Q_delta) need
shapely and live in :mod:`geometry.checks`; :func:`viscover.control.problem.load_scenario` runs
both and turns the first failure into one line naming the field.

Example::

    {
      "name": "scene_b",
      "boundary": [[0,0],[15,0],[15,10],[0,10]],
      "obstacles": [[[3,2],[5,2],[5,6],[3,6]]],
      "delta": 0.15,
      "sensing_range": null,
      "density": {"kind": "uniform"},
      "agents": [[1,1],[6,8],[12,3],[8,5]],
      "gain": 1.0,
      "dt": 0.1,
      "penalty_D": null
    }
"""

from __future__ import annotations

from typing import Annotated, Literal, Union

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, Strict, field_validator, model_validator

__all__ = [
    "Scenario", "DensityChange", "DensitySchedule", "UniformDensity", "GaussianMixtureDensity", "GaussianComponent",
    "DensitySpec", "Point", "Real", "Count",
]

_STRICT = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

#: numbers as JSON numbers: "0.1" or true for a length is a mistake, not 0.1 or 1.0
#: (an integer is a fine real; a real is no count)
Real = Annotated[float, Strict()]
Count = Annotated[int, Strict()]
Point = tuple[Real, Real]


#: The largest density value a scenario may ask for: phi times a cell's area and its
#: squared extent must stay finite (coordinates are at most 1e12).
MAX_DENSITY = 1e100
#: The largest penalty distance D: D^2 times the mass of what no agent covers (area <=
#: 1e24, density <= 1e100) must stay finite in H_vis.
MAX_PENALTY = 1e80


#: Bidirectional overrides and isolates: printed, they reorder the text around them.
_BIDI = frozenset("\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")


def _printable(v: str) -> str:
    """No control characters (a newline or an escape sequence in a name printed by every
    command could forge a line or recolour the terminal) and no bidi overrides."""
    import unicodedata

    for k, ch in enumerate(v):
        if unicodedata.category(ch) == "Cc" or ch in _BIDI:
            raise ValueError(f"character {k} ({ch!r}) is a control or bidi-override character; names are "
                             "printed as they are")
    return v


def _not_huge(v: float) -> float:
    if v > MAX_DENSITY:
        raise ValueError(f"must be at most 1e100 ({v:g} would overflow the cell's moments)")
    return v


class UniformDensity(BaseModel):
    """phi(q) = 1 everywhere."""

    model_config = _STRICT
    kind: Literal["uniform"] = "uniform"


class GaussianComponent(BaseModel):
    """peak * exp(-((x-mx)^2/sx2 + (y-my)^2/sy2)/2)."""

    model_config = _STRICT
    mean: Point
    variance: tuple[Annotated[Real, Field(gt=0)], Annotated[Real, Field(gt=0)]]
    peak: Annotated[Real, Field(ge=0, description="height; negative would allow phi < 0, and "
                                                   "one above 1e100 would overflow the cell's "
                                                   "moments"), AfterValidator(_not_huge)]


class GaussianMixtureDensity(BaseModel):
    """phi(q) = base + sum of Gaussian bumps; base and peaks >= 0 so phi >= 0."""

    model_config = _STRICT
    kind: Literal["gaussian_mixture"]
    base: Annotated[Real, Field(ge=0), AfterValidator(_not_huge)] = 0.0
    components: list[GaussianComponent] = Field(default_factory=list)

    @model_validator(mode="after")
    def _not_zero(self):
        if self.base == 0 and all(c.peak == 0 for c in self.components):
            raise ValueError("density is zero everywhere (base 0 and no positive peak)")
        return self


DensitySpec = Annotated[Union[UniformDensity, GaussianMixtureDensity],
                        Field(discriminator="kind")]


class Scenario(BaseModel):
    """A coverage problem: environment, density, agents and controller parameters."""

    model_config = _STRICT

    name: Annotated[str, Field(min_length=1, max_length=200), AfterValidator(_printable)]
    boundary: Annotated[list[Point], Field(min_length=3)]
    obstacles: list[Annotated[list[Point], Field(min_length=3)]] = Field(default_factory=list)
    delta: Annotated[Real, Field(gt=0, description="clearance delta of Q_delta")]
    sensing_range: Annotated[Real, Field(gt=0)] | None = None
    density: DensitySpec = Field(default_factory=UniformDensity)
    agents: Annotated[list[Point], Field(min_length=1)]
    gain: Annotated[Real, Field(gt=0, description="k of u = k (c - p)")] = 1.0
    dt: Annotated[Real, Field(gt=0, description="integration step, seconds")] = 0.1
    penalty_D: Annotated[Real, Field(gt=0)] | None = None
    arc_segments: Annotated[Count, Field(ge=1, le=64,
                            description="segments per quarter circle on Q_delta's arcs; "
                                        "the walls are offset by delta / cos(pi / (4 "
                                        "arc_segments)) so that no chord cuts into delta "
                                        "(8: 1.0048 delta; 1: 1.41 delta)")] = 8
    tolerance: Annotated[Real, Field(gt=0, description="convergence: max |c - p|")] = 1e-3
    max_steps: Annotated[Count, Field(ge=1)] = 1000

    @field_validator("penalty_D")
    @classmethod
    def _finite_penalty(cls, d):
        if d is not None and d > MAX_PENALTY:
            raise ValueError(f"at most {MAX_PENALTY:g} (D^2 times an uncovered mass must stay "
                             f"finite in H_vis), got {d:g}")
        return d

    @field_validator("agents")
    @classmethod
    def _distinct(cls, agents):
        seen: dict[tuple[float, float], int] = {}
        for i, a in enumerate(agents):
            if a in seen:
                raise ValueError(f"agents {seen[a]} and {i} are at the same point {list(a)}")
            seen[a] = i
        return agents

    def penalty(self, bbox_diagonal: float) -> float:
        """D of eq. (6)/(7): given, else r when range-limited, else Q's bbox diagonal."""
        if self.penalty_D is not None:
            return self.penalty_D
        if self.sensing_range is not None:
            return self.sensing_range
        return bbox_diagonal

    def density_components(self):
        """(base, [(mean, variance, peak), ...]) for the geometry core."""
        if isinstance(self.density, UniformDensity):
            return 1.0, []
        return self.density.base, [(c.mean, c.variance, c.peak) for c in self.density.components]


class DensityChange(BaseModel):
    """From ``tick`` on, phi is ``density`` (scenario format)."""

    model_config = _STRICT
    tick: Annotated[Count, Field(ge=0)]
    density: DensitySpec


class DensitySchedule(BaseModel):
    """A list of density changes, applied by worldsim at their ticks (``--density-schedule``)."""

    model_config = _STRICT
    changes: Annotated[list[DensityChange], Field(min_length=1)]

    @field_validator("changes")
    @classmethod
    def _sorted(cls, changes):
        ticks = [c.tick for c in changes]
        if ticks != sorted(ticks) or len(set(ticks)) != len(ticks):
            raise ValueError("ticks must be strictly increasing")
        return changes
