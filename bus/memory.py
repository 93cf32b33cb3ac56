"""An in-memory bus with zenoh's semantics, for one process and deterministic runs.

Publications, subscriptions, queryables and liveliness tokens on key expressions
(``*`` matches one chunk, ``**`` any number of chunks, as in zenoh), delivered in FIFO
order through one queue: the same sequence of calls always gives the same sequence of
deliveries. Nothing here knows what an agent is; ``tools.inmemory`` attaches the cores.

Matching is indexed for the shapes a run uses (an exact key, ``prefix/*``, ``prefix/**``)
so that a put costs a few dictionary lookups with a thousand agents subscribed; any
other expression falls back to a general matcher.

Faults (``faults``, a :class:`bus.faults.FaultInjector`): a lost put reaches nobody (the
recorder neither); a late one is held until the runner's virtual clock (``clock``)
reaches its due time (``next_due`` / ``release``), then delivered like a put made then.
Held puts are released in due order, ties in the order they were made.
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["MemoryBus", "keyexpr_matches"]


def _chunks_match(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head = pat[0]
    if head == "**":
        return any(_chunks_match(pat[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _chunks_match(pat[1:], key[1:])


def keyexpr_matches(expr: str, key: str) -> bool:
    """Does the key expression ``expr`` match the concrete ``key``?"""
    return _chunks_match(expr.split("/"), key.split("/"))


def _intersects(a: str, b: str) -> bool:
    """Do two key expressions intersect (for queries onto queryables)?"""
    def go(x: list[str], y: list[str]) -> bool:
        if not x:
            return not y or all(c == "**" for c in y)
        if not y:
            return all(c == "**" for c in x)
        if x[0] == "**":
            return go(x[1:], y) or go(x, y[1:])
        if y[0] == "**":
            return go(x, y[1:]) or go(x[1:], y)
        return (x[0] == "*" or y[0] == "*" or x[0] == y[0]) and go(x[1:], y[1:])
    return go(a.split("/"), b.split("/"))


class _Index:
    """Subscriptions by expression shape: exact, one trailing ``*``, trailing ``**``."""

    def __init__(self):
        self.exact: dict[str, list] = {}
        self.under: dict[str, list] = {}     # exact keys by their parent: "a/b/c" under "a/b"
        self.star: dict[str, list] = {}      # "a/b/*": key "a/b" -> entries
        self.deep: list[tuple[str, object]] = []   # "a/**": prefix "a/"
        self.other: list[tuple[str, object]] = []

    def add(self, expr: str, entry) -> None:
        wild = "*" in expr
        if not wild:
            self.exact.setdefault(expr, []).append(entry)
            self.under.setdefault(expr.rsplit("/", 1)[0], []).append(entry)
        elif expr.endswith("/**") and "*" not in expr[:-3]:
            self.deep.append((expr[:-2], entry))
        elif expr.endswith("/*") and "*" not in expr[:-2]:
            self.star.setdefault(expr[:-2], []).append(entry)
        else:
            self.other.append((expr, entry))

    def remove(self, expr: str, entry) -> None:
        for table, k in ((self.exact, expr), (self.under, expr.rsplit("/", 1)[0]),
                         (self.star, expr[:-2])):
            lst = table.get(k)
            if lst is not None and entry in lst:
                lst.remove(entry)
                if not lst:
                    del table[k]
        self.deep = [(p, e) for p, e in self.deep if e is not entry]
        self.other = [(x, e) for x, e in self.other if e is not entry]

    def lookup(self, key: str) -> list:
        out = list(self.exact.get(key, ()))
        head = key.rsplit("/", 1)[0] if "/" in key else ""
        out += self.star.get(head, ())
        out += [e for p, e in self.deep if key.startswith(p)]
        out += [e for x, e in self.other if keyexpr_matches(x, key)]
        return out


@dataclass(eq=False)
class _Sub:
    expr: str
    callback: Callable[[str, bytes], None]


@dataclass(eq=False)
class _Queryable:
    expr: str
    callback: Callable[[object, str, bytes], None]


@dataclass
class _Pending:
    """An open query: replies go to ``on_reply``; ``on_done`` once all finalized."""

    on_reply: Callable[[str, bytes], None]
    on_done: Callable[[], None]
    open: int = 0
    done: bool = False


@dataclass(frozen=True)
class QueryHandle:
    """What a queryable gets for an incoming query (reply through the bus)."""

    query: int
    target: int


@dataclass
class MemoryBus:
    """A deterministic in-process bus. ``run_queue()`` delivers until nothing is left.

    Every delivery is a thunk on one FIFO queue; callbacks may publish, query and reply
    (their deliveries go to the back of the queue)."""

    queue: deque = field(default_factory=deque)
    _subs: _Index = field(default_factory=_Index)
    _queryables: _Index = field(default_factory=_Index)
    _tokens: dict[str, int] = field(default_factory=dict)
    _live_subs: dict[str, list[Callable[[str, bool], None]]] = field(default_factory=dict)
    _queries: dict[int, _Pending] = field(default_factory=dict)
    _matching: dict[str, tuple] = field(default_factory=dict)   # expr -> its tokens
    _next_query: int = 0
    puts: int = 0
    faults: object | None = None             # bus.faults.FaultInjector
    clock: Callable[[], float] | None = None  # the runner's virtual time, for late puts
    _late: list = field(default_factory=list)
    _late_seq: int = 0

    # -- pub/sub ---------------------------------------------------------------------------
    def subscribe(self, expr: str, callback: Callable[[str, bytes], None]) -> _Sub:
        sub = _Sub(expr, callback)
        self._subs.add(expr, sub)
        return sub

    def unsubscribe(self, sub: _Sub) -> None:
        self._subs.remove(sub.expr, sub)

    def put(self, key: str, payload: bytes) -> None:
        self.puts += 1
        if self.faults is not None:
            delay = self.faults.decide(key)
            if delay is None:
                return                       # lost on the way
            if delay > 0.0:
                self._late_seq += 1
                now = self.clock() if self.clock is not None else 0.0
                heapq.heappush(self._late, (now + delay, self._late_seq, key, payload))
                return
        self._deliver(key, payload)

    def _deliver(self, key: str, payload: bytes) -> None:
        for sub in self._subs.lookup(key):
            self.queue.append((sub.callback, key, payload))

    def next_due(self) -> float | None:
        """When the next late put is due (None: none held)."""
        return self._late[0][0] if self._late else None

    def release(self, now: float) -> int:
        """Deliver the late puts due by ``now``; returns how many."""
        n = 0
        while self._late and self._late[0][0] <= now:
            _, _, key, payload = heapq.heappop(self._late)
            self._deliver(key, payload)
            n += 1
        return n

    # -- queries ----------------------------------------------------------------------------
    def declare_queryable(self, expr: str, callback: Callable[[object, str, bytes], None]) -> _Queryable:
        q = _Queryable(expr, callback)
        self._queryables.add(expr, q)
        return q

    def undeclare_queryable(self, q: _Queryable) -> None:
        self._queryables.remove(q.expr, q)

    def _matching_queryables(self, expr: str) -> list[_Queryable]:
        if "*" not in expr:
            return self._queryables.lookup(expr)
        head = expr[:-2] if expr.endswith("/*") and "*" not in expr[:-2] else None
        out = []
        if head is not None:
            out += self._queryables.under.get(head, [])
            out += self._queryables.star.get(head, [])
        else:
            out += [e for k, lst in self._queryables.exact.items() if keyexpr_matches(expr, k)
                    for e in lst]
            out += [e for k, lst in self._queryables.star.items() if _intersects(expr, k + "/*")
                    for e in lst]
        out += [e for p, e in self._queryables.deep if _intersects(expr, p + "**")]
        out += [e for x, e in self._queryables.other if _intersects(expr, x)]
        return out

    def get(self, exprs, payload: bytes, on_reply: Callable[[str, bytes], None],
            on_done: Callable[[], None]) -> int:
        """Query every queryable matching any of ``exprs``; ``on_done`` after the last
        one finalized (at once if none matches)."""
        self._next_query += 1
        qid = self._next_query
        pend = _Pending(on_reply, on_done)
        self._queries[qid] = pend
        targets = []
        for expr in exprs:
            for q in self._matching_queryables(expr):
                targets.append((q, expr))
        pend.open = len(targets)
        for k, (q, expr) in enumerate(targets):
            self.queue.append((q.callback, QueryHandle(qid, k), expr, payload))
        if not targets:
            self.queue.append((self._close, qid))
        return qid

    def reply(self, handle: QueryHandle, key: str, payload: bytes) -> None:
        pend = self._queries.get(handle.query)
        if pend is not None and not pend.done:
            self.queue.append((pend.on_reply, key, payload))

    def finalize(self, handle: QueryHandle) -> None:
        pend = self._queries.get(handle.query)
        if pend is None or pend.done:
            return
        pend.open -= 1
        if pend.open <= 0:
            self.queue.append((self._close, handle.query))

    def _close(self, qid: int) -> None:
        pend = self._queries.pop(qid, None)
        if pend is not None and not pend.done:
            pend.done = True
            pend.on_done()

    # -- liveliness ------------------------------------------------------------------------------
    def declare_token(self, key: str) -> None:
        self._tokens[key] = self._tokens.get(key, 0) + 1
        if self._tokens[key] == 1:
            self._matching.clear()
            self._live_event(key, True)

    def undeclare_token(self, key: str) -> None:
        n = self._tokens.get(key, 0)
        if n <= 1:
            self._tokens.pop(key, None)
            self._matching.clear()
            if n == 1:
                self._live_event(key, False)
        else:
            self._tokens[key] = n - 1

    def _live_event(self, key: str, alive: bool) -> None:
        # one queue item fans out on delivery (in subscription order): with N agents
        # watching each other, N items instead of N^2 waiting in the queue at start
        for expr, callbacks in self._live_subs.items():   # few distinct expressions
            if keyexpr_matches(expr, key):
                self.queue.append((self._fan_out, tuple(callbacks), key, alive))

    @staticmethod
    def _fan_out(callbacks, key: str, alive: bool) -> None:
        for cb in callbacks:
            cb(key, alive)

    @staticmethod
    def _history(callback, keys) -> None:
        for key in keys:
            callback(key, True)

    def subscribe_liveliness(self, expr: str, callback: Callable[[str, bool], None]) -> None:
        """With history: the tokens that exist now are delivered first."""
        self._live_subs.setdefault(expr, []).append(callback)
        keys = self._matching.get(expr)
        if keys is None:  # subscribers of one expression in a row share the scan
            keys = self._matching[expr] = tuple(k for k in sorted(self._tokens)
                                                if keyexpr_matches(expr, k))
        if keys:
            self.queue.append((self._history, callback, keys))

    def tokens(self, expr: str) -> frozenset[str]:
        return frozenset(k for k in self._tokens if keyexpr_matches(expr, k))

    # -- delivery ----------------------------------------------------------------------------------
    def step(self) -> bool:
        """Deliver one item; False if the queue was empty."""
        if not self.queue:
            return False
        fn, *args = self.queue.popleft()
        fn(*args)
        return True

    def run_queue(self, limit: int | None = None) -> int:
        """Deliver until the queue is empty (or ``limit`` items); returns how many."""
        n = 0
        while self.queue and (limit is None or n < limit):
            fn, *args = self.queue.popleft()
            fn(*args)
            n += 1
        return n
