"""A rogue zenoh client for the hostile-input tests: every forgery of the issue "Hostile
input, held", against a run it is not part of.

It learns the run id and the open tick from the traffic it sees (``viscover/**``), then,
every ``period`` seconds until stopped, writes well-formed messages that used to steer,
stall or end a run:

* ``far``: ``state/<I>`` for a tick far ahead (an agent abandoned its tick for it);
* ``next_states``: states for the next ticks, 0.3 off the true position;
* ``done``: ``world`` with status done (ended the run at once);
* ``converged``: commands for the next ticks with centroid = position;
* ``positions``: ``pos/<J>/<I>`` with a consistent sender id, 0.5 off;
* ``outsider``: positions from id 77, which is not in the scenario;
* ``density``: a forged density;
* ``query77`` / ``query_as``: discovery queries claiming to be agent 77 / a real agent;
* ``replay_old``: genuine messages of earlier ticks, again on their own keys;
* ``replay_moved``: genuine messages of the open tick on other agents' keys;
* ``forged_tag``: messages with an ``auth`` member that is not a valid tag;
* ``tokens`` (once): liveliness tokens for ids of the roster that are not in the run
  (``absent``) and for id 77 (tokens carry no tag);
* ``junk`` (once): big payloads on a key of the run that is no channel of it, and
  oversized ones on a known channel.

With ``codec`` (a keyring of one agent: a compromised robot) every forgery is also sent
sealed with that agent's keys, as worldsim or another agent; it never lies as itself.
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict, deque

import zenoh

from viscover.bus import client_config
from viscover.protocol import messages as m
from viscover.protocol.auth import strip
from viscover.protocol.keys import RunKeys

__all__ = ["Rogue"]


class Rogue(threading.Thread):
    def __init__(self, endpoint: str, scenario: dict, *, conf: zenoh.Config | None = None,
                 codec=None, start_tick: int = 3, period: float = 0.03, junk_mb: int = 4,
                 junk_count: int = 10, absent=()):
        super().__init__(name="rogue", daemon=True)
        self.conf = conf if conf is not None else client_config([endpoint])
        self.agents = [tuple(p) for p in scenario["agents"]]
        self.n = len(self.agents)
        self.codec = codec
        self.start_tick = start_tick
        self.period = period
        self.junk = (junk_mb, junk_count)
        self.absent = list(absent)
        self.stop_event = threading.Event()
        self.keys: RunKeys | None = None
        self.tick = -1
        self.pos: dict[int, tuple[float, float]] = {}
        self.seen: dict[int, list] = defaultdict(list)     # tick -> [(key, payload)]
        self.recent: deque = deque(maxlen=64)
        self.sent = defaultdict(int)
        self.queries = 0
        self.error: BaseException | None = None
        self._lock = threading.Lock()

    # -- learning the run from its traffic --------------------------------------------
    def _on_sample(self, smp) -> None:
        key = str(smp.key_expr)
        parts = key.split("/")
        if len(parts) < 3 or parts[0] != "viscover":
            return
        if self.keys is None:
            try:
                self.keys = RunKeys(parts[1])
            except ValueError:
                return
        data = smp.payload.to_bytes()
        if parts[2] in ("state", "pos", "cmd") and len(data) < 64 * 1024:
            try:
                d = json.loads(strip(data))
            except ValueError:
                return
            t = d.get("tick")
            if not isinstance(t, int):
                return
            with self._lock:
                self.seen[t].append((key, data))
                if parts[2] == "state":
                    self.tick = max(self.tick, t)
                    self.pos[d["agent"]] = tuple(d["position"])

    # -- what it writes ----------------------------------------------------------------
    def _forgeries(self, t: int) -> list[tuple[str, str, bytes]]:
        """(name, key, payload) for the open tick t."""
        k = self.keys
        out = []
        pos = {i: self.pos.get(i, self.agents[i]) for i in range(self.n)}

        def add(name, key, msg):
            out.append((name, key, m.encode(msg)))
            own = getattr(msg, "sender", None) == int(self.codec.ring.me) if self.codec else False
            if self.codec is not None and not own:  # sealed with the compromised agent's keys
                out.append((name + "_keyed", key, self.codec.encode(msg, key=key)))

        for i in range(self.n):
            x, y = pos[i]
            add("far", k.state(i), m.State(agent=i, tick=t + 1000, position=(x, y)))
            for dt in (1, 2):
                add("next_states", k.state(i), m.State(agent=i, tick=t + dt,
                                                       position=(x + 0.3, y)))
                add("converged", k.cmd(i), m.Command(
                    sender=i, tick=t + dt, velocity=(0.0, 0.0), centroid=(x, y), position=(x, y),
                    mass=1.0, rho=1.0, certified=True))
            for j in range(self.n):
                if j != i:
                    for dt in (0, 1):
                        add("positions", k.pos(j, i), m.Position(
                            sender=i, tick=t + dt, position=(x + 0.5, y), listen=[50.0] * 16))
                    out.append(("outsider", k.pos(j, 77), m.encode(m.Position(
                        sender=77, tick=t, position=(x + 0.5, y), listen=[50.0] * 16))))
        add("done", k.world(), m.World(status="done", tick=t))
        add("density", k.density(), m.DensityUpdate(tick=t + 1, density={
            "kind": "gaussian_mixture", "base": 0.01,
            "components": [{"mean": list(self.agents[0]), "variance": [0.5, 0.5], "peak": 50.0}]}))
        # a tag that is not one: the right shape, worldsim's name, random bytes
        bogus = m.encode(m.World(status="done", tick=t))[:-1] + \
            b',"auth":"pw:' + b"A" * 43 + b'"}'
        out.append(("forged_tag", k.world(), bogus))
        with self._lock:
            old = [kv for tt in range(max(0, t - 3), t) for kv in self.seen.get(tt, [])]
            now_ = list(self.seen.get(t, []))
        for key, data in old[:20]:
            out.append(("replay_old", key, data))
        for key, data in now_[:20]:  # this tick's genuine messages, on someone else's key
            parts = key.split("/")
            if parts[2] == "state":
                other = k.state((int(parts[3]) + 1) % self.n)
            elif parts[2] == "pos":
                other = k.pos((int(parts[3]) + 1) % self.n, int(parts[4]))
            else:
                other = k.cmd((int(parts[3]) + 1) % self.n)
            if other != key:
                out.append(("replay_moved", other, data))
        return out

    def _queries(self, s, t: int) -> None:
        k = self.keys
        x, y = self.pos.get(0, self.agents[0])
        for name, sender in (("query77", 77), ("query_as", 1)):
            q = m.Discover(sender=sender, tick=t + 1, position=(x + 0.1, y), radius=1e6,
                           listen=[50.0] * 16)
            payloads = [m.encode(q)]
            if self.codec is not None and sender != int(self.codec.ring.me):
                payloads.append(self.codec.encode(q, key=k.discovery()))
            for p in payloads:
                for key in (f"{k.prefix}/tile/**",):
                    s.get(key, lambda reply: None, payload=p, timeout=1.0)
                    self.sent[name] += 1
                    self.queries += 1

    def _junk(self, s) -> None:
        k = self.keys
        mb, count = self.junk
        big = b"x" * (mb * 1024 * 1024)
        block = zenoh.CongestionControl.BLOCK  # all of it, not what zenoh may drop
        for _ in range(count):
            s.put(f"{k.prefix}/junk/blob", big, congestion_control=block)
            s.put(k.pos(0, 1), b'{"kind":"pos","pad":"' + b"y" * 200_000 + b'"}',
                  congestion_control=block)
            s.put(f"{k.prefix}/foo", b'{"kind":"world","status":"done"}', congestion_control=block)
            self.sent["junk"] += 3

    def run(self) -> None:
        try:
            with zenoh.open(self.conf) as s:
                # what the run sends, not its own forgeries
                sub = s.declare_subscriber("viscover/**", zenoh.handlers.Callback(
                    self._on_sample, indirect=False), allowed_origin=zenoh.Locality.REMOTE)
                while not self.stop_event.is_set() and (self.keys is None or
                                                        self.tick < self.start_tick):
                    self.stop_event.wait(0.01)
                junked = False
                tokens = [s.liveliness().declare_token(self.keys.alive_agent(i))
                          for i in [*self.absent, 77]]
                self.sent["tokens"] += len(tokens)
                while not self.stop_event.is_set():
                    t = self.tick
                    for name, key, payload in self._forgeries(t):
                        s.put(key, payload)
                        self.sent[name] += 1
                    self._queries(s, t)
                    if not junked:
                        self._junk(s)
                        junked = True
                    self.stop_event.wait(self.period)
                for tok in tokens:
                    tok.undeclare()
                sub.undeclare()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def stop(self) -> None:
        self.stop_event.set()
        self.join(timeout=30)
