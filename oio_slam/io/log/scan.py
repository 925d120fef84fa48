"""Scanning an MCAP trial log into its records, intact or damaged.

An intact file is read through mcap's own index. Otherwise a record-by-record pass keeps
every record that parses and resynchronises after damage:

- a record that does not parse (bad length, bad CRC, garbage) is skipped, and the pass looks
  for the next plausible record after it: a known opcode, a length that fits in the file,
  and content that decodes (a chunk's CRC and records, a message on a known channel whose
  JSON parses, a metadata or channel record that uses exactly its length). The offsets in an
  intact summary section (chunk, metadata and attachment indexes) are tried first;
- each damaged region is counted (n_corrupt_records) with its size (bytes_skipped);
- when nothing plausible follows, the file was cut there: the incomplete tail is
  bytes_unread and the file counts as truncated. A cut inside an uncompressed chunk keeps
  the chunk's complete records.
"""

from __future__ import annotations

import bisect
import io
import json
import logging
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import breakup_chunk

from oio_slam.errors import LogError
from oio_slam.io.log.layout import MAGIC

logger = logging.getLogger(__name__)

_HEADER = 9  # opcode (1 B) + record length (8 B)
_FOOTER_RECORD = _HEADER + 20
#: Opcodes defined by the MCAP specification (0x01..0x0F).
_KNOWN_OPCODES = frozenset(int(o) for o in Opcode)
#: Where a resynchronising pass may restart: opcode of a record we read, then a length below
#: 4 GiB (its four high bytes zero).
_RESYNC = re.compile(rb"[\x02\x03\x04\x05\x06\x09\x0c].{4}\x00\x00\x00\x00", re.DOTALL)


@dataclass(slots=True)
class _Scan:
    """Everything a pass over an MCAP file found, in file order."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    indexed: bool = False
    footer: bool = False
    n_corrupt_records: int = 0
    bytes_skipped: int = 0
    bytes_unread: int = 0
    problems: list[str] = field(default_factory=list)
    # channel id -> message encoding, from channel records and their metadata copies
    encodings: dict[int, str] = field(default_factory=dict)
    # the last chunk read: the message indexes after it must point into it
    last_chunk: Chunk | None = None


_PARSERS: dict[int, Callable[[ReadDataStream, int], Any]] = {
    Opcode.SCHEMA: lambda s, n: Schema.read(s),
    Opcode.CHANNEL: lambda s, n: Channel.read(s),
    Opcode.MESSAGE: lambda s, n: Message.read(s, n),
    Opcode.CHUNK: lambda s, n: Chunk.read(s),
    Opcode.METADATA: lambda s, n: Metadata.read(s),
    Opcode.ATTACHMENT: lambda s, n: Attachment.read(s),
    Opcode.FOOTER: lambda s, n: Footer.read(s),
}


def _read_bytes(path: Path) -> bytes:
    if not path.exists():
        raise LogError(f"trial log {path} does not exist")
    if not path.is_file():
        raise LogError(f"trial log {path} is not a file")
    try:
        buf = path.read_bytes()
    except OSError as e:
        raise LogError(f"cannot read trial log {path}: {e}") from e
    if len(buf) < len(MAGIC) or buf[: len(MAGIC)] != MAGIC:
        if len(buf) < len(MAGIC) and MAGIC.startswith(buf):
            raise LogError(f"trial log {path} is empty or truncated before its header")
        raise LogError(f"{path} is not an MCAP file (bad magic): is it a trial log?")
    return buf


def _scan_indexed(buf: bytes) -> _Scan | None:
    """Read an intact, indexed file with mcap's own reader; None if that is not possible."""
    if len(buf) < 2 * len(MAGIC) + _FOOTER_RECORD or buf[-len(MAGIC) :] != MAGIC:
        return None
    try:
        reader = make_reader(io.BytesIO(buf), validate_crcs=True)
        summary = reader.get_summary()
        if summary is None:
            return None
        out = _Scan(indexed=True, footer=True)
        out.schemas = dict(summary.schemas)
        out.channels = dict(summary.channels)
        for _schema, _channel, message in reader.iter_messages(log_time_order=False):
            out.messages.append(message)
        out.metadata = list(reader.iter_metadata())
        out.attachments = list(reader.iter_attachments())
        return out
    except Exception as e:  # noqa: BLE001 - any failure means: use the tolerant scan
        logger.warning(
            "indexed read failed (%s: %s); scanning the file record by record",
            type(e).__name__,
            e,
        )
        return None


