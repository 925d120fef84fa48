"""TrialLogWriter: one trial to one MCAP file, incrementally and crash-safe.

Crash safety: chunks of `chunk_size` bytes (32 KiB by default) and a flush of the open chunk
whenever `flush_interval_s` of wall time has passed since the last one, so a kill -9 loses at
most about flush_interval_s of records (plus whatever the OS loses on power failure unless
fsync=True).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import tomli_w
from mcap.writer import CompressionType, Writer

import oio_slam
from oio_slam.errors import LogError
from oio_slam.io import records as rec
from oio_slam.io.log.layout import (
    _TYPED,
    RAW_ENCODING,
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
    _dumps,
    encode_user_metadata,
)
from oio_slam.io.log.urdf import urdf_identifier
from oio_slam.io.records import CommandRecord, GroundTruth, TruePose
from oio_slam.io.schemas import SCHEMA_VERSION, SCHEMAS
from oio_slam.types import (
    JointState,
    LandmarkBank,
    LandmarkProposal,
    Observation,
    SensorSample,
    Step,
)

logger = logging.getLogger(__name__)

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_SOURCE_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
_MEDIA_TYPES = {
    ".toml": "application/toml",
    ".json": "application/json",
    ".urdf": "application/xml",
    ".xml": "application/xml",
    ".txt": "text/plain",
}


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
            raise LogError(
                f"compression {compression!r} unknown: use one of {sorted(_COMPRESSION)}"
            )
        if not (flush_interval_s > 0 and math.isfinite(flush_interval_s)):
            raise LogError(f"flush_interval_s must be > 0 (got {flush_interval_s})")
        if not isinstance(metadata, dict):
            raise LogError("metadata must be a dict")
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise LogError(
                f"cannot write trial log {self.path}: folder {self.path.parent} does not exist"
            )
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as e:
            raise LogError(f"cannot write trial log {self.path}: {e}") from e
        self._flush_interval_s = float(flush_interval_s)
        self._fsync = bool(fsync)
        self._writer = Writer(
            self._file, chunk_size=int(chunk_size), compression=_COMPRESSION[compression]
        )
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
                "created_utc": time.strftime(
                    "%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.t0_wall_ns / 1e9)
                ),
            },
        )
        try:
            user, types = encode_user_metadata(rec.sanitize(metadata))
        except (TypeError, ValueError) as e:
            self._abort()
            raise LogError(f"trial metadata is not JSON-serialisable: {e}") from e
        self._writer.add_metadata("user", user)
        self._writer.add_metadata(USER_TYPES, types)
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

    def _write(
        self, topic: str, t_s: float, data: bytes, publish_time_ns: int | None = None
    ) -> None:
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
        propose: LandmarkProposal | None = None,
        phase: str = "",
        expected_gain: float | None = None,
    ) -> None:
        """Controller command: target (3,) [m] of tool point `frame` ("ee" = fingertip,
        "nose", or a sensor index) and/or the joint target (5,) [rad] IK gave for it; the
        landmark proposal it carried (None: none); the policy's phase and expected gain
        (see :class:`oio_slam.io.records.CommandRecord`)."""
        ft = None if world_t_target is None else np.asarray(world_t_target, dtype=np.float64)
        if ft is not None and ft.shape != (3,):
            raise LogError(f"world_t_target must have shape (3,), got {ft.shape}")
        jt = None if joint_target_rad is None else np.asarray(joint_target_rad, dtype=np.float64)
        if jt is not None and jt.ndim != 1:
            raise LogError(f"joint_target_rad must be 1-D, got shape {jt.shape}")
        if not isinstance(frame, str | int) or isinstance(frame, bool):
            raise LogError(f"frame must be 'ee', 'nose' or a sensor index, got {frame!r}")
        self._write_typed(
            TOPIC_COMMAND,
            CommandRecord(
                float(t_s),
                ft,
                jt,
                str(note),
                frame,
                bool(done),
                propose,
                phase=str(phase),
                expected_gain=None if expected_gain is None else float(expected_gain),
            ),
        )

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

    def write_true_pose(self, t_s: float, world_T_ee: gtsam.Pose3) -> None:
        """Ground truth of a simulated trial's motion: the fingertip's true pose at t_s [s]
        (from the true joint angles, without encoder drift) on /sim/true_pose."""
        if not isinstance(world_T_ee, gtsam.Pose3):
            raise LogError(f"world_T_ee must be a gtsam.Pose3, got {type(world_T_ee).__name__}")
        self._write_typed(TOPIC_TRUE_POSE, TruePose(float(t_s), world_T_ee))

    def write_summary(self, summary: dict[str, Any], *, t_s: float | None = None) -> None:
        """The trial summary dict (the keys of docs/contracts.md); flushed at once."""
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
            self._writer.add_attachment(
                create_time=now, log_time=now, name=name, media_type=mt, data=bytes(data)
            )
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
        self.attach(
            name, json.dumps(clean, indent=2, allow_nan=False).encode("utf-8"), "application/json"
        )

    def write_robot(
        self,
        urdf_name: str,
        urdf_path: str | os.PathLike[str] | None = None,
        calibration: dict[str, Any] | None = None,
        *,
        embed_urdf: bool = True,
    ) -> None:
        """Record which robot model was used: metadata "robot", the URDF file attached (when
        embed_urdf and the file exists) and the calibration as calibration.json.

        The URDF is recorded as a package-relative identifier when it comes from a package
        (``example-robot-data:so_arm_description/urdf/so101.urdf``), else by its path;
        TrialLogReader.urdf_path resolves either on the reading machine."""
        self._check_open()
        ident = "" if urdf_path is None else urdf_identifier(urdf_path)
        meta = {"urdf_name": str(urdf_name), "urdf_path": ident}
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
