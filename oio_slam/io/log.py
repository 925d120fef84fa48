"""Trial logs: one MCAP file per trial, crash-safe, readable by other MCAP tools.

Layout (docs/log-format.md is the full reference):

- typed channels, message encoding ``json``, schema encoding ``jsonschema``
  (oio_slam.io.schemas): /arm/joint_state, /nose/sample, /frontend/observation,
  /estimator/step, /estimator/bank, /control/command, /sim/truth, /trial/summary;
- raw device bytes on schemaless channels /raw/<source>, exactly as received;
- metadata records: "trial" (schema_version, versions, t0_wall_ns), "user" (the caller's
  metadata, JSON per value), "robot" (URDF name/path), "channel.<id>" (a copy of each
  channel's topic and schema outside the chunks, so a corrupt chunk does not orphan a topic);
- attachments: config (TOML or JSON), URDF, calibration, anything given to attach().

log_time of every message = t0_wall_ns + round(t_s * 1e9): trial time in nanoseconds,
anchored to the wall clock when the writer opened. The exact float t_s is in the payload.

Crash safety: chunks of `chunk_size` bytes (32 KiB by default) and a flush of the open chunk
whenever `flush_interval_s` of wall time has passed since the last one, so a kill -9 loses at
most about flush_interval_s of records (plus whatever the OS loses on power failure unless
fsync=True). Such a file has no footer; TrialLogReader then falls back to a record-by-record
scan that keeps every complete chunk, and recover() rewrites it indexed.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import re
import struct
import threading
import time
import tomllib
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import tomli_w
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
from mcap.writer import CompressionType, Writer

import oio_slam
from oio_slam.errors import LogError
from oio_slam.io import records as rec
from oio_slam.io.records import CommandRecord, GroundTruth, RawBytes
from oio_slam.io.schemas import SCHEMA_VERSION, SCHEMAS
from oio_slam.types import JointState, LandmarkBank, Observation, SensorSample, Step

logger = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
RAW_ENCODING = "application/octet-stream"
RAW_PREFIX = "/raw/"

#: Topic of each typed record.
TOPIC_JOINT_STATE = "/arm/joint_state"
TOPIC_SENSOR_SAMPLE = "/nose/sample"
TOPIC_OBSERVATION = "/frontend/observation"
TOPIC_STEP = "/estimator/step"
TOPIC_BANK = "/estimator/bank"
TOPIC_COMMAND = "/control/command"
TOPIC_TRUTH = "/sim/truth"
TOPIC_SUMMARY = "/trial/summary"

# topic -> (schema name, encoder, decoder)
_TYPED: dict[str, tuple[str, Callable[[Any], dict[str, Any]], Callable[[dict[str, Any]], Any]]] = {
    TOPIC_JOINT_STATE: ("oio_slam.JointState", rec.encode_joint_state, rec.decode_joint_state),
    TOPIC_SENSOR_SAMPLE: (
        "oio_slam.SensorSample",
        rec.encode_sensor_sample,
        rec.decode_sensor_sample,
    ),
    TOPIC_OBSERVATION: ("oio_slam.Observation", rec.encode_observation, rec.decode_observation),
    TOPIC_STEP: ("oio_slam.Step", rec.encode_step, rec.decode_step),
    TOPIC_BANK: ("oio_slam.LandmarkBank", rec.encode_bank, rec.decode_bank),
    TOPIC_COMMAND: ("oio_slam.Command", rec.encode_command, rec.decode_command),
    TOPIC_TRUTH: ("oio_slam.GroundTruth", rec.encode_truth, rec.decode_truth),
    TOPIC_SUMMARY: ("oio_slam.Summary", lambda d: d, lambda d: dict(d["summary"])),
}

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_SOURCE_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
_MEDIA_TYPES = {
    ".toml": "application/toml",
    ".json": "application/json",
    ".urdf": "application/xml",
    ".xml": "application/xml",
    ".txt": "text/plain",
}


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


# ====================================================================== writer


class TrialLogWriter:
    """Write one trial to an MCAP file, incrementally and crash-safe.

    Use as a context manager; every write_* takes the record's own trial time t_s [s].
    On leaving the context (normally or by an exception) the file is finished and indexed.

    Args:
        path: the .mcap file to create (its folder must exist; an existing file is replaced).
        metadata: free-form trial metadata (operator, notes, algo, seed...); values must be
            JSON-serialisable (numpy scalars/arrays are converted).
        chunk_size: uncompressed chunk size [bytes] before a chunk is closed (4 KiB..1 MiB).
        compression: "zstd", "lz4" or "none".
        flush_interval_s: wall time between forced flushes of the open chunk [s] (> 0).
        fsync: also fsync the file at each flush (survives power loss, costs a disk sync).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: dict[str, Any],
        chunk_size: int = 32 * 1024,
        compression: str = "zstd",
        flush_interval_s: float = 0.5,
        fsync: bool = False,
    ) -> None:
        if not (4 * 1024 <= int(chunk_size) <= 1024 * 1024):
            raise LogError(f"chunk_size {chunk_size} B out of range: use 4 KiB..1 MiB")
        if compression not in _COMPRESSION:
            raise LogError(f"compression {compression!r} unknown: use one of {sorted(_COMPRESSION)}")
        if not (flush_interval_s > 0 and math.isfinite(flush_interval_s)):
            raise LogError(f"flush_interval_s must be > 0 (got {flush_interval_s})")
        if not isinstance(metadata, dict):
            raise LogError("metadata must be a dict")
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise LogError(f"cannot write trial log {self.path}: folder {self.path.parent} does not exist")
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as e:
            raise LogError(f"cannot write trial log {self.path}: {e}") from e
        self._flush_interval_s = float(flush_interval_s)
        self._fsync = bool(fsync)
        self._writer = Writer(self._file, chunk_size=int(chunk_size), compression=_COMPRESSION[compression])
        self._writer.start(profile="", library=f"oio_slam {oio_slam.__version__}")
        self.t0_wall_ns = time.time_ns()
        self._t0_mono_ns = time.monotonic_ns()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: Counter[int] = Counter()
        self._closed = False
        self._lock = threading.RLock()  # device reader threads may call write_raw concurrently
        self.n_messages = 0
        self._writer.add_metadata(
            "trial",
            {
                "schema_version": str(SCHEMA_VERSION),
                "oio_slam_version": oio_slam.__version__,
                "t0_wall_ns": str(self.t0_wall_ns),
                "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.t0_wall_ns / 1e9)),
            },
        )
        try:
            user = {str(k): json.dumps(rec.sanitize(v), allow_nan=False) for k, v in metadata.items()}
        except (TypeError, ValueError) as e:
            self._abort()
            raise LogError(f"trial metadata is not JSON-serialisable: {e}") from e
        self._writer.add_metadata("user", user)
        self.flush()
        self._last_flush = time.monotonic()

    # ------------------------------------------------------------ context / lifecycle

    def __enter__(self) -> TrialLogWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is not None:
            logger.warning("trial log %s closed after an error: %s", self.path, exc)
        self.close()

    def close(self) -> None:
        """Finish the file (summary, indexes, footer) and close it. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._finish()

    def _finish(self) -> None:
        try:
            self._writer.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def _abort(self) -> None:
        self._closed = True
        self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def trial_time_s(self) -> float:
        """Host monotonic time since the writer opened [s] (used when no t_s is given)."""
        return (time.monotonic_ns() - self._t0_mono_ns) / 1e9

    def log_time_ns(self, t_s: float) -> int:
        """MCAP log_time for trial time t_s: t0_wall_ns + round(t_s * 1e9)."""
        return max(0, self.t0_wall_ns + int(round(float(t_s) * 1e9)))

    def flush(self) -> None:
        """Close the open chunk and push everything to the OS (and to disk if fsync)."""
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        self._check_open()
        flush = getattr(self._writer, "flush", None)
        if flush is not None:
            flush()
        else:  # mcap < 1.6 has no Writer.flush
            self._writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
            self._writer._Writer__flush()  # type: ignore[attr-defined]
            self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()

    def _check_open(self) -> None:
        if self._closed:
            raise LogError(f"trial log {self.path} is already closed")

    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self._flush_interval_s:
            self._flush_locked()

    # ------------------------------------------------------------ channels

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        if topic.startswith(RAW_PREFIX):
            schema_id, schema_name, encoding = 0, "", RAW_ENCODING
        else:
            schema_name = _TYPED[topic][0]
            schema_id = self._schemas.get(schema_name, 0)
            if not schema_id:
                schema_id = self._writer.register_schema(
                    name=schema_name, encoding="jsonschema", data=_dumps(SCHEMAS[schema_name])
                )
                self._schemas[schema_name] = schema_id
            encoding = "json"
        meta = {"oio_schema_version": str(SCHEMA_VERSION)}
        cid = self._writer.register_channel(
            topic=topic, message_encoding=encoding, schema_id=schema_id, metadata=meta
        )
        self._channels[topic] = cid
        self._writer.add_metadata(
            f"channel.{cid}", {"topic": topic, "schema": schema_name, "encoding": encoding}
        )
        return cid

    def _write(self, topic: str, t_s: float, data: bytes, publish_time_ns: int | None = None) -> None:
        if not math.isfinite(float(t_s)):
            raise LogError(f"record for {topic} has non-finite time {t_s}")
        log_time = self.log_time_ns(t_s)
        with self._lock:
            self._check_open()
            cid = self._channel(topic)
            self._writer.add_message(
                channel_id=cid,
                log_time=log_time,
                data=data,
                publish_time=log_time if publish_time_ns is None else int(publish_time_ns),
                sequence=self._seq[cid],
            )
            self._seq[cid] += 1
            self.n_messages += 1
            self._maybe_flush()

    def _write_typed(self, topic: str, record: Any) -> None:
        payload = _TYPED[topic][1](record)
        try:
            data = _dumps(payload)
        except ValueError as e:
            raise LogError(f"record for {topic} is not loggable: {e}") from e
        self._write(topic, payload["t_s"], data)

    # ------------------------------------------------------------ typed records

    def write_joint_state(self, js: JointState) -> None:
        """Decoded encoder reading (q_rad (5,) [rad], ticks)."""
        self._write_typed(TOPIC_JOINT_STATE, js)

    def write_sensor_sample(self, sample: SensorSample) -> None:
        """Decoded odour-sensor reading."""
        self._write_typed(TOPIC_SENSOR_SAMPLE, sample)

    def write_observation(self, obs: Observation) -> None:
        """Frontend observation."""
        self._write_typed(TOPIC_OBSERVATION, obs)

    def write_step(self, step: Step) -> None:
        """What the estimator received at step k (pose, odometry + covariance, observations)."""
        self._write_typed(TOPIC_STEP, step)

    def write_bank(self, bank: LandmarkBank) -> None:
        """The estimator's landmark bank (estimates, marginal covariances, ranks)."""
        self._write_typed(TOPIC_BANK, bank)

    def write_command(
        self,
        t_s: float,
        *,
        world_t_target: np.ndarray | None = None,
        joint_target_rad: np.ndarray | None = None,
        note: str = "",
        frame: str | int = "ee",
        done: bool = False,
    ) -> None:
        """Controller command: target (3,) [m] of tool point `frame` ("ee" = fingertip,
        "nose", or a sensor index) and/or the joint target (5,) [rad] IK gave for it."""
        ft = None if world_t_target is None else np.asarray(world_t_target, dtype=np.float64)
        if ft is not None and ft.shape != (3,):
            raise LogError(f"world_t_target must have shape (3,), got {ft.shape}")
        jt = None if joint_target_rad is None else np.asarray(joint_target_rad, dtype=np.float64)
        if jt is not None and jt.ndim != 1:
            raise LogError(f"joint_target_rad must be 1-D, got shape {jt.shape}")
        if not isinstance(frame, str | int) or isinstance(frame, bool):
            raise LogError(f"frame must be 'ee', 'nose' or a sensor index, got {frame!r}")
        self._write_typed(TOPIC_COMMAND, CommandRecord(float(t_s), ft, jt, str(note), frame, bool(done)))

    def write_truth(
        self, sources_m: np.ndarray, plume: dict[str, Any] | None = None, *, t_s: float = 0.0
    ) -> None:
        """Ground truth of a simulated trial: sources_m (K, 3) [m] and plume parameters.

        Flushed at once so it survives a crash.
        """
        src = np.asarray(sources_m, dtype=np.float64)
        if src.ndim != 2 or src.shape[1] != 3 or not np.isfinite(src).all():
            raise LogError(f"sources_m must be a finite (K, 3) array, got shape {src.shape}")
        self._write_typed(TOPIC_TRUTH, GroundTruth(float(t_s), src, dict(plume or {})))
        self.flush()

    def write_summary(self, summary: dict[str, Any], *, t_s: float | None = None) -> None:
        """The trial summary dict (ARCHITECTURE.md section 3 keys); flushed at once."""
        t = self.trial_time_s() if t_s is None else float(t_s)
        self._write_typed(TOPIC_SUMMARY, {"t_s": t, "summary": rec.sanitize(summary)})
        self.flush()

    def write_raw(
        self,
        source: str,
        data: bytes,
        *,
        t_s: float | None = None,
        host_time_ns: int | None = None,
    ) -> None:
        """Raw device bytes exactly as received on /raw/<source> (schemaless).

        t_s: trial time of reception [s] (default: now on the writer's monotonic clock);
        host_time_ns: host wall clock at reception (default: now), stored as publish_time.
        """
        if not _SOURCE_RE.match(source):
            raise LogError(f"raw source name {source!r} must match [A-Za-z0-9_-]+")
        if not isinstance(data, bytes | bytearray | memoryview):
            raise LogError(f"raw data must be bytes, got {type(data).__name__}")
        t = self.trial_time_s() if t_s is None else float(t_s)
        host = time.time_ns() if host_time_ns is None else int(host_time_ns)
        self._write(RAW_PREFIX + source, t, bytes(data), publish_time_ns=host)

    # ------------------------------------------------------------ attachments

    def attach(self, name: str, data: bytes, media_type: str | None = None) -> None:
        """Attach a file (config, URDF, calibration...) by name."""
        self._check_open()
        if not name:
            raise LogError("attachment name must not be empty")
        mt = media_type or _MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")
        now = time.time_ns()
        with self._lock:
            self._check_open()
            self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=mt, data=bytes(data))
            self._file.flush()

    def write_config(self, config: dict[str, Any], *, name: str = "config.toml") -> None:
        """Attach the trial config as TOML (or JSON when the name ends .json or TOML cannot
        hold it, e.g. None values)."""
        clean = rec.sanitize(config)
        if name.endswith(".toml"):
            try:
                self.attach(name, tomli_w.dumps(clean).encode("utf-8"), "application/toml")
                return
            except (TypeError, ValueError):
                name = name[: -len(".toml")] + ".json"
                logger.info("config has values TOML cannot hold; attaching it as %s", name)
        self.attach(name, json.dumps(clean, indent=2, allow_nan=False).encode("utf-8"), "application/json")

    def write_robot(
        self,
        urdf_name: str,
        urdf_path: str | os.PathLike[str] | None = None,
        calibration: dict[str, Any] | None = None,
        *,
        embed_urdf: bool = True,
    ) -> None:
        """Record which robot model was used: metadata "robot", the URDF file attached (when
        embed_urdf and the file exists) and the calibration as calibration.json."""
        self._check_open()
        meta = {"urdf_name": str(urdf_name), "urdf_path": "" if urdf_path is None else str(urdf_path)}
        with self._lock:
            self._check_open()
            self._writer.add_metadata("robot", meta)
        if embed_urdf and urdf_path is not None and Path(urdf_path).is_file():
            self.attach(Path(urdf_path).name, Path(urdf_path).read_bytes(), "application/xml")
        if calibration is not None:
            self.attach(
                "calibration.json",
                json.dumps(rec.sanitize(calibration), indent=2, allow_nan=False).encode("utf-8"),
                "application/json",
            )


