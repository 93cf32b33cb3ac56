"""Reading recorded runs: every message of an MCAP, finished or cut short by a crash.

A finished file is read through its index (``make_reader``). A file without a summary
(worldsim was SIGKILLed) is read with the plain library's ``NonSeekingReader`` from the
start up to the last complete record; the caller gets a warning flag.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

__all__ = ["Record", "RunLog", "read_run", "NotAnMcap"]

MAGIC = b"\x89MCAP0\r\n"


class NotAnMcap(ValueError):
    """The file is not an MCAP, or holds no viscover channel."""


@dataclass(frozen=True)
class Record:
    topic: str
    log_time: int
    publish_time: int
    data: bytes

    @property
    def kind(self) -> str:
        parts = self.topic.split("/")
        return parts[2] if len(parts) > 2 else ""

    def json(self):
        return json.loads(self.data)


@dataclass
class RunLog:
    path: str
    records: list[Record] = field(default_factory=list)     # the run's bus traffic
    views: list[Record] = field(default_factory=list)       # derived (the Foxglove scene)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    run_id: str = ""

    def add(self, rec: Record) -> None:
        """File a record: bus traffic (``viscover/<run>/...``) or a derived view."""
        (self.records if rec.topic.startswith("viscover/") else self.views).append(rec)

    def by_kind(self, kind: str) -> list[Record]:
        return [r for r in self.records if r.kind == kind]

    @property
    def scenario_json(self) -> dict | None:
        s = self.metadata.get("scenario", {}).get("json")
        return json.loads(s) if s else None


def read_run(path) -> RunLog:
    """All messages of a recorded run, in file order. Raises NotAnMcap."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise NotAnMcap(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not raw.startswith(MAGIC):
        raise NotAnMcap(f"{path}: not an MCAP file (bad magic)")
    log = RunLog(path=str(path))
    try:
        reader = make_reader(io.BytesIO(raw))
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            log.add(Record(channel.topic, msg.log_time, msg.publish_time, msg.data))
        for md in reader.iter_metadata():
            log.metadata[md.name] = dict(md.metadata)
    except (McapError, EOFError, ValueError, KeyError, AssertionError, Exception):  # noqa: BLE001
        log.records.clear()
        log.views.clear()
        log.metadata.clear()
        log.truncated = True
        _read_stream(raw, log)
    topics = {r.topic for r in log.records}
    vis = [t for t in topics if t.startswith("viscover/")]
    if not vis:
        raise NotAnMcap(f"{path}: no viscover channels in this MCAP"
                        + (" (truncated before the first message)" if log.truncated else ""))
    log.run_id = vis[0].split("/")[1]
    return log


def _read_stream(raw: bytes, log: RunLog) -> None:
    """Non-seeking read up to the last readable record (a crash-truncated file)."""
    reader = NonSeekingReader(io.BytesIO(raw), validate_crcs=False)
    try:
        # file order: sorting by log time would read to the (missing) end first
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            log.add(Record(channel.topic, msg.log_time, msg.publish_time, msg.data))
    except Exception:  # noqa: BLE001 - the tail of a crashed file is garbage by nature
        pass
    try:
        for md in NonSeekingReader(io.BytesIO(raw), validate_crcs=False).iter_metadata():
            log.metadata[md.name] = dict(md.metadata)
    except Exception:  # noqa: BLE001
        pass
