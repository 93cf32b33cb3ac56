"""Recording the messages of a run to MCAP: its known channels, not the noise.

Only the run's channels are recorded (the keys of ``protocol.keys``: ``state/<I>``,
``cmd/<I>``, ``pos/<J>/<I>``, ``stats/<I>``, ``disc/<I>`` for ids of the run's roster,
and ``world``, ``tick``, ``density``), only payloads up to the protocol's size limit, and
with an authenticating codec only payloads whose tag verifies; what is recorded is the
checked body (plain JSON: tags and keys stay out of the file); a payload identical to
one of the last ``DEDUP_WINDOW`` recorded on its key (a replay, or a resend after a
router restart, which receivers ignore too) is recorded once. Everything else is
dropped and counted (:meth:`Recorder.counts`: ``junk``, ``oversized``,
``unauthenticated``, ``duplicates``); the counts go into the MCAP's ``recorder`` metadata when it is
finished, and into worldsim's summary.

One channel per zenoh key (topic = the key), JSON message encoding, the schema of the
pydantic model for that kind of key (JSON Schema), zstd chunks. ``log_time`` is the
receive time and ``publish_time`` the sender's ``stamp_ns`` (both ns since the epoch).
The scenario and run parameters go in as MCAP metadata.

Crash safety: :meth:`Recorder.close` finishes the file (summary, footer); worldsim calls
it on normal exit and on SIGTERM/SIGINT. After a SIGKILL there is no summary, but small
chunks are flushed to disk as they fill, so the plain ``mcap`` library's non-seeking
reader (``mcap.reader.NonSeekingReader``) gets back every complete chunk: everything
up to the last fraction of a second. ``tools.mcap_io.read_messages`` does that.
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading
import time

from mcap.writer import CompressionType, Writer

from viscover.protocol import messages as m
from viscover.protocol.codec import PLAIN
from viscover.protocol.keys import RunKeys

__all__ = ["Recorder", "SCHEMA_FOR_KIND", "run_metadata"]

log = logging.getLogger("worldsim.recorder")

SCHEMA_FOR_KIND = {
    "state": m.State, "cmd": m.Command, "pos": m.Position, "stats": m.Stats,
    "disc": m.DiscoveryRecord, "world": m.World, "tick": m.TickSummary,
    "density": m.DensityUpdate, "frontier": m.Frontier, "view": m.View,
}

#: Payloads remembered per key to recognise a copy (a replay or a resend).
DEDUP_WINDOW = 256

_CHANNEL = re.compile(r"(?:(?:state|cmd|stats|disc)/(\d{1,9})"
                      r"|(?:pos|frontier|view)/(\d{1,9})/(\d{1,9})|world|tick|density)")


def run_metadata(scenario, keys: RunKeys, *, mode: str, steps: int,
                 extra: dict | None = None) -> dict[str, dict[str, str]]:
    """The MCAP metadata of a run, the same for every transport: the scenario (its JSON)
    and the run's parameters."""
    run = {k: str(v) for k, v in (extra or {}).items()}
    run.update({"run_id": keys.run, "mode": mode, "steps": str(steps)})
    return {"scenario": {"json": scenario.model_dump_json()}, "run": run}