def _summary_offsets(buf: bytes) -> list[int]:
    """Record offsets listed in the summary section (chunk, metadata and attachment
    indexes), when the footer and summary are intact; [] otherwise."""
    size = len(buf)
    at = size - len(MAGIC) - _FOOTER_RECORD
    if at < len(MAGIC) or buf[-len(MAGIC) :] != MAGIC:
        return []
    opcode, length = struct.unpack_from("<BQ", buf, at)
    if opcode != Opcode.FOOTER or length != 20:
        return []
    (summary_start,) = struct.unpack_from("<Q", buf, at + _HEADER)
    if not (len(MAGIC) < summary_start < at):
        return []
    readers = {
        Opcode.CHUNK_INDEX: lambda s: ChunkIndex.read(s).chunk_start_offset,
        Opcode.METADATA_INDEX: lambda s: MetadataIndex.read(s).offset,
        Opcode.ATTACHMENT_INDEX: lambda s: AttachmentIndex.read(s).offset,
    }
    offsets: list[int] = []
    pos = summary_start
    try:
        while pos < at:
            opcode, length = struct.unpack_from("<BQ", buf, pos)
            end = pos + _HEADER + length
            if end > at:
                return []
            read = readers.get(opcode)
            if read is not None:
                offsets.append(int(read(ReadDataStream(io.BytesIO(buf[pos + _HEADER : end])))))
            pos = end
    except Exception:  # noqa: BLE001 - a damaged summary gives no offsets; the scan still runs
        return []
    return sorted(o for o in offsets if len(MAGIC) <= o < summary_start)


#: Records read only to check them (indexes, summary): their readers.
_CHECKED: dict[int, Callable[[Any], Any]] = {
    Opcode.HEADER: Header.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
    Opcode.DATA_END: DataEnd.read,
}


def _fits(buf: bytes, pos: int) -> bool:
    """Can a record start at pos: the end of the file, the closing magic, or a header of a
    known opcode with a length below 4 GiB (it may run past the end: the file was cut)?"""
    size = len(buf)
    if pos == size or (pos + len(MAGIC) == size and buf[pos:] == MAGIC):
        return True
    if pos >= size or buf[pos] not in _KNOWN_OPCODES:
        return False
    if pos + _HEADER > size:
        return True  # cut inside the header
    (length,) = struct.unpack_from("<Q", buf, pos + 1)
    return length < 1 << 32


def _check_skipped(buf: bytes, pos: int, opcode: int, length: int, out: _Scan) -> None:
    """Raise unless the record at pos, which is skipped (not kept), reads back exactly; a
    message index must also point into the chunk before it. A damaged file can keep a
    record's length intact while its body lost or gained bytes: these checks catch that."""
    read = _CHECKED.get(opcode)
    if read is None:
        return  # an opcode of a later MCAP version: only its length can be checked
    stream = ReadDataStream(io.BytesIO(buf[pos + _HEADER : pos + _HEADER + length]))
    record = read(stream)
    if stream.count != length:
        raise ValueError(f"record uses {stream.count} of its {length} B")
    chunk = out.last_chunk
    if isinstance(record, MessageIndex) and chunk is not None:
        for t, offset in record.records:
            if not (
                chunk.message_start_time <= t <= chunk.message_end_time
                and offset < chunk.uncompressed_size
            ):
                raise ValueError(f"message index entry ({t}, {offset}) is not in its chunk")