# ====================================================================== scanning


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


# ====================================================================== reader


@dataclass(frozen=True, slots=True)
class LogEntry:
    """One decoded message: its topic, MCAP log_time [ns] and record (a dataclass or dict)."""

    topic: str
    log_time_ns: int
    value: Any


@dataclass(frozen=True, slots=True)
class ReadStatus:
    """How a log was read.

    indexed: the file was intact and read through its index; truncated: no footer (the
    writer did not finish); n_corrupt_records: records skipped because they did not parse or
    failed their CRC; n_bad_messages: messages dropped because their payload did not decode;
    bytes_unread: bytes of an incomplete record at the end.
    """

    indexed: bool
    truncated: bool
    n_messages: int
    n_corrupt_records: int
    n_bad_messages: int
    bytes_unread: int
    problems: tuple[str, ...]

    @property
    def damaged(self) -> bool:
        return self.truncated or self.n_corrupt_records > 0 or self.n_bad_messages > 0


class TrialLogReader:
    """Read a trial log written by TrialLogWriter, intact or damaged.

    Records come back as the dataclasses they were written from (numpy float64 arrays
    restored), in log (write) order. A truncated or partly corrupt file is read as far as it
    can be; `status` says what was lost. Raises LogError for a missing file, a file that is
    not MCAP, a file without oio_slam trial metadata, or a newer schema version.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        buf = _read_bytes(self.path)
        scan = _scan(buf)
        self._scan = scan
        self._topics = _topic_of(scan)
        md = {m.name: dict(m.metadata) for m in scan.metadata}
        if "trial" not in md:
            raise LogError(
                f"{self.path} has no 'trial' metadata record: not an oio_slam trial log "
                "(or damaged at its very start)"
            )
        self.trial_info: dict[str, str] = md["trial"]
        try:
            version = int(self.trial_info.get("schema_version", "0"))
        except ValueError as e:
            raise LogError(f"{self.path}: unreadable schema_version {self.trial_info.get('schema_version')!r}") from e
        if version > SCHEMA_VERSION:
            raise LogError(
                f"{self.path} uses log schema version {version}, newer than this oio_slam "
                f"understands ({SCHEMA_VERSION}): upgrade oio_slam to read it"
            )
        self.schema_version = version
        self.t0_wall_ns = int(self.trial_info.get("t0_wall_ns", "0"))
        self.metadata: dict[str, Any] = {}
        for k, v in md.get("user", {}).items():
            try:
                self.metadata[k] = json.loads(v)
            except ValueError:
                self.metadata[k] = v
        self.robot: dict[str, str] | None = md.get("robot")
        self.attachments: dict[str, bytes] = {a.name: bytes(a.data) for a in scan.attachments}
        self._n_bad = 0
        self._problems = list(scan.problems)
        self._cache: list[LogEntry] | None = None
        if not scan.indexed:
            logger.warning(
                "trial log %s is %s; read %d messages (%d corrupt records skipped)",
                self.path,
                "truncated" if not scan.footer else "damaged",
                len(scan.messages),
                scan.n_corrupt_records,
            )

    def __enter__(self) -> TrialLogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    # ------------------------------------------------------------ status

    @property
    def status(self) -> ReadStatus:
        self._entries()
        s = self._scan
        return ReadStatus(
            indexed=s.indexed,
            truncated=not s.footer,
            n_messages=len(self._cache or []),
            n_corrupt_records=s.n_corrupt_records,
            n_bad_messages=self._n_bad,
            bytes_unread=s.bytes_unread,
            problems=tuple(self._problems),
        )

    @property
    def topics(self) -> dict[str, int]:
        """topic -> number of decoded messages."""
        return dict(Counter(e.topic for e in self._entries()))

    # ------------------------------------------------------------ records

    def _entries(self) -> list[LogEntry]:
        if self._cache is not None:
            return self._cache
        out: list[LogEntry] = []
        for m in self._scan.messages:
            topic = self._topics.get(m.channel_id)
            if topic is None:
                self._n_bad += 1
                self._problems.append(f"message on unknown channel {m.channel_id} dropped")
                continue
            try:
                value = self._decode(topic, m)
            except Exception as e:  # noqa: BLE001 - a bad payload is counted and dropped
                self._n_bad += 1
                self._problems.append(f"undecodable message on {topic}: {type(e).__name__}: {e}")
                continue
            if value is not None:
                out.append(LogEntry(topic, int(m.log_time), value))
        if self._n_bad:
            logger.warning("trial log %s: dropped %d undecodable messages", self.path, self._n_bad)
        self._cache = out
        return out

    def _decode(self, topic: str, m: Message) -> Any:
        if topic.startswith(RAW_PREFIX):
            t_s = (int(m.log_time) - self.t0_wall_ns) / 1e9
            return RawBytes(t_s=t_s, source=topic[len(RAW_PREFIX) :], data=bytes(m.data), host_time_ns=int(m.publish_time))
        spec = _TYPED.get(topic)
        if spec is None:
            return None  # a topic of a later writer: ignored
        return spec[2](json.loads(m.data))

    def records(self, topics: Iterable[str] | None = None) -> Iterator[LogEntry]:
        """Decoded messages in log order, optionally only those of `topics`."""
        wanted = None if topics is None else set(topics)
        for e in self._entries():
            if wanted is None or e.topic in wanted:
                yield e

    def _values(self, topic: str) -> list[Any]:
        return [e.value for e in self._entries() if e.topic == topic]

    def joint_states(self) -> list[JointState]:
        return self._values(TOPIC_JOINT_STATE)

    def sensor_samples(self) -> list[SensorSample]:
        return self._values(TOPIC_SENSOR_SAMPLE)

    def observations(self) -> list[Observation]:
        return self._values(TOPIC_OBSERVATION)

    def steps(self) -> list[Step]:
        return self._values(TOPIC_STEP)

    def banks(self) -> list[LandmarkBank]:
        return self._values(TOPIC_BANK)

    def commands(self) -> list[CommandRecord]:
        return self._values(TOPIC_COMMAND)

    def raw(self, source: str | None = None) -> list[RawBytes]:
        """Raw device bytes, all sources or one."""
        return [
            e.value
            for e in self._entries()
            if e.topic.startswith(RAW_PREFIX) and (source is None or e.value.source == source)
        ]

    @property
    def has_truth(self) -> bool:
        return bool(self._values(TOPIC_TRUTH))

    @property
    def truth(self) -> GroundTruth:
        """Ground truth of a simulated trial (the last one written)."""
        t = self._values(TOPIC_TRUTH)
        if not t:
            raise LogError(
                f"{self.path} has no ground truth (/sim/truth): it is a hardware trial or was "
                "written without write_truth(); scores against the true source are unavailable"
            )
        return t[-1]

    @property
    def summary(self) -> dict[str, Any] | None:
        """The trial summary dict, or None if the trial ended before writing it."""
        s = self._values(TOPIC_SUMMARY)
        return s[-1] if s else None

    @property
    def config(self) -> dict[str, Any] | None:
        """The attached trial config (config.toml or config.json) parsed, or None."""
        if "config.toml" in self.attachments:
            try:
                return tomllib.loads(self.attachments["config.toml"].decode("utf-8"))
            except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
                raise LogError(f"{self.path}: attached config.toml does not parse: {e}") from e
        if "config.json" in self.attachments:
            try:
                return json.loads(self.attachments["config.json"])
            except ValueError as e:
                raise LogError(f"{self.path}: attached config.json does not parse: {e}") from e
        return None


# ====================================================================== recover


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

    def describe(self) -> str:
        state = "intact" if self.was_intact else ("truncated" if self.truncated else "damaged")
        lines = [
            f"{self.src} ({state}) -> {self.dst}: {self.n_messages} messages, "
            f"{self.n_attachments} attachments, {self.n_metadata} metadata records kept; "
            f"{self.n_corrupt_records} corrupt records skipped, {self.bytes_unread} B of a cut record lost",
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
    topic_of = _topic_of(scan)
    topics: Counter[str] = Counter()
    with open(dst_p, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"oio_slam {oio_slam.__version__} (recovered)")
        n_md = 0
        for md in scan.metadata:
            if md.name.startswith("channel."):
                continue
            w.add_metadata(md.name, dict(md.metadata))
            n_md += 1
        new_schema: dict[str, int] = {}
        new_channel: dict[int, int] = {}

        def channel_for(cid: int) -> int | None:
            if cid in new_channel:
                return new_channel[cid]
            ch = scan.channels.get(cid)
            if ch is not None:
                topic, enc, meta, sid = ch.topic, ch.message_encoding, dict(ch.metadata), ch.schema_id
                schema = scan.schemas.get(sid) if sid else None
            elif cid in topic_of:  # channel record lost with a corrupt chunk: rebuild it
                topic = topic_of[cid]
                spec = _TYPED.get(topic)
                enc = RAW_ENCODING if topic.startswith(RAW_PREFIX) else "json"
                meta = {"oio_schema_version": str(SCHEMA_VERSION)}
                schema = None if spec is None else Schema(id=-1, name=spec[0], encoding="jsonschema", data=_dumps(SCHEMAS[spec[0]]))
            else:
                return None
            new_sid = 0
            if schema is not None:
                if schema.name not in new_schema:
                    new_schema[schema.name] = w.register_schema(schema.name, schema.encoding, bytes(schema.data))
                new_sid = new_schema[schema.name]
            new_cid = w.register_channel(topic=topic, message_encoding=enc, schema_id=new_sid, metadata=meta)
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
            w.add_message(cid, log_time=m.log_time, data=bytes(m.data), publish_time=m.publish_time, sequence=m.sequence)
            topics[topic_of.get(m.channel_id, "?")] += 1
            n_msg += 1
        for a in scan.attachments:
            w.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name, media_type=a.media_type, data=bytes(a.data))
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
    )
    logger.info("%s", report.describe())
    return report
