"""recover(): rewrite a truncated or damaged trial log as an intact, indexed MCAP file."""

from __future__ import annotations

import logging
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Schema
from mcap.writer import CompressionType, Writer

import oio_slam
from oio_slam.errors import LogError
from oio_slam.io.log.layout import (
    _TYPED,
    RAW_ENCODING,
    RAW_PREFIX,
    _dumps,
    check_schema_versions,
)
from oio_slam.io.log.scan import _read_bytes, _scan, _topic_of
from oio_slam.io.schemas import SCHEMA_VERSION, SCHEMAS

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class RecoverReport:
    """What recover() salvaged.

    was_intact: the source was already an intact, indexed file (rewritten anyway).
    """

    src: Path
    dst: Path
    was_intact: bool
    truncated: bool
    n_messages: int
    n_attachments: int
    n_metadata: int
    n_corrupt_records: int
    bytes_unread: int
    topics: dict[str, int]
    problems: tuple[str, ...]
    bytes_skipped: int = 0

    def describe(self) -> str:
        state = "intact" if self.was_intact else ("truncated" if self.truncated else "damaged")
        lines = [
            (
                f"{self.src} ({state}) -> {self.dst}: {self.n_messages} messages, "
                f"{self.n_attachments} attachments, {self.n_metadata} metadata records kept; "
                f"{self.n_corrupt_records} damaged regions skipped ({self.bytes_skipped} B), "
                f"{self.bytes_unread} B of a cut record lost"
            ),
        ]
        lines += [f"  {t}: {n}" for t, n in sorted(self.topics.items())]
        return "\n".join(lines)


def recover(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], *, chunk_size: int = 32 * 1024
) -> RecoverReport:
    """Rewrite a (possibly truncated or corrupt) MCAP trial log `src` as an intact, indexed
    file `dst`, keeping every record that can be read, in the original order."""
    src_p, dst_p = Path(src), Path(dst)
    if src_p.resolve() == dst_p.resolve():
        raise LogError("recover writes a new file: give a destination different from the source")
    if not dst_p.parent.is_dir():
        raise LogError(f"cannot write {dst_p}: folder {dst_p.parent} does not exist")
    scan = _scan(_read_bytes(src_p))
    md = {m.name: dict(m.metadata) for m in scan.metadata}
    channel_meta = {ch.topic: dict(ch.metadata) for ch in scan.channels.values()}
    check_schema_versions(src_p, md.get("trial", {}), channel_meta)
    topic_of = _topic_of(scan)
    topics: Counter[str] = Counter()
    with open(dst_p, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"oio_slam {oio_slam.__version__} (recovered)")
        n_md = 0
        for rec in scan.metadata:
            if rec.name.startswith("channel."):
                continue
            w.add_metadata(rec.name, dict(rec.metadata))
            n_md += 1
        new_schema: dict[str, int] = {}
        new_channel: dict[int, int] = {}

        def channel_for(cid: int) -> int | None:
            if cid in new_channel:
                return new_channel[cid]
            ch = scan.channels.get(cid)
            if ch is not None:
                topic, enc, meta, sid = (
                    ch.topic,
                    ch.message_encoding,
                    dict(ch.metadata),
                    ch.schema_id,
                )
                schema = scan.schemas.get(sid) if sid else None
            elif cid in topic_of:  # channel record lost with a corrupt chunk: rebuild it
                topic = topic_of[cid]
                spec = _TYPED.get(topic)
                enc = RAW_ENCODING if topic.startswith(RAW_PREFIX) else "json"
                meta = {"oio_schema_version": str(SCHEMA_VERSION)}
                schema = (
                    None
                    if spec is None
                    else Schema(
                        id=-1, name=spec[0], encoding="jsonschema", data=_dumps(SCHEMAS[spec[0]])
                    )
                )
            else:
                return None
            new_sid = 0
            if schema is not None:
                if schema.name not in new_schema:
                    new_schema[schema.name] = w.register_schema(
                        schema.name, schema.encoding, bytes(schema.data)
                    )
                new_sid = new_schema[schema.name]
            new_cid = w.register_channel(
                topic=topic, message_encoding=enc, schema_id=new_sid, metadata=meta
            )
            w.add_metadata(
                f"channel.{new_cid}",
                {"topic": topic, "schema": "" if schema is None else schema.name, "encoding": enc},
            )
            new_channel[cid] = new_cid
            return new_cid

        n_msg = 0
        problems = list(scan.problems)
        for m in scan.messages:
            cid = channel_for(m.channel_id)
            if cid is None:
                problems.append(f"message on unknown channel {m.channel_id} dropped")
                continue
            w.add_message(
                cid,
                log_time=m.log_time,
                data=bytes(m.data),
                publish_time=m.publish_time,
                sequence=m.sequence,
            )
            topics[topic_of.get(m.channel_id, "?")] += 1
            n_msg += 1
        for a in scan.attachments:
            w.add_attachment(
                create_time=a.create_time,
                log_time=a.log_time,
                name=a.name,
                media_type=a.media_type,
                data=bytes(a.data),
            )
        w.finish()
    report = RecoverReport(
        src=src_p,
        dst=dst_p,
        was_intact=scan.indexed,
        truncated=not scan.footer,
        n_messages=n_msg,
        n_attachments=len(scan.attachments),
        n_metadata=n_md,
        n_corrupt_records=scan.n_corrupt_records,
        bytes_unread=scan.bytes_unread,
        topics=dict(topics),
        problems=tuple(problems),
        bytes_skipped=scan.bytes_skipped,
    )
    logger.info("%s", report.describe())
    return report
