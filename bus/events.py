"""What a driver feeds a protocol core, and what a core asks its driver to do.

The agent's and the world's decisions are sans-I/O state machines (``agentd.core``,
``worldsim.core``): they take these events with the current time, return these actions,
and say when they next need to be woken (``deadline()``). A driver turns its transport
into events and actions into its transport: the zenoh daemons do it with sessions,
publishers and queryables, the in-memory bus (``bus.memory``) with plain calls. Both
drive the same cores, so a run over either makes the same decisions.

Payloads are the wire bytes (``protocol.messages``): cores decode what comes in and
encode what goes out, so every transport carries, records and counts the same bytes.

This module imports nothing but the standard library.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Event", "Message", "Liveliness", "LinkPoll", "QueryArrived", "QueryReply", "QueryDone",
    "Computed", "Timer", "Stop",
    "Action", "Put", "Get", "Reply", "Finalize", "SetQueryables", "Compute", "LivelinessGet",
    "Exit",
]


# -- events: what arrived ---------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Message:
    """A sample on ``key`` (a subscription of the core's)."""

    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class Liveliness:
    """A liveliness token under a watched key appeared (``alive``) or went."""

    key: str
    alive: bool


@dataclass(frozen=True, slots=True)
class LinkPoll:
    """The router this client is linked to, as just polled (``None``: no router)."""

    zid: str | None


@dataclass(frozen=True, slots=True)
class QueryArrived:
    """A query reached one of the core's queryables. ``handle`` is the driver's token
    for it, to be answered with :class:`Reply` and closed with :class:`Finalize`."""

    handle: Any
    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class QueryReply:
    """One reply to the core's :class:`Get` number ``request``; ``key`` is the reply's."""

    request: int
    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class QueryDone:
    """Every queryable answered (or the timeout passed) for :class:`Get` ``request``;
    for a :class:`LivelinessGet`, ``keys`` holds the tokens found."""

    request: int
    keys: frozenset[str] = frozenset()


@dataclass(frozen=True, slots=True)
class Computed:
    """The result of :class:`Compute` number ``request``."""

    request: int
    result: Any


@dataclass(frozen=True, slots=True)
class Timer:
    """The core's ``deadline()`` has passed."""


@dataclass(frozen=True, slots=True)
class Stop:
    """The process is asked to stop (SIGTERM, Ctrl-C, end of the run)."""


Event = Message | Liveliness | LinkPoll | QueryArrived | QueryReply | QueryDone | Computed | \
    Timer | Stop


# -- actions: what to do ------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Put:
    """Publish ``payload`` on ``key`` (reliable; lockstep cannot afford a loss)."""

    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class Get:
    """Query every queryable under each of ``keys`` with ``payload``; deliver each reply
    as :class:`QueryReply` and then one :class:`QueryDone`, within ``timeout`` seconds."""

    request: int
    keys: tuple[str, ...]
    payload: bytes
    timeout: float


@dataclass(frozen=True, slots=True)
class LivelinessGet:
    """Ask which liveliness tokens exist under ``keys``; answered by one
    :class:`QueryDone` carrying them."""

    request: int
    keys: tuple[str, ...]
    timeout: float = 2.0


@dataclass(frozen=True, slots=True)
class Reply:
    """Answer the query ``handle`` on ``key``."""

    handle: Any
    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class Finalize:
    """Close the query ``handle``: no more replies from this core."""

    handle: Any


@dataclass(frozen=True, slots=True)
class SetQueryables:
    """The core's queryables are exactly ``keys`` from now on (the driver declares the
    new ones and undeclares the others)."""

    keys: frozenset[str]


@dataclass(frozen=True, slots=True)
class Compute:
    """Run ``job`` (a pure, possibly expensive computation: one agent's cell and
    command); deliver the result as :class:`Computed`. A driver may run several at
    once on a pool: the core never depends on when they finish."""

    request: int
    job: Any


@dataclass(frozen=True, slots=True)
class Exit:
    """The core is done; the process exits with ``code``."""

    code: int
    reason: str = ""


Action = Put | Get | LivelinessGet | Reply | Finalize | SetQueryables | Compute | Exit


@dataclass
class Outbox:
    """Collects a core's actions during one ``handle`` call."""

    actions: list = field(default_factory=list)

    def add(self, action) -> None:
        self.actions.append(action)

    def take(self) -> list:
        out, self.actions = self.actions, []
        return out
