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
