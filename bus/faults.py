"""A lossy, late network for the messages agents send each other: seeded, deterministic.

:class:`FaultInjector` decides, for each message on a faulty key (by default the position
messages ``.../pos/<to>/<from>``), whether it is lost, and if not how late it arrives:
``decide(key) -> None`` (lost) or a delay in seconds (uniform in [0, delay]). The k-th
message on a key always gets the same decision for the same seed, whatever else the run
sends and whatever the run's id, so a run over the in-memory bus is repeatable and the zenoh shell draws the same
decisions message by message.

What is faulty, and why only that: the position stream between robots is best-effort
radio traffic. worldsim's states and the agents' commands stand for a robot's own
sensing and actuation (on board, not on the radio), and discovery queries are a
request/response with a timeout: a lost reply there would be indistinguishable from
"nobody is there" and would make a certificate wrong, which a robot team must make
reliable (acknowledged) rather than tolerate.

Used by ``bus.memory.MemoryBus`` (virtual time) and ``bus.driver.ZenohDriver`` (wall
clock). Imports no zenoh.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["FaultInjector", "FAULTY_KEYS"]

#: Key fragments of the traffic the injector touches.
FAULTY_KEYS = ("/pos/",)


class FaultInjector:
    """Per-message loss (probability ``loss``) and delay (uniform in [0, ``delay``] s).

    >>> f = FaultInjector(loss=0.5, delay=0.0, seed=1)
    >>> [f.decide("viscover/r/pos/1/0") for _ in range(6)]
    [0.0, None, None, 0.0, 0.0, None]
    >>> f.decide("viscover/r/state/1")   # not faulty traffic: on time
    0.0
    """

    def __init__(self, *, loss: float = 0.0, delay: float = 0.0, seed: int = 0,
                 keys=FAULTY_KEYS):
        if not (0.0 <= loss < 1.0):
            raise ValueError(f"loss must be in [0, 1), got {loss!r}")
        if not delay >= 0.0:
            raise ValueError(f"delay must be >= 0, got {delay!r}")
        self.loss = float(loss)
        self.delay = float(delay)
        self.seed = int(seed)
        self.keys = tuple(keys)
        self._count: dict[str, int] = {}
        self.lost = 0
        self.delayed = 0
        self.passed = 0

    @classmethod
    def of(cls, faults) -> "FaultInjector | None":
        """From a ``control.robot.NetFaults`` (None when it injects nothing)."""
        if faults is None or not faults.active:
            return None
        return cls(loss=faults.loss, delay=faults.delay, seed=faults.seed)

    def faulty(self, key: str) -> bool:
        return any(k in key for k in self.keys)

    def decide(self, key: str) -> float | None:
        """None: the message is lost; else its delay in seconds (0.0: on time)."""
        if not self.faulty(key):
            return 0.0
        k = self._count.get(key, 0)
        self._count[key] = k + 1
        # by the key without viscover/<run>/: the same draws in every run of a seed
        tail = key.split("/", 2)[-1]
        rng = np.random.default_rng([self.seed, zlib.crc32(tail.encode()), k])
        lost, late = rng.random(2)
        if lost < self.loss:
            self.lost += 1
            return None
        self.passed += 1
        if self.delay > 0.0:
            self.delayed += 1
            return float(late * self.delay)
        return 0.0

    def counts(self) -> dict:
        return {"lost": self.lost, "delivered": self.passed, "delayed": self.delayed}
