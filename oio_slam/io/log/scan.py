"""Scanning an MCAP trial log into its records, intact or damaged.

An intact file is read through mcap's index. Otherwise a record-by-record pass keeps every
record that parses and skips (and counts) what does not.
"""

from __future__ import annotations

import io
import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Footer,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk

from oio_slam.errors import LogError
from oio_slam.io.log.layout import MAGIC

logger = logging.getLogger(__name__)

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
    bytes_unread: int = 0
    problems: list[str] = field(default_factory=list)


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
    if len(buf) < 2 * len(MAGIC) + 29 or buf[-len(MAGIC):] != MAGIC:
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
        logger.warning("indexed read failed (%s: %s); scanning the file record by record", type(e).__name__, e)
        return None


def _scan_stream(buf: bytes) -> _Scan:
    """Tolerant record-by-record pass: keeps every complete, valid record; skips a record
    whose bytes do not parse or whose chunk CRC fails (counted); stops at a truncation."""
    out = _Scan()
    pos, size = len(MAGIC), len(buf)
    view = memoryview(buf)
    while pos < size:
        if pos + 9 > size:
            out.bytes_unread = size - pos
            out.problems.append(f"truncated inside a record header at byte {pos}")
            break
        opcode, length = struct.unpack_from("<BQ", buf, pos)
        end = pos + 9 + length
        if end > size:
            out.bytes_unread = size - pos
            out.problems.append(
                f"truncated: record at byte {pos} (opcode 0x{opcode:02x}) needs {length} B, "
                f"{size - pos - 9} B left"
            )
            break
        parser = _PARSERS.get(opcode)
        if parser is not None:
            try:
                record = parser(ReadDataStream(io.BytesIO(view[pos + 9 : end])), length)
                _take(out, record)
            except Exception as e:  # noqa: BLE001 - a corrupt record is counted and skipped
                out.n_corrupt_records += 1
                out.problems.append(f"corrupt record at byte {pos} (opcode 0x{opcode:02x}): {type(e).__name__}: {e}")
            if out.footer:
                break
        pos = end
    return out


def _take(out: _Scan, record: Any) -> None:
    if isinstance(record, Chunk):
        for r in breakup_chunk(record, validate_crc=True):
            _take(out, r)
    elif isinstance(record, Message):
        out.messages.append(record)
    elif isinstance(record, Channel):
        out.channels[record.id] = record
    elif isinstance(record, Schema):
        out.schemas[record.id] = record
    elif isinstance(record, Metadata):
        out.metadata.append(record)
    elif isinstance(record, Attachment):
        out.attachments.append(record)
    elif isinstance(record, Footer):
        out.footer = True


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
