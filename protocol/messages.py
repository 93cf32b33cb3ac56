"""Wire messages (JSON over zenoh), as pydantic v2 models.

Every message has a ``kind`` tag and the protocol version ``v``. Incoming messages are
validated strictly (``extra="forbid"``, finite numbers only, bounded sizes) by
:func:`decode`; anything else is dropped and counted by the receiver, never trusted.
Timestamps ``stamp_ns`` are the sender's wall clock, nanoseconds since the Unix epoch
(they become the MCAP ``publish_time``).

This module imports only pydantic.
"""

from __future__ import annotations

from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

__all__ = [
    "Scan", "PROTOCOL_VERSION", "MAX_PAYLOAD", "State", "Position", "Command", "Stats", "Discover",
    "Found", "DiscoveryRecord", "World", "TickSummary", "DensityUpdate", "Frontier", "View",
    "Message", "decode",
    "encode", "DecodeError", "MODELS",
]

PROTOCOL_VERSION = 1
#: Payloads larger than this are dropped before parsing (bytes). A visibility polygon
#: (``View``, the lu controller) may be larger: VIEW_PAYLOAD.
MAX_PAYLOAD = 64 * 1024
VIEW_PAYLOAD = 1024 * 1024

_WIRE = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

AgentId = Annotated[int, Field(ge=0, lt=1_000_000)]
Tick = Annotated[int, Field(ge=0, lt=10**12)]
Coord = Annotated[float, Field(ge=-1e9, le=1e9)]
Vec2 = tuple[Coord, Coord]
Radius = Annotated[float, Field(ge=0, le=1e9)]
Stamp = Annotated[int, Field(ge=0)]
Listen = Annotated[list[Radius], Field(min_length=1, max_length=64)]


class _Msg(BaseModel):
    model_config = _WIRE
    v: Literal[1] = PROTOCOL_VERSION
    stamp_ns: Stamp = 0


class Scan(BaseModel):
    """The sensor's view from the agent: the visibility polygon of Q, edge k from vertex k
    to k+1 marked ``obstacle`` (on a wall) or not (a window onto unseen space)."""

    model_config = _WIRE
    vertices: Annotated[list[Vec2], Field(min_length=1, max_length=20_000)]
    obstacle: Annotated[list[bool], Field(min_length=1, max_length=20_000)]
    max_range: Radius | None = Field(default=None, description="the sensor's range, if limited")

    @model_validator(mode="after")
    def _same_length(self):
        if len(self.vertices) != len(self.obstacle):
            raise ValueError("vertices and obstacle flags differ in length")
        return self


class State(_Msg):
    """worldsim -> agent: the agent's position at ``tick`` (lockstep: start of the tick).

    ``max_step`` is the largest displacement of any agent from tick-1 to tick: a bound on
    how far an unknown agent can have come closer, which lets agents certify their cells
    without asking anybody (a physical robot would use its fleet's speed limit * dt).
    """

    kind: Literal["state"] = "state"
    agent: AgentId
    tick: Tick
    position: Vec2
    max_step: Radius = 0.0
    epoch: Annotated[int, Field(ge=0, description="agents (re)joined since the start; a change "
                                "means someone may have appeared from nowhere")] = 0
    density: dict | None = Field(default=None, description="a new density (scenario format), "
                                 "sent with the first state after each change")
    scan: Scan | None = Field(default=None, description="sensed mode: what the agent sees")
    heading: Annotated[float, Field(ge=-7.0, le=7.0)] | None = Field(
        default=None, description="a unicycle's heading theta (rad); ``position`` is then its "
        "axle centre and the agent controls the point l ahead of it")


class Position(_Msg):
    """agent -> agent: the sender's position at ``tick``.

    ``listen`` is the sender's announcement: the support function of its last cell,
    sampled at 16 equally spaced directions (see agentd.knowledge, which also says how a
    pair decides from both announcements whether to exchange at the next tick).
    """

    kind: Literal["pos"] = "pos"
    sender: AgentId
    tick: Tick
    position: Vec2
    listen: Listen


class Command(_Msg):
    """agent -> worldsim: velocity u = k (c - p) (step-limited to the cell) for ``tick``."""

    kind: Literal["cmd"] = "cmd"
    sender: AgentId
    tick: Tick
    velocity: Vec2
    centroid: Vec2
    position: Vec2
    mass: Annotated[float, Field(ge=0)]
    rho: Radius
    certified: bool
    known: Annotated[list[AgentId], Field(max_length=4096)] = Field(default_factory=list)
    neighbors: Annotated[list[AgentId], Field(max_length=4096)] = Field(default_factory=list)
    cell: Annotated[list[Vec2], Field(max_length=4096,
                    description="outline of the agent's own VLVC, for viewers")] = Field(
        default_factory=list)


class PeerCount(BaseModel):
    model_config = _WIRE
    sent_msgs: int = 0
    sent_bytes: int = 0
    recv_msgs: int = 0
    recv_bytes: int = 0


