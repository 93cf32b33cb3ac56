"""Declared, reliable, blocking publishers, cached per key."""

from __future__ import annotations

import time

import zenoh

__all__ = ["PublisherCache"]


class PublisherCache:
    """One declared publisher per key (declared publishers send nothing when nobody
    subscribes; a bare ``Session.put`` would). BLOCK congestion control: lockstep cannot
    afford a dropped position (DROP lost 20 % of a burst on this machine)."""

    def __init__(self, session: zenoh.Session, *, wait_for=(), wait_s: float = 2.0):
        self._s = session
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._wait_for = tuple(wait_for)
        self._wait_s = wait_s

    def get(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                            reliability=zenoh.Reliability.RELIABLE)
            self._pubs[key] = pub
            if any(part in key for part in self._wait_for):
                # a fresh publisher filters on the subscribers it has heard of; until the
                # router's answer arrives a put can be dropped (measured: at tick 0 of a
                # 32-agent broadcast run). Wait, bounded, for the recipient's subscriber.
                deadline = time.monotonic() + self._wait_s
                while not pub.matching_status.matching and time.monotonic() < deadline:
                    time.sleep(0.0005)
        return pub
