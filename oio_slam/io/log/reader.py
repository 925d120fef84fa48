"""TrialLogReader: a trial log back into the project's dataclasses, intact or damaged."""

from __future__ import annotations

import json
import logging
import os
import tomllib
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Message

from oio_slam.errors import LogError
from oio_slam.io.log.layout import (
    _TYPED,
    RAW_PREFIX,
    TOPIC_BANK,
    TOPIC_COMMAND,
    TOPIC_JOINT_STATE,
    TOPIC_OBSERVATION,
    TOPIC_SENSOR_SAMPLE,
    TOPIC_STEP,
    TOPIC_SUMMARY,
    TOPIC_TRUE_POSE,
    TOPIC_TRUTH,
    USER_TYPES,
    check_schema_versions,
    decode_user_metadata,
)
from oio_slam.io.log.scan import _read_bytes, _scan, _topic_of
from oio_slam.io.log.urdf import resolve_urdf
from oio_slam.io.records import CommandRecord, GroundTruth, RawBytes, TruePose
from oio_slam.types import JointState, LandmarkBank, Observation, SensorSample, Step

logger = logging.getLogger(__name__)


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
    writer did not finish); n_corrupt_records: damaged regions skipped (a record that did
    not parse or failed its CRC, up to the next plausible record); bytes_skipped: their total
    size [B]; n_bad_messages: messages dropped because their payload did not decode;
    bytes_unread: bytes of an incomplete record at the end.
    """

    indexed: bool
    truncated: bool
    n_messages: int
    n_corrupt_records: int
    n_bad_messages: int
    bytes_unread: int
    problems: tuple[str, ...]
    bytes_skipped: int = 0

    @property
    def damaged(self) -> bool:
        return (
            self.truncated
            or self.n_corrupt_records > 0
            or self.bytes_skipped > 0
            or self.n_bad_messages > 0
        )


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
        channel_meta = {ch.topic: dict(ch.metadata) for ch in scan.channels.values()}
        self.schema_version = check_schema_versions(self.path, self.trial_info, channel_meta)
        self.t0_wall_ns = int(self.trial_info.get("t0_wall_ns", "0"))
        self.metadata: dict[str, Any] = decode_user_metadata(md.get("user", {}), md.get(USER_TYPES))
        self.robot: dict[str, str] | None = md.get("robot")
        self.attachments: dict[str, bytes] = {a.name: bytes(a.data) for a in scan.attachments}
        self._n_bad = 0
        self._problems = list(scan.problems)
        self._cache: list[LogEntry] | None = None
        if not scan.indexed:
            logger.warning(
                "trial log %s is %s; read %d messages (%d damaged regions, %d B skipped)",
                self.path,
                "truncated" if not scan.footer else "damaged",
                len(scan.messages),
                scan.n_corrupt_records,
                scan.bytes_skipped,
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
            bytes_skipped=s.bytes_skipped,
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
            return RawBytes(
                t_s=t_s,
                source=topic[len(RAW_PREFIX) :],
                data=bytes(m.data),
                host_time_ns=int(m.publish_time),
            )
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

    def true_poses(self) -> list[TruePose]:
        """The fingertip's true poses of a simulated trial ([] for hardware trials and for
        logs recorded without them)."""
        return self._values(TOPIC_TRUE_POSE)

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
    def urdf_path(self) -> Path | None:
        """The robot's URDF on this machine: the recorded identifier resolved (a
        package-relative name, or a path, also one recorded on another machine that points
        into an installed package); None when the log names none or it is not found here
        (an embedded copy, if any, is in `attachments`)."""
        if not self.robot:
            return None
        return resolve_urdf(self.robot.get("urdf_path", ""))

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


def describe_log(log: TrialLogReader | str | os.PathLike[str]) -> str:
    """A trial log described for people, as text: state, time span, topics and their message
    counts, metadata, robot, attachments, ground truth, summary, and what was dropped or
    skipped. `log` is an open reader or a path (LogError if it cannot be read)."""
    r = log if isinstance(log, TrialLogReader) else TrialLogReader(log)
    s = r.status
    if s.indexed:
        state = "intact (indexed)"
    elif s.truncated:
        state = "truncated (no footer: the writer did not finish)"
    else:
        state = "damaged (read by scanning)"
    info = r.trial_info
    lines = [
        f"{r.path}",
        (
            f"  state: {state}; schema version {r.schema_version}, written by oio_slam "
            f"{info.get('oio_slam_version', '?')} on {info.get('created_utc', '?')}"
        ),
    ]
    times = [e.log_time_ns for e in r.records()]
    if times:
        t0, t1 = (min(times) - r.t0_wall_ns) / 1e9, (max(times) - r.t0_wall_ns) / 1e9
        lines.append(f"  time span: {t0:.3f} .. {t1:.3f} s of trial time ({t1 - t0:.3f} s)")
    topics = r.topics
    lines.append(f"  messages: {sum(topics.values())} on {len(topics)} topics")
    width = max((len(t) for t in topics), default=0)
    lines += [f"    {t:<{width}}  {n:>7d}" for t, n in sorted(topics.items())]
    lines.append("  metadata:" if r.metadata else "  metadata: none")
    lines += [f"    {k}: {_text(v)}" for k, v in r.metadata.items()]
    if r.robot:
        lines.append(
            f"  robot: {r.robot.get('urdf_name', '?')} "
            f"({r.robot.get('urdf_path') or 'no URDF named'})"
        )
    if r.attachments:
        lines.append(
            "  attachments: "
            + ", ".join(f"{n} ({len(b)} B)" for n, b in sorted(r.attachments.items()))
        )
    if r.has_truth:
        src = r.truth.sources_m
        lines.append(f"  ground truth: {len(src)} source(s) at {_text(src.round(4).tolist())} m")
    else:
        lines.append("  ground truth: none (hardware trial, or not recorded)")
    summary = r.summary
    if summary is None:
        lines.append("  summary: none (the trial ended before writing it)")
    else:
        lines.append("  summary:")
        lines += [f"    {k}: {_text(v)}" for k, v in summary.items()]
    lines.append(
        f"  dropped: {s.n_corrupt_records} damaged regions ({s.bytes_skipped} B skipped), "
        f"{s.n_bad_messages} undecodable messages, {s.bytes_unread} B of a cut record unread"
    )
    lines += [f"    - {p}" for p in s.problems]
    return "\n".join(lines)


def _text(value: Any) -> str:
    """A metadata or summary value as short text (floats to 6 significant digits)."""
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, str):
        return value
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_text(v)}" for k, v in value.items()) + "}"
    return json.dumps(value) if value is None or isinstance(value, bool) else str(value)