def _parse(buf: bytes, pos: int, out: _Scan, *, strict: bool) -> tuple[int, list[Any]]:
    """Parse the record at pos -> (end offset, records it holds). Raises on a record that
    does not parse. strict (resynchronising): the content must also be plausible."""
    size = len(buf)
    if pos + _HEADER > size:
        raise _Cut(f"truncated inside a record header at byte {pos}")
    opcode, length = struct.unpack_from("<BQ", buf, pos)
    end = pos + _HEADER + length
    if end > size:
        raise _Cut(
            f"record at byte {pos} (opcode 0x{opcode:02x}) needs {length} B, "
            f"{size - pos - _HEADER} B left"
        )
    parser = _PARSERS.get(opcode)
    if parser is None:
        # index and summary records, and opcodes of later MCAP versions: skipped by length,
        # provided they check and a record (or the end of the file) follows
        if strict:
            raise ValueError(f"opcode 0x{opcode:02x} is not a record to resynchronise on")
        _check_skipped(buf, pos, opcode, length, out)
        if not _fits(buf, end):
            raise ValueError(
                f"opcode 0x{opcode:02x} with length {length} is not followed by a record"
            )
        return end, []
    stream = ReadDataStream(io.BytesIO(buf[pos + _HEADER : end]))
    record = parser(stream, length)
    if isinstance(record, Chunk):
        records: list[Any] = list(breakup_chunk(record, validate_crc=True))
    else:
        records = [record]
        if not strict and not isinstance(record, Footer) and not _fits(buf, end):
            # no CRC covers it: its length is only believed if a record follows
            raise ValueError(f"record of opcode 0x{opcode:02x} is not followed by a record")
    if strict:
        _check_plausible(record, stream, length, out)
    if isinstance(record, Chunk):
        out.last_chunk = record
    return end, records


def _check_plausible(record: Any, stream: ReadDataStream, length: int, out: _Scan) -> None:
    if not isinstance(record, Message) and stream.count != length:
        raise ValueError(f"record uses {stream.count} of its {length} B")
    if isinstance(record, Chunk) and record.uncompressed_crc == 0:
        raise ValueError("chunk without a CRC cannot be trusted after damage")
    if isinstance(record, Message):
        enc = out.encodings.get(record.channel_id)
        if enc is None:
            raise ValueError(f"message on unknown channel {record.channel_id}")
        if enc == "json":
            json.loads(record.data)


class _Cut(Exception):  # noqa: N818 (control flow, not an error)
    """The file ends inside this record."""


_IN_CHUNK = {Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read}


def _salvage_cut_chunk(buf: bytes, pos: int, out: _Scan) -> bool:
    """The file ends inside the chunk at pos: if the chunk is uncompressed, keep its complete
    records (its CRC covers the whole chunk, so it cannot be checked) and count the rest as
    unread. False, keeping nothing, when it is compressed (nothing can be read from part of
    it) or when its records do not run to the end of the file (then its length was damaged,
    not cut, and the caller resynchronises)."""
    size = len(buf)
    p = pos + _HEADER + 8 + 8 + 8 + 4  # message start/end time, uncompressed size, CRC
    if p + 4 > size:
        return False
    (n_comp,) = struct.unpack_from("<I", buf, p)
    if n_comp != 0:
        return False
    p += 4 + 8  # empty compression string, records length
    records: list[Any] = []
    while p + _HEADER <= size:
        opcode, length = struct.unpack_from("<BQ", buf, p)
        end = p + _HEADER + length
        if end > size:
            break  # the record the file was cut in
        if opcode != Opcode.MESSAGE and opcode not in _IN_CHUNK:
            return False
        stream = ReadDataStream(io.BytesIO(buf[p + _HEADER : end]))
        try:
            if opcode == Opcode.MESSAGE:
                records.append(Message.read(stream, length))
            else:
                records.append(_IN_CHUNK[opcode](stream))
        except Exception:  # noqa: BLE001 - not a chunk's record: the length was damaged
            return False
        p = end
    _take(out, records)
    kept = len(records)
    out.bytes_unread = size - p
    out.problems.append(
        f"truncated inside the uncompressed chunk at byte {pos}: kept its {kept} complete "
        f"records, {size - p} B unread"
    )
    return True


