"""oio_slam.io: trial logs (MCAP), recovery, TUM trajectories, datasets.

from oio_slam.io import TrialLogWriter, TrialLogReader, describe_log, recover
from oio_slam.io.tum import write_tum, read_tum
"""

from __future__ import annotations

from oio_slam.io.log import (
    LogEntry,
    ReadStatus,
    RecoverReport,
    TrialLogReader,
    TrialLogWriter,
    describe_log,
    recover,
)
from oio_slam.io.records import CommandRecord, GroundTruth, RawBytes, TruePose
from oio_slam.io.schemas import SCHEMA_VERSION

__all__ = [
    "SCHEMA_VERSION",
    "CommandRecord",
    "GroundTruth",
    "LogEntry",
    "RawBytes",
    "ReadStatus",
    "RecoverReport",
    "TrialLogReader",
    "TrialLogWriter",
    "TruePose",
    "describe_log",
    "recover",
]
