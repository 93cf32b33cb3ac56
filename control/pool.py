"""Both cores in one process tree: a pool of forked workers that share one Problem.

``viscover simulate --workers W``, the in-memory transport (``tools.inmemory``) and the
sweep run their expensive pure functions (one agent's cell and command, one start of a
sweep) through :class:`WorkerPool`. The workers are forked after the problem is built,
so they inherit the prepared environment (shapely geometries, edge arrays, spatial
index) without pickling it, and each holds the parent's pages copy-on-write: a worker
costs the memory it writes, not a second copy of the map.

Results are bit-identical to ``workers=1``: the same function runs on the same inputs
with the same code; only where it runs changes, and results come back in input order.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable, Sequence

__all__ = ["WorkerPool", "Pending", "default_workers", "check_workers"]

_STATE: dict = {}


def default_workers() -> int:
    """The machine's cores (as this process may use them)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def check_workers(value) -> int:
    """A --workers value as an int >= 1, or ValueError naming the problem."""
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"--workers must be an integer >= 1, got {value!r}") from None
    if n < 1:
        raise ValueError(f"--workers must be >= 1, got {n}")
    return n


def _init(key):
    # the parent owns Ctrl-C and SIGTERM (and the handlers it inherited would raise in
    # a worker): a worker stops when the parent closes or terminates the pool. SIGINT
    # came blocked from the fork (see WorkerPool), so no Ctrl-C lands before this line
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    _STATE["context"] = _STATE[("pending", key)]
    _STATE["claims"] = _STATE[("claims", key)]


#: Claim counters: one per map in flight (a map takes the next slot, round robin).
_SLOTS = 64


def _call(args):
    fn, item = args
    return fn(_STATE["context"], item)


def _drain(args):
    """One worker's share of a map: claim the next unclaimed item of the map's slot,
    compute it, until none is left; returns [(index, result), ...]."""
    fn, items, slot = args
    lock, counters = _STATE["claims"]
    context = _STATE["context"]
    n = len(items)
    out = []
    while True:
        with lock:
            k = counters[slot]
            if k >= n:
                break
            counters[slot] = k + 1
        out.append((k, fn(context, items[k])))
    return out


_MISSING = object()


class Pending:
    """A result to come: ``get()`` waits for it (once computed, it is kept)."""

    __slots__ = ("_fn", "_done", "_value")

    def __init__(self, fn: Callable[[], object]):
        self._fn, self._done, self._value = fn, False, None

    def get(self):
        if not self._done:
            self._value, self._done, self._fn = self._fn(), True, None
        return self._value


class WorkerPool:
    """``map(fn, items)`` = ``[fn(context, item) for item in items]``, on ``workers``
    forked processes. ``fn`` must be a module-level function (it is pickled by name);
    ``context`` (e.g. the Problem) is inherited by the workers, never pickled.

    With ``workers=1`` (or few items) everything runs inline in this process. Use as a
    context manager, or call :meth:`close`."""

    _count = 0

    def __init__(self, context, workers: int | None = None, *, min_batch: int = 4):
        self.context = context
        self.workers = default_workers() if workers is None else check_workers(workers)
        self.min_batch = min_batch
        self._pool = None
        if self.workers > 1:
            env = getattr(context, "env", None)
            if env is not None and hasattr(env, "warm"):
                env.warm()  # the spatial index is built once, then shared copy-on-write
            WorkerPool._count += 1
            key = (os.getpid(), WorkerPool._count)
            _STATE[("pending", key)] = context
            ctx = multiprocessing.get_context("fork")
            # the claim counters live in shared memory made before the fork
            self._claims = (ctx.Lock(), ctx.RawArray("q", _SLOTS))
            self._slot = 0
            _STATE[("claims", key)] = self._claims
            # a Ctrl-C while the workers fork waits until they are up: a worker that got
            # it before _init would print a KeyboardInterrupt traceback of its own
            old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
            try:
                self._pool = ctx.Pool(self.workers, initializer=_init, initargs=(key,))
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)
            self._key = key

    def map(self, fn: Callable, items: Sequence) -> list:
        return self.map_async(fn, items).get()

    def map_async(self, fn: Callable, items: Sequence, *, shared: bool = False) -> "Pending":
        """:meth:`map` started now, its result at ``.get()``: the caller works meanwhile.
        Inline (``workers=1`` or few items) the work is done at ``.get()``.

        ``shared``: the items are light views of data they share (slices of one array):
        every worker gets all of them in one task and claims them one at a time from a
        counter in shared memory. Otherwise each item travels once, in chunks."""
        items = list(items)
        if self._pool is None or len(items) < self.min_batch:
            return Pending(lambda: [fn(self.context, it) for it in items])
        if not shared:
            chunk = max(1, len(items) // (self.workers * 16))
            res = self._pool.map_async(_call, [(fn, it) for it in items], chunksize=chunk)
            return Pending(res.get)
        # callers cut their work into many items so that a slow one does not leave a
        # worker idle at the end. A pool task costs the parent ~0.5 ms of CPU (pickling,
        # two handler threads, pipes) beside the workers, and each carried its own copy
        # of the shared array: instead each worker gets one task holding every item (the
        # array they share pickles once) and claims items from a counter
        lock, counters = self._claims
        slot = self._slot
        self._slot = (slot + 1) % _SLOTS
        with lock:
            counters[slot] = 0
        res = [self._pool.apply_async(_drain, ((fn, items, slot),)) for _ in range(self.workers)]

        def collect():
            out = [_MISSING] * len(items)
            for r in res:
                for k, v in r.get():
                    out[k] = v
            # an item no worker reached (its slot reused by a map started _SLOTS maps
            # later, before this one was collected) is computed here
            return [fn(self.context, it) if v is _MISSING else v for v, it in zip(out, items)]

        return Pending(collect)

    def close(self, *, now: bool = False) -> None:
        """Let the workers finish and exit (``now``: stop them at once)."""
        if self._pool is not None:
            if now:
                self._pool.terminate()
            else:
                self._pool.close()
            self._pool.join()
            self._pool = None
            _STATE.pop(("pending", self._key), None)
            _STATE.pop(("claims", self._key), None)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        self.close(now=exc_type is not None)
        return False