def _take(out: _Scan, records: list[Any]) -> None:
    for record in records:
        if isinstance(record, Message):
            out.messages.append(record)
        elif isinstance(record, Channel):
            out.channels[record.id] = record
            out.encodings[record.id] = record.message_encoding
        elif isinstance(record, Schema):
            out.schemas[record.id] = record
        elif isinstance(record, Metadata):
            out.metadata.append(record)
            if record.name.startswith("channel."):
                try:
                    cid = int(record.name.split(".", 1)[1])
                except ValueError:
                    continue
                out.encodings.setdefault(cid, record.metadata.get("encoding", ""))
        elif isinstance(record, Attachment):
            out.attachments.append(record)
        elif isinstance(record, Footer):
            out.footer = True


def _resync(
    buf: bytes, start: int, out: _Scan, known: list[int]
) -> tuple[int, tuple[int, list[Any]]] | None:
    """The first plausible record at or after `start` -> (its offset, (end, records)); None
    if there is none. Offsets from the summary section are tried first."""
    limit = len(buf)
    for off in known[bisect.bisect_left(known, start) :]:
        try:
            parsed = _parse(buf, off, out, strict=True)
        except Exception as e:  # noqa: BLE001 - an index entry into damaged bytes: scan instead
            logger.debug("summary offset %d is not a valid record (%s)", off, e)
            continue
        limit = off
        found: tuple[int, tuple[int, list[Any]]] | None = (off, parsed)
        break
    else:
        found = None
    m = _RESYNC.search(buf, start, limit)
    while m is not None:
        try:
            return m.start(), _parse(buf, m.start(), out, strict=True)
        except Exception:  # noqa: BLE001 - not a record: keep looking
            m = _RESYNC.search(buf, m.start() + 1, limit)
    return found


def _scan_stream(buf: bytes) -> _Scan:
    """Tolerant record-by-record pass (see the module docstring)."""
    out = _Scan()
    known = _summary_offsets(buf)
    pos, size = len(MAGIC), len(buf)
    while pos < size and not out.footer:
        try:
            pos, records = _parse(buf, pos, out, strict=False)
            _take(out, records)
            continue
        except _Cut as e:
            if buf[pos] == Opcode.CHUNK and _salvage_cut_chunk(buf, pos, out):
                break
            cut, why = True, str(e)
        except Exception as e:  # noqa: BLE001 - a damaged record is counted and skipped
            cut, why = False, f"corrupt record at byte {pos}: {type(e).__name__}: {e}"
        found = _resync(buf, pos + 1, out, known)
        if found is None:
            if cut:  # nothing valid after it: the file really ends inside this record
                out.bytes_unread = size - pos
                out.problems.append(f"truncated: {why}")
            else:
                out.n_corrupt_records += 1
                out.bytes_skipped += size - pos
                out.problems.append(f"{why}; no record follows: {size - pos} B skipped")
            break
        nxt, (end, records) = found
        out.n_corrupt_records += 1
        out.bytes_skipped += nxt - pos
        if cut:  # a record follows: the length was damage, not the end of the file
            why = f"damaged record length: {why}"
        out.problems.append(f"{why}; skipped {nxt - pos} B, resynchronised at byte {nxt}")
        _take(out, records)
        pos = end
    return out


def _scan(buf: bytes) -> _Scan:
    return _scan_indexed(buf) or _scan_stream(buf)


def _topic_of(scan: _Scan) -> dict[int, str]:
    """channel id -> topic, from the channel records or else their metadata copies."""
    topics = {cid: ch.topic for cid, ch in scan.channels.items()}
    for md in scan.metadata:
        if md.name.startswith("channel."):
            try:
                cid = int(md.name.split(".", 1)[1])
            except ValueError:
                continue
            topics.setdefault(cid, md.metadata.get("topic", ""))
    return topics
