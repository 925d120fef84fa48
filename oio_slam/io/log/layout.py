"""What every part of a trial log agrees on: magic, topics, encodings, the typed-record codecs.

docs/log-format.md describes the layout for people.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from oio_slam.errors import LogError
from oio_slam.io import records as rec
from oio_slam.io.schemas import SCHEMA_VERSION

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
TOPIC_TRUE_POSE = "/sim/true_pose"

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
    TOPIC_TRUE_POSE: ("oio_slam.TruePose", rec.encode_true_pose, rec.decode_true_pose),
    TOPIC_SUMMARY: ("oio_slam.Summary", lambda d: d, lambda d: dict(d["summary"])),
}


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


# ---------------------------------------------------------------- user metadata

#: Name of the metadata record holding the JSON type of each "user" value.
USER_TYPES = "user.types"


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "object"
    raise TypeError(f"{type(value).__name__} is not a JSON type")


def encode_user_metadata(metadata: dict[str, Any]) -> tuple[dict[str, str], dict[str, str]]:
    """Caller metadata -> ("user" record, "user.types" record).

    A string is stored as itself; any other JSON value as its JSON text ("7", "true",
    "null", "[1.0,2.5]"). The types record gives each key's JSON type, so the reader knows
    whether "7" was the number or the string. Values must be JSON-ready (records.sanitize).
    """
    user: dict[str, str] = {}
    types: dict[str, str] = {}
    for k, v in metadata.items():
        kind = _json_type(v)
        user[str(k)] = v if kind == "string" else json.dumps(v, allow_nan=False)
        types[str(k)] = kind
    return user, types


def decode_user_metadata(user: dict[str, str], types: dict[str, str] | None) -> dict[str, Any]:
    """Inverse of encode_user_metadata. Without a types record (logs written before it
    existed) every value is JSON text; a value that is not is kept as the string it is."""
    out: dict[str, Any] = {}
    for k, v in user.items():
        if types is not None and types.get(k, "string") == "string":
            out[k] = v
            continue
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


# ---------------------------------------------------------------- versions


def check_schema_versions(
    path: object, trial_info: dict[str, str], channel_metadata: dict[str, dict[str, str]]
) -> int:
    """The log's schema version; LogError if it, or any channel's ``oio_schema_version``
    (channel_metadata: topic -> channel metadata), is newer than SCHEMA_VERSION or unreadable."""
    version = _version(path, "log", trial_info.get("schema_version", "0"))
    for topic, meta in sorted(channel_metadata.items()):
        if "oio_schema_version" in meta:
            _version(path, f"channel {topic}", meta["oio_schema_version"])
    return version


def _version(path: object, what: str, text: str) -> int:
    try:
        version = int(text)
    except ValueError as e:
        raise LogError(f"{path}: {what} has an unreadable schema version {text!r}") from e
    if version > SCHEMA_VERSION:
        raise LogError(
            f"{path}: {what} uses log schema version {version}, newer than this oio_slam "
            f"understands ({SCHEMA_VERSION}): upgrade oio_slam to read it"
        )
    return version