class Recorder:
    """Thread-safe MCAP recorder: ``put`` from callbacks, a writer thread does the I/O."""

    def __init__(self, path, keys: RunKeys, *, metadata: dict[str, dict[str, str]] | None = None,
                 chunk_size: int = 32 * 1024, problem=None, codec=PLAIN,
                 roster: int | None = None, max_payload: int | None = None):
        """``codec``: checks each payload's tag (its own instance: it runs on the writer
        thread); ``roster``: agent ids 0..roster-1 are of the run (None: any id);
        ``max_payload``: the largest payload recorded (default: the protocol's limit,
        plus the tag when authenticated)."""
        self.keys = keys
        self._prefix = keys.prefix + "/"
        self._codec = codec
        self._roster = roster
        if max_payload is None:
            from viscover.protocol.auth import MAX_SEALED, MAX_SEALED_VIEW

            max_payload = MAX_SEALED if codec.authenticated else m.MAX_PAYLOAD
            self._max_view = MAX_SEALED_VIEW if codec.authenticated else m.VIEW_PAYLOAD
        else:
            self._max_view = max_payload
        self._max = max_payload
        self._view_prefix = self._prefix + "view/"
        self._dropped = {"junk": 0, "oversized": 0, "unauthenticated": 0, "duplicates": 0}
        self._recent: dict[str, tuple[set, list]] = {}
        self._fh = open(path, "wb")
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="viscover")
        for name, data in (metadata or {}).items():
            self._w.add_metadata(name, data)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        # the typed Foxglove scene (worldsim.foxglove), derived from what is recorded
        self._scene = None
        if problem is not None:
            from viscover.worldsim.foxglove import McapSceneWriter

            self._scene = McapSceneWriter(self._w, problem)
        self._seq = 0
        self._q: queue.Queue = queue.Queue()
        self._closed = False
        self.count = 0
        self._thread = threading.Thread(target=self._loop, name="mcap-writer", daemon=True)
        self._thread.start()

    def known(self, key: str) -> bool:
        """A channel of this run (``protocol.keys``), for an id of its roster."""
        if not key.startswith(self._prefix):
            return False
        mt = _CHANNEL.fullmatch(key, len(self._prefix))
        if mt is None:
            return False
        if self._roster is not None:
            return all(g is None or int(g) < self._roster for g in mt.groups())
        return True

    def put(self, key: str, data: bytes, log_time: int | None = None) -> None:
        """Queue one message (any thread). Junk channels and oversized payloads are
        dropped here, before they cost memory; tags are checked on the writer thread."""
        if self._closed:
            return
        if not self.known(key):
            self._dropped["junk"] += 1
            return
        if len(data) > (self._max_view if key.startswith(self._view_prefix) else self._max):
            self._dropped["oversized"] += 1
            return
        self._q.put((key, data, log_time or time.time_ns()))

    def counts(self) -> dict[str, int]:
        """Messages recorded and dropped (by reason) so far."""
        return {"recorded": self.count, **self._dropped}

    def _schema_id(self, kind: str | None) -> int:
        if kind in SCHEMA_FOR_KIND:
            model = SCHEMA_FOR_KIND[kind]
            name, schema = f"viscover.{model.__name__}", model.model_json_schema()
        else:
            return 0  # no schema: raw payloads on unknown keys are kept as they came
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._w.register_schema(name=name, encoding="jsonschema",
                                          data=json.dumps(schema).encode())
            self._schemas[name] = sid
        return sid

    def _channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            kind = self.keys.kind(key)
            cid = self._w.register_channel(topic=key, message_encoding="json",
                                           schema_id=self._schema_id(kind))
            self._channels[key] = cid
        return cid

    def _copy(self, key: str, data: bytes) -> bool:
        """True if ``data`` is one of the last payloads recorded on ``key``."""
        seen, order = self._recent.setdefault(key, (set(), []))
        h = hash(data)
        if h in seen:
            return True
        seen.add(h)
        order.append(h)
        if len(order) > DEDUP_WINDOW:
            seen.discard(order.pop(0))
        return False

    def _write(self, key: str, data: bytes, log_time: int) -> None:
        raw = data
        if self._codec.authenticated:
            try:
                data, _ = self._codec.open(data, key=key)
            except m.DecodeError:
                self._dropped["unauthenticated"] += 1
                return
        if self._copy(key, raw):
            self._dropped["duplicates"] += 1
            return
        publish = log_time
        i = data.find(b'"stamp_ns":', 0, 80)  # our encoder puts it near the front
        if i >= 0:
            j = i + 11
            k = j
            while k < len(data) and k < j + 24 and data[k:k + 1].isdigit():
                k += 1
            if k > j:
                publish = int(data[j:k]) or log_time
        self._seq += 1
        self._w.add_message(self._channel(key), log_time=log_time, data=data,
                            publish_time=max(publish, 0), sequence=self._seq)
        self.count += 1
        if self._scene is not None:
            try:
                self._scene.on_record(key, data, log_time)
            except Exception:  # noqa: BLE001 - the view must never stop the recording
                log.exception("could not write the Foxglove scene; leaving it out")
                self._scene = None

    def _loop(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._q.get(timeout=0.1)
            except queue.Empty:
                item = None
            if item is StopIteration:
                break
            if item is not None:
                try:
                    self._write(*item)
                except Exception:  # noqa: BLE001 - a bad record must not kill recording
                    log.exception("could not record a message on %s", item[0])
            if time.monotonic() - last_flush > 0.2:
                self._fh.flush()
                last_flush = time.monotonic()

    def close(self) -> None:
        """Drain, finish the MCAP (summary and footer) and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._q.put(StopIteration)
        self._thread.join(timeout=30)
        try:
            if self._scene is not None:
                try:
                    self._scene.close()
                except Exception:  # noqa: BLE001
                    log.exception("could not finish the Foxglove scene")
            self._w.add_metadata("recorder", {k: str(v) for k, v in self.counts().items()})
            self._w.finish()
        finally:
            self._fh.close()
