"""Running a sans-I/O core over a zenoh session: the thin shell both daemons share.

zenoh callbacks only enqueue events (they run on zenoh's network thread:
``handlers.Callback(..., indirect=False)`` saves the extra thread hop that zenoh-python
makes by default, measured here at half the CPU of a message and 370 -> 160 us round
trip); one main loop feeds the core, carries out its actions and wakes it at its
deadline. A watcher thread polls the router link (``bus.outage.POLL_PERIOD``) and reports
changes; the loop also polls right before every timer, so the core's link checks always
see a fresh poll.
"""

from __future__ import annotations

import heapq
import logging
import queue
import threading
import time
from collections.abc import Callable

import zenoh

from . import outage
from .events import (Compute, Computed, Exit, Finalize, Get, Liveliness, LivelinessGet,
                     LinkPoll, Message, Put, QueryArrived, QueryDone, QueryReply, Reply,
                     SetQueryables, Stop, Timer)
from .link import router_zid
from .publishers import PublisherCache

__all__ = ["ZenohDriver"]

log = logging.getLogger("viscover.bus")


def _direct(fn, drop=None):
    return zenoh.handlers.Callback(fn, drop, indirect=False)


class _Watch(threading.Thread):
    """Polls the router link; enqueues a LinkPoll when it changes."""

    def __init__(self, session, events, stop: threading.Event, initial):
        super().__init__(name="router-watch", daemon=True)
        self.session, self.events, self.stop_event, self.last = session, events, stop, initial

    def run(self) -> None:
        while not self.stop_event.wait(outage.POLL_PERIOD):
            zid = router_zid(self.session)
            if zid != self.last:
                self.last = zid
                self.events.put(LinkPoll(zid))


