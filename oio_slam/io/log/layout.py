"""What every part of a trial log agrees on: magic, topics, encodings, the typed-record codecs.

docs/log-format.md describes the layout for people.
"""

from __future__ import annotations

import json
from typing import Any, Callable

from oio_slam.io import records as rec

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



def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")
