"""Trial logs: one MCAP file per trial, crash-safe, readable by other MCAP tools.

Layout (docs/log-format.md is the full reference):

- typed channels, message encoding ``json``, schema encoding ``jsonschema``
  (oio_slam.io.schemas): /arm/joint_state, /nose/sample, /frontend/observation,
  /estimator/bank, /control/command, /sim/truth, /trial/summary, and (when a caller writes
  them) /estimator/step and /sim/true_pose;
- raw device bytes on schemaless channels /raw/<source>, exactly as received;
- metadata records: "trial" (schema_version, versions, t0_wall_ns), "user" (the caller's
  metadata as plain strings) with "user.types" (their JSON types), "robot" (URDF name and a
  package-relative identifier or path), "channel.<id>" (a copy of each channel's topic and
  schema outside the chunks, so a corrupt chunk does not orphan a topic);
- attachments: config (TOML or JSON), URDF, calibration, anything given to attach().

log_time of every message = t0_wall_ns + round(t_s * 1e9): trial time in nanoseconds,
anchored to the wall clock when the writer opened. The exact float t_s is in the payload.

Crash safety: chunks of `chunk_size` bytes (32 KiB by default) and a flush of the open chunk
whenever `flush_interval_s` of wall time has passed since the last one, so a kill -9 loses at
most about flush_interval_s of records (plus whatever the OS loses on power failure unless
fsync=True). Such a file has no footer, and a file damaged in its middle has a broken index;
TrialLogReader then falls back to a record-by-record scan (scan.py) that keeps every complete
chunk, resynchronises after damage and counts what it skipped; recover() rewrites the result
indexed; describe_log() says all of it in text.

Modules: layout (topics, codecs, metadata and version rules), writer, scan, reader, recover,
urdf (naming the robot's URDF portably).
"""

from __future__ import annotations

from oio_slam.io.log.layout import (
    MAGIC,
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
)
from oio_slam.io.log.reader import LogEntry, ReadStatus, TrialLogReader, describe_log
from oio_slam.io.log.recover import RecoverReport, recover
from oio_slam.io.log.writer import TrialLogWriter
from oio_slam.io.schemas import SCHEMA_VERSION

__all__ = [
    "MAGIC",
    "RAW_ENCODING",
    "RAW_PREFIX",
    "SCHEMA_VERSION",
    "TOPIC_BANK",
    "TOPIC_COMMAND",
    "TOPIC_JOINT_STATE",
    "TOPIC_OBSERVATION",
    "TOPIC_SENSOR_SAMPLE",
    "TOPIC_STEP",
    "TOPIC_SUMMARY",
    "TOPIC_TRUE_POSE",
    "TOPIC_TRUTH",
    "LogEntry",
    "ReadStatus",
    "RecoverReport",
    "TrialLogReader",
    "TrialLogWriter",
    "describe_log",
    "recover",
]