class Stats(_Msg):
    """agent -> bus: cumulative traffic counters, so they land in the MCAP."""

    kind: Literal["stats"] = "stats"
    sender: AgentId
    tick: Tick
    sent_msgs: int
    sent_bytes: int
    recv_msgs: int
    recv_bytes: int
    queries: int
    query_replies: int
    dropped: int
    extra_msgs: int = Field(default=0, ge=0, description="exact, lu: bisector pieces and "
                            "views sent (the second exchange)")
    extra_bytes: int = Field(default=0, ge=0)
    unauthenticated: int = Field(default=0, ge=0, description="of the dropped: messages and "
                                 "queries without a valid authentication tag")
    uncertified_cells: Annotated[int, Field(ge=0)] = 0
    tick_timeouts: Annotated[int, Field(ge=0)] = 0
    shrunk: Annotated[int, Field(ge=0)] = 0
    held: Annotated[int, Field(ge=0)] = 0
    per_peer: Annotated[dict[str, PeerCount], Field(max_length=4096)] = Field(default_factory=dict)


class Discover(_Msg):
    """Payload of a discovery query on ``tile/<ix>/<iy>/*``: who is within ``radius``."""

    kind: Literal["discover"] = "discover"
    sender: AgentId
    tick: Tick
    position: Vec2
    radius: Radius
    inner: Radius = Field(default=0.0, description="answer only if inner < distance <= radius: "
                          "an expanding search does not ask the same agents twice")
    listen: Listen


class Found(_Msg):
    """Reply to a discovery query: the replier's position at the query's tick."""

    kind: Literal["found"] = "found"
    sender: AgentId
    tick: Tick
    position: Vec2
    listen: Listen


class DiscoveryRecord(_Msg):
    """agent -> bus: what a discovery asked and found (queries are not pub/sub traffic)."""

    kind: Literal["disc"] = "disc"
    sender: AgentId
    tick: Tick
    radius: Radius
    tiles: Annotated[list[tuple[int, int]], Field(max_length=100_000)]
    found: Annotated[list[AgentId], Field(max_length=100_000)]
    positions: Annotated[list[Vec2], Field(max_length=100_000,
                         description="positions of the found agents, same order")] = Field(
        default_factory=list)


class World(_Msg):
    """worldsim -> all: run status."""

    kind: Literal["world"] = "world"
    status: Literal["waiting", "running", "done"]
    tick: Tick = 0
    live: Annotated[list[AgentId], Field(max_length=100_000)] = Field(default_factory=list)


class TickSummary(_Msg):
    """worldsim -> bus: one line per tick, for progress bars and replay."""

    kind: Literal["tick"] = "tick"
    tick: Tick
    max_error: Radius
    live: int
    violations: int
    H_vis: float | None = None
    min_separation: Radius | None = Field(default=None, description="the smallest distance "
                                          "between two live robots' centres at this tick")
    contacts: Annotated[int, Field(ge=0)] = Field(default=0, description="pairs of robots "
                                                  "closer than 2R at this tick")
    barrier: Annotated[int, Field(ge=0)] = Field(default=0, description="robots whose command "
                                                 "the barrier certificate changed this tick")


Segment = tuple[Vec2, Vec2]


class Frontier(_Msg):
    """agent J -> agent I (``exact`` controller): the pieces of J's cell boundary on the
    bisector of J and I, for I's exact gradient (the (9c) term of the paper; see
    ``geometry.gradient.BisectorPieces``). Sent to every Voronoi neighbour each tick,
    possibly with no segment, so that each knows whom to wait for."""

    kind: Literal["frontier"] = "frontier"
    sender: AgentId
    tick: Tick
    owner: Vec2
    segments: Annotated[list[Segment], Field(max_length=4096)] = Field(default_factory=list)


class View(_Msg):
    """agent J -> agent I (``lu`` controller): J's visibility polygon at ``tick``, which
    Lu et al.'s visibility-based partition needs (``control.lu.AgentView``)."""

    kind: Literal["view"] = "view"
    sender: AgentId
    tick: Tick
    owner: Vec2
    polygon: Annotated[list[Vec2], Field(max_length=20_000)]
    reply: bool = Field(default=False, description="an answer to a view the sender did not "
                        "expect (the other agent knew it first)")


class DensityUpdate(_Msg):
    """worldsim -> all: a new density (same format as the scenario's ``density``)."""

    kind: Literal["density"] = "density"
    tick: Tick
    density: dict


Message = Annotated[Union[State, Position, Command, Stats, Discover, Found, DiscoveryRecord,
                          World, TickSummary, DensityUpdate, Frontier, View],
                    Field(discriminator="kind")]
_ADAPTER: TypeAdapter = TypeAdapter(Message)
MODELS = {m.model_fields["kind"].default: m for m in
          (State, Position, Command, Stats, Discover, Found, DiscoveryRecord, World,
           TickSummary, DensityUpdate, Frontier, View)}


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected kind."""


def decode(payload: bytes, expected: type[_Msg] | None = None):
    """Parse and validate a payload; raise :class:`DecodeError` on anything wrong.

    Oversized payloads are refused before parsing; a wrong protocol version or a kind
    other than ``expected`` is refused too.
    """
    limit = VIEW_PAYLOAD if expected is View else MAX_PAYLOAD
    if len(payload) > limit:
        raise DecodeError(f"payload of {len(payload)} bytes exceeds {limit}")
    try:
        msg = _ADAPTER.validate_json(payload)
    except ValidationError as exc:
        raise DecodeError(exc.errors()[0]["msg"]) from None
    except (ValueError, TypeError) as exc:  # pragma: no cover - defensive
        raise DecodeError(str(exc)) from None
    if expected is not None and not isinstance(msg, expected):
        raise DecodeError(f"expected {expected.__name__}, got {type(msg).__name__}")
    return msg


def encode(msg: _Msg) -> bytes:
    return msg.model_dump_json().encode()