class ZenohDriver:
    """Drive ``core`` (``start``, ``handle``, ``deadline``) over ``session``.

    Parameters
    ----------
    session : zenoh.Session
    core : an agent or world core.
    subscriptions : key expressions whose samples become Message events.
    liveliness : key expressions of liveliness tokens to watch (with history).
    token : this process's own liveliness token, declared after the core's first
        queryables (so it is reachable before anybody knows it exists).
    compute : runs a Compute job inline.
    publisher_wait : publishers on keys containing one of these wait (bounded) for their
        subscriber before the first put (a fresh publisher drops puts until it matched).
    handlers : {action type: callable} for actions specific to one daemon (the scene).
    raw : {key expression: callback(key, payload)} subscriptions that bypass the core
        (the recorder), called on zenoh's thread.
    compute_delay : seconds by which every Compute result is delivered late (fault
        injection: a slow agent). The loop goes on handling events meanwhile, as a robot
        whose planner runs on another core would.
    faults : a :class:`bus.faults.FaultInjector` or None: puts on its keys (the position
        messages) are dropped or sent late, as the in-memory bus does on virtual time.
    mark_when : a predicate checked after every event until it first holds; then the CPU
        clocks are noted in :attr:`mark` (benchmarks: the steady state, after start-up).
    """

    def __init__(self, session: zenoh.Session, core, *, subscriptions=(), liveliness=(),
                 token: str | None = None, compute: Callable | None = None, publisher_wait=(),
                 handlers: dict | None = None, raw: dict | None = None,
                 compute_delay: float = 0.0, faults=None, mark_when: Callable | None = None):
        self.s = session
        self.core = core
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self._subscriptions = list(subscriptions)
        self._liveliness = list(liveliness)
        self._token_key = token
        self._compute = compute
        self._handlers = dict(handlers or {})
        self._raw = dict(raw or {})
        self._compute_delay = compute_delay
        self._late: list[tuple[float, Computed]] = []
        self._faults = faults
        self._late_puts: list[tuple[float, int, str, bytes]] = []
        self._late_seq = 0
        #: CPU seconds: the main thread's inside Compute jobs, and all of it
        self.cpu_compute = 0.0
        self.cpu_main = 0.0
        self.cpu_process = 0.0
        self._mark_when = mark_when
        #: (process, main thread, compute) CPU seconds since the loop began, when
        #: ``mark_when`` first held; None until then
        self.mark: tuple[float, float, float] | None = None
        self.pubs = PublisherCache(session, wait_for=publisher_wait)
        self._queryables: dict[str, zenoh.Queryable] = {}
        self._gets: dict[int, list] = {}
        self._stop = threading.Event()
        self._declared: list = []
        self.exit_code: int | None = None

    # -- signals -------------------------------------------------------------------------
    def stop(self) -> None:
        """Ask the core to stop (safe from a signal handler: SimpleQueue.put is reentrant)."""
        self.events.put(Stop())

    # -- callbacks (zenoh's threads: enqueue only) ----------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.events.put(Message(str(sample.key_expr), sample.payload.to_bytes()))

    def _on_live(self, sample: zenoh.Sample) -> None:
        self.events.put(Liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self.events.put(QueryArrived(query, str(query.key_expr), payload))

    # -- actions --------------------------------------------------------------------------------
    def _execute(self, actions) -> None:
        for a in actions:
            match a:
                case Put(key=key, payload=payload):
                    delay = 0.0 if self._faults is None else self._faults.decide(key)
                    if delay is None:
                        continue  # lost on the way
                    if delay > 0.0:
                        self._late_seq += 1
                        heapq.heappush(self._late_puts, (time.monotonic() + delay,
                                                         self._late_seq, key, payload))
                        continue
                    self.pubs.get(key).put(payload)
                case Get(request=req, keys=keys, payload=payload, timeout=timeout):
                    self._get(req, keys, payload, timeout)
                case LivelinessGet(request=req, keys=keys, timeout=timeout):
                    self._liveliness_get(req, keys, timeout)
                case Reply(handle=q, key=key, payload=payload):
                    try:
                        q.reply(key, payload)
                    except zenoh.ZError as exc:
                        log.warning("could not answer a query: %s", exc)
                case Finalize(handle=q):
                    q.drop()
                case SetQueryables(keys=keys):
                    for key in [k for k in self._queryables if k not in keys]:
                        self._queryables.pop(key).undeclare()
                    for key in sorted(keys - set(self._queryables)):
                        self._queryables[key] = self.s.declare_queryable(
                            key, _direct(self._on_query), complete=False)
                case Compute(request=req, job=job):
                    c0 = time.thread_time()
                    result = Computed(req, self._compute(job))
                    self.cpu_compute += time.thread_time() - c0
                    if self._compute_delay > 0:
                        self._late.append((time.monotonic() + self._compute_delay, result))
                    else:
                        self._feed(result)
                case Exit(code=code):
                    self.exit_code = code
                case _:
                    handler = self._handlers.get(type(a))
                    if handler is not None:
                        handler(a)

    def _get(self, req: int, keys, payload: bytes, timeout: float) -> None:
        left = [len(keys)]
        lock = threading.Lock()

        def on_reply(reply) -> None:
            if reply.ok is not None:
                self.events.put(QueryReply(req, str(reply.ok.key_expr), reply.ok.payload.to_bytes()))

        def on_done() -> None:
            with lock:
                left[0] -= 1
                last = left[0] == 0
            if last:
                self.events.put(QueryDone(req))

        if not keys:
            self.events.put(QueryDone(req))
        for key in keys:
            self.s.get(key, _direct(on_reply, on_done), payload=payload,
                       target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                       timeout=timeout)

    def _liveliness_get(self, req: int, keys, timeout: float) -> None:
        found: set[str] = set()
        left = [len(keys)]
        lock = threading.Lock()

        def on_reply(reply) -> None:
            if reply.ok is not None:
                with lock:
                    found.add(str(reply.ok.key_expr))

        def on_done() -> None:
            with lock:
                left[0] -= 1
                last = left[0] == 0
            if last:
                self.events.put(QueryDone(req, frozenset(found)))

        for key in keys:
            self.s.liveliness().get(key, _direct(on_reply, on_done), timeout=timeout)

    # -- the loop --------------------------------------------------------------------------------
    def _feed(self, event) -> None:
        self._execute(self.core.handle(event, time.monotonic()))

    def _timer(self) -> None:
        self._feed(LinkPoll(router_zid(self.s)))
        self._feed(Timer())

    def run(self) -> int:
        """Declare everything, run the core until it exits; returns its exit code."""
        s = self.s
        for expr, cb in self._raw.items():
            self._declared.append(s.declare_subscriber(
                expr, _direct(lambda smp, cb=cb: cb(str(smp.key_expr), smp.payload.to_bytes()))))
        for expr in self._subscriptions:
            self._declared.append(s.declare_subscriber(expr, _direct(self._on_sample)))
        lv = s.liveliness()
        for expr in self._liveliness:
            self._declared.append(lv.declare_subscriber(expr, _direct(self._on_live), history=True))
        self._execute(self.core.start(time.monotonic()))
        token = lv.declare_token(self._token_key) if self._token_key else None
        watch = _Watch(s, self.events, self._stop, router_zid(s))
        watch.start()
        main0, proc0 = time.thread_time(), time.process_time()
        try:
            while self.exit_code is None:
                deadline = self.core.deadline()
                if self._late:
                    due = min(t for t, _ in self._late)
                    deadline = due if deadline is None else min(deadline, due)
                if self._late_puts:
                    due = self._late_puts[0][0]
                    deadline = due if deadline is None else min(deadline, due)
                wait = 1.0 if deadline is None else max(0.0, deadline - time.monotonic())
                try:
                    event = self.events.get(timeout=min(wait, 1.0))
                except queue.Empty:
                    event = None
                if event is not None:
                    self._feed(event)
                now = time.monotonic()
                for item in [x for x in self._late if x[0] <= now]:
                    self._late.remove(item)
                    self._feed(item[1])
                while self._late_puts and self._late_puts[0][0] <= now:
                    _, _, key, payload = heapq.heappop(self._late_puts)
                    self.pubs.get(key).put(payload)
                deadline = self.core.deadline()
                if self.exit_code is None and deadline is not None and \
                        time.monotonic() >= deadline:
                    self._timer()
                if self._mark_when is not None and self._mark_when():
                    self._mark_when = None
                    self.mark = (time.process_time() - proc0, time.thread_time() - main0,
                                 self.cpu_compute)
            return self.exit_code
        finally:
            self.cpu_main = time.thread_time() - main0
            self.cpu_process = time.process_time() - proc0
            self._stop.set()
            if token is not None:
                token.undeclare()
            for q in self._queryables.values():
                q.undeclare()
            for d in self._declared:
                d.undeclare()
            # queries still held (answered later, or not at all): close them
            while True:
                try:
                    ev = self.events.get_nowait()
                except queue.Empty:
                    break
                if isinstance(ev, QueryArrived):
                    ev.handle.drop()
