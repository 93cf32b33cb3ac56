"""Reading recorded runs: every message of an MCAP, finished, cut short, or damaged.

The file is walked record by record along its own framing (opcode, length, content;
parsed with the mcap library's record types), so that whatever is wrong can be said
with where it is, and everything readable is still read:

* a chunk whose checksum or compression fails is skipped and reported with its offset;
  reading goes on with the next record;
* a file that ends inside a record, or without a footer, is *truncated* (worldsim was
  killed before it could finish the file): everything up to the last complete record;
* a file that does end with a footer and the closing magic was finished: a record whose
  length or opcode is damaged there is a *record error* at its offset, not a truncation,
  and reading goes on at the next chunk the summary section indexes (the summary's
  channels are read first, so a lost chunk does not take its channel declarations along;
  the summary is used only when its CRC holds);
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
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Message, Metadata,
                          Schema, Statistics)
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
    damaged: bool = False         # a record could not be read, in a file that was finished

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


#: opcode (1) + length (8) + summary_start (8) + summary_offset_start (8) + crc (4)
_FOOTER_SIZE = 1 + 8 + 20
#: MCAP's opcodes: 0x01..0x10 defined, 0x80..0xFF user records; the rest is damage
_KNOWN_OPCODES = set(range(0x01, 0x11))


@dataclass
class _Summary:
    """What the footer and the summary section say, when the file ends with them."""
    footer_at: int
    summary_start: int
    channels: dict[int, str]
    chunk_starts: list[int]
    message_count: int | None
    crc_ok: bool


def _read_summary(raw: bytes) -> _Summary | None:
    """The footer at the end of ``raw`` (before the closing magic) and the summary section
    it points to, or None when the file does not end with a footer (cut short). The
    summary repeats every channel and indexes every chunk: with it, a damaged record in
    the data section costs that record, not the channels declared in it, nor the rest."""
    at = len(raw) - len(MAGIC) - _FOOTER_SIZE
    if at < len(MAGIC) or not raw.endswith(MAGIC) or raw[at] != Opcode.FOOTER:
        return None
    if struct.unpack_from("<Q", raw, at + 1)[0] != 20:
        return None
    summary_start, _, crc = struct.unpack_from("<QQI", raw, at + 9)
    if summary_start == 0 or not len(MAGIC) <= summary_start <= at:
        return _Summary(at, at, {}, [], None, True)
    crc_ok = crc == 0 or zlib.crc32(raw[summary_start:at + 9 + 16]) == crc
    out = _Summary(at, summary_start, {}, [], None, crc_ok)
    if not crc_ok:  # damaged: nothing in it is trusted
        return out
    o = summary_start
    while o + 9 <= at:
        opcode = raw[o]
        (length,) = struct.unpack_from("<Q", raw, o + 1)
        content = raw[o + 9:o + 9 + length]
        try:
            if opcode == Opcode.CHANNEL:
                ch = _records_of(content, Channel.read)
                out.channels[ch.id] = ch.topic
            elif opcode == Opcode.CHUNK_INDEX:
                out.chunk_starts.append(_records_of(content, ChunkIndex.read).chunk_start_offset)
            elif opcode == Opcode.STATISTICS:
                out.message_count = _records_of(content, Statistics.read).message_count
        except Exception:  # noqa: BLE001 - the CRC held, so this is not damage: ignore
            pass
        o += 9 + length
    out.chunk_starts.sort()
    return out


def _first_end(raw: bytes) -> int:
    """Where the first recording in ``raw`` ends: after the first footer that is followed
    by the closing magic (two MCAPs concatenated: the first one's end), else the end."""
    at = raw.find(MAGIC, len(MAGIC))
    while at != -1:
        f = at - _FOOTER_SIZE
        if f >= len(MAGIC) and raw[f] == Opcode.FOOTER and \
                struct.unpack_from("<Q", raw, f + 1)[0] == 20:
            return at + len(MAGIC)
        at = raw.find(MAGIC, at + 1)
    return len(raw)


def _scan(raw: bytes, log: RunLog) -> None:
    """Walk the records from the first after the magic to the footer (see the module)."""
    first_end = _first_end(raw)
    summary = _read_summary(raw if first_end == len(raw) else raw[:first_end])
    # the summary's channels first: a chunk that declared a channel may be the damaged one
    channels: dict[int, str] = dict(summary.channels) if summary else {}
    expected = summary.message_count if summary else None
    offset = len(MAGIC)
    end = len(raw)
    footer_at = None
    data_end_crc = None
    if summary is not None and not summary.crc_ok:
        log.problems.append(f"summary section checksum mismatch (summary at offset "
                            f"{summary.summary_start}): its index and counts are not used")

    def take(msg: Message) -> None:
        topic = channels.get(msg.channel_id)
        if topic is None:
            log.missing_messages += 1  # a message of a channel that was never declared
            return
        log.add(Record(topic, msg.log_time, msg.publish_time, msg.data))

    def resync(at: int, why: str) -> int | None:
        """After a record whose framing is damaged, in a file that does end with a footer:
        say so (it is not a cut-short recording) and go on at the next indexed chunk."""
        nxt = [c for c in (summary.chunk_starts if summary else []) if c > at]
        if nxt:
            where = f"; reading on at the next chunk, offset {nxt[0]}"
        elif summary is not None and summary.crc_ok and summary.summary_start > at:
            nxt = [summary.summary_start]
            where = f"; reading on at the summary section, offset {nxt[0]}"
        else:
            where = "; nothing after it can be located"
        log.damaged = True
        log.problems.append(f"record error at offset {at}: {why} (the file ends with a valid "
                            f"footer: it is damaged, not cut short){where}")
        return nxt[0] if nxt else None

    while offset < end:
        if summary is not None and offset >= summary.footer_at:
            break  # the footer: read below
        if end - offset < 9:
            log.truncated = True
            log.problems.append(f"truncated at offset {offset}: {end - offset} bytes of a "
                                "record header (the recording did not finish)")
            break
        opcode = raw[offset]
        (length,) = struct.unpack_from("<Q", raw, offset + 1)
        start = offset + 9
        limit = summary.footer_at if summary is not None else end
        if start + length > limit:
            if summary is None and not raw.endswith(MAGIC):
                log.truncated = True
                log.problems.append(f"truncated at offset {offset}: a record of {length} bytes, "
                                    f"{end - start} left in the file (the recording did not "
                                    "finish)")
                break
            if summary is None:  # it ends like a finished file whose footer is damaged
                log.damaged = True
                log.problems.append(f"record error at offset {offset}: its length ({length} "
                                    "bytes) runs past the end of the file, which ends with "
                                    "the closing magic (damaged, not cut short); nothing after "
                                    "it can be located")
                break
            nxt = resync(offset, f"its length ({length} bytes) runs past the footer")
            if nxt is None:
                break
            offset = nxt
            continue
        if opcode not in _KNOWN_OPCODES and opcode < 0x80:
            if summary is not None:
                nxt = resync(offset, f"unknown opcode 0x{opcode:02x}")
                if nxt is None:
                    break
                offset = nxt
                continue
            log.problems.append(f"record error at offset {offset}: unknown opcode "
                                f"0x{opcode:02x}; skipped")
        content = raw[start:start + length]
        try:
            if opcode == Opcode.CHUNK:
                chunk = _records_of(content, Chunk.read)
                try:
                    inner = breakup_chunk(chunk, validate_crc=True)
                except Exception as exc:  # noqa: BLE001 - CRC, zstd, a torn inner record
                    log.unreadable_chunks += 1
                    log.damaged = True
                    what = "checksum error" if "crc" in str(exc).lower() else "record error"
                    log.problems.append(f"{what} at offset {offset}: chunk unreadable "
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
                if expected is None:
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
    if summary is not None and footer_at is None:  # the walk resynced past its footer
        footer_at = summary.footer_at
        offset = footer_at + _FOOTER_SIZE
    if footer_at is None:
        if log.damaged:
            pass
        elif raw.endswith(MAGIC) and end > 2 * len(MAGIC):
            log.damaged = True
            log.problems.append(f"no valid footer before the closing magic at offset "
                                f"{end - len(MAGIC)} (damaged, not cut short)")
        elif not log.truncated:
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
            log.problems.append(f"checksum error at offset {at}: the data section's CRC "
                                "does not match")
    if expected is not None:
        got = len(log.records) + len(log.views)
        log.missing_messages = max(log.missing_messages, expected - got)
        if expected > got:
            log.problems.append(f"{expected - got} of {expected} messages unreadable")
    else:
        # no statistics (cut short): the recorder's own count, written when it closed
        # (before its last chunk, which a cut may take), says how many bus messages it wrote
        wrote = log.metadata.get("recorder", {}).get("recorded", "")
        if wrote.isdigit() and int(wrote) > len(log.records):
            lost = int(wrote) - len(log.records)
            log.missing_messages = max(log.missing_messages, lost)
            log.problems.append(f"{lost} of the {wrote} messages the recorder wrote are not "
                                "in the file")
