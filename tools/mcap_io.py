"""Reading recorded runs: every message of an MCAP, finished, cut short, or damaged.

The file is walked record by record along its own framing (opcode, length, content;
parsed with the mcap library's record types), so that whatever is wrong can be said
with where it is, and everything readable is still read:

* a chunk whose checksum or compression fails is skipped and reported with its offset;
  reading goes on with the next record;
* a file that ends inside a record, or without a footer, is *truncated* (worldsim was
  killed before it could finish the file): everything up to the last complete record;
* the summary's statistics give the number of messages the file should hold, so the
  number that could not be read is known;
* bytes after the footer's closing magic are trailing data (another recording
  appended, say), reported and not read.

``RunLog.problems`` lists what was found, one line each.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import struct
import zlib

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema, Statistics
from mcap.stream_reader import breakup_chunk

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
    problems: list[str] = field(default_factory=list)  # what was wrong, one line each
    unreadable_chunks: int = 0
    missing_messages: int = 0     # the statistics' count minus what could be read
    trailing_bytes: int = 0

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
    _scan(raw, log)
    topics = {r.topic for r in log.records}
    vis = [t for t in topics if t.startswith("viscover/")]
    if not vis:
        raise NotAnMcap(f"{path}: no viscover channels in this MCAP"
                        + (f" ({log.problems[0]})" if log.problems else ""))
    log.run_id = vis[0].split("/")[1]
    return log


def _records_of(content: bytes, parse):
    return parse(ReadDataStream(io.BytesIO(content)))


def _scan(raw: bytes, log: RunLog) -> None:
    """Walk the records from the first after the magic to the footer (see the module)."""
    channels: dict[int, str] = {}
    expected = None
    offset = len(MAGIC)
    end = len(raw)
    footer_at = None
    data_end_crc = None

    def take(msg: Message) -> None:
        topic = channels.get(msg.channel_id)
        if topic is None:
            log.missing_messages += 1  # a message of a channel that was never declared
            return
        log.add(Record(topic, msg.log_time, msg.publish_time, msg.data))

    while offset < end:
        if end - offset < 9:
            log.truncated = True
            log.problems.append(f"truncated at offset {offset}: {end - offset} bytes of a "
                                "record header (the recording did not finish)")
            break
        opcode = raw[offset]
        (length,) = struct.unpack_from("<Q", raw, offset + 1)
        start = offset + 9
        if start + length > end:
            log.truncated = True
            log.problems.append(f"truncated at offset {offset}: a record of {length} bytes, "
                                f"{end - start} left in the file (the recording did not finish)")
            break
        content = raw[start:start + length]
        try:
            if opcode == Opcode.CHUNK:
                chunk = _records_of(content, Chunk.read)
                try:
                    inner = breakup_chunk(chunk, validate_crc=True)
                except Exception as exc:  # noqa: BLE001 - CRC, zstd, a torn inner record
                    log.unreadable_chunks += 1
                    log.problems.append(f"chunk at offset {offset} unreadable "
                                        f"({type(exc).__name__}: {str(exc)[:80]}); skipped")
                    inner = []
                for rec in inner:
                    if isinstance(rec, Channel):
                        channels[rec.id] = rec.topic
                    elif isinstance(rec, Message):
                        take(rec)
            elif opcode == Opcode.CHANNEL:
                rec = _records_of(content, Channel.read)
                channels[rec.id] = rec.topic
            elif opcode == Opcode.MESSAGE:
                take(Message.read(ReadDataStream(io.BytesIO(content)), length))
            elif opcode == Opcode.METADATA:
                md = _records_of(content, Metadata.read)
                log.metadata[md.name] = dict(md.metadata)
            elif opcode == Opcode.STATISTICS:
                expected = _records_of(content, Statistics.read).message_count
            elif opcode == Opcode.DATA_END:
                data_end_crc = (_records_of(content, DataEnd.read).data_section_crc, offset)
            elif opcode == Opcode.FOOTER:
                _records_of(content, Footer.read)
                footer_at = offset
            elif opcode == Opcode.SCHEMA:
                _records_of(content, Schema.read)
        except Exception as exc:  # noqa: BLE001 - a record that does not parse
            log.problems.append(f"record error at offset {offset} (opcode 0x{opcode:02x}: "
                                f"{type(exc).__name__}); skipped")
        offset = start + length
        if footer_at is not None:
            break
    if footer_at is None:
        if not log.truncated:
            log.truncated = True
            log.problems.append(f"truncated at offset {end}: no footer (the recording did not "
                                "finish)")
    else:
        closing = offset + len(MAGIC)
        if raw[offset:closing] != MAGIC:
            log.problems.append(f"no closing magic after the footer at offset {footer_at}")
        elif closing < end:
            log.trailing_bytes = end - closing
            log.problems.append(f"trailing data after the footer: {end - closing} bytes from "
                                f"offset {closing} (another recording appended?) not read")
    if data_end_crc is not None and data_end_crc[0] != 0:
        crc, at = data_end_crc
        if zlib.crc32(raw[:at]) != crc:
            log.problems.append(f"data section checksum mismatch (data end at offset {at})")
    if expected is not None:
        got = len(log.records) + len(log.views)
        log.missing_messages = max(log.missing_messages, expected - got)
        if expected > got:
            log.problems.append(f"{expected - got} of {expected} messages unreadable")
