"""JSON Schemas (draft 2020-12) of the records in an oio_slam trial log.

Every typed MCAP channel of a trial log carries one of these schemas (schema encoding
``jsonschema``, message encoding ``json``), so Foxglove and other MCAP tools can show the
fields. docs/log-format.md documents the same layout for people.

SCHEMA_VERSION is bumped whenever a field changes meaning or a required field is added;
readers refuse logs whose version is newer than theirs.

JSON has no NaN: a float that is NaN is written as ``null`` and read back as NaN.
"""

from __future__ import annotations

import math
from typing import Any

#: Version of the log layout written by this oio_slam (metadata "trial" key "schema_version").
SCHEMA_VERSION = 1

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}


def _vec(n: int | None = None, item: dict[str, Any] | None = None) -> dict[str, Any]:
    s: dict[str, Any] = {"type": "array", "items": item or _NUM}
    if n is not None:
        s["minItems"] = n
        s["maxItems"] = n
    return s


def _mat(rows: int | None, cols: int | None, item: dict[str, Any] | None = None) -> dict[str, Any]:
    return _vec(rows, _vec(cols, item))


def _obj(
    props: dict[str, Any], required: list[str] | None = None, title: str = ""
) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(props) if required is None else required,
    }


_OBSERVATION = _obj(
    {
        "t_s": _NUM,
        "sensor_id": {"type": "integer"},
        "rssi": _NUM_OR_NULL,
        "range_m": _NUM_OR_NULL,
        "range_sigma_m": _NUM_OR_NULL,
        "bout": {"type": "boolean"},
        "value": _NUM_OR_NULL,
        "warm": {"type": "boolean"},
    },
    title="oio_slam.Observation",
)

_LANDMARK = _obj(
    {
        "j": {"type": "integer"},
        "position_m": _vec(3),
        "covariance_m2": _mat(3, 3),
        "source_strength": _NUM_OR_NULL,
        "n_observations": {"type": "integer"},
        "rank": {"type": "integer"},
    },
    title="oio_slam.Landmark",
)

_ODOMETRY = _obj(
    {
        "t0_s": _NUM,
        "t1_s": _NUM,
        "ee0_T_ee1": _mat(4, 4),
        "covariance": _mat(6, 6),
    },
    title="oio_slam.Odometry",
)

#: schema name -> JSON Schema. Names are the MCAP schema names.
SCHEMAS: dict[str, dict[str, Any]] = {
    "oio_slam.JointState": _obj(
        {
            "t_s": _NUM,
            "q_rad": _vec(None, _NUM_OR_NULL),
            "ticks": {"type": ["array", "null"], "items": {"type": "integer"}},
        },
        title="oio_slam.JointState",
    ),
    "oio_slam.SensorSample": _obj(
        {
            "t_s": _NUM,
            "sensor_id": {"type": "integer"},
            "kind": {"type": "string", "enum": ["mox", "ec"]},
            "value": _NUM_OR_NULL,
            "temperature_c": _NUM_OR_NULL,
            "humidity_pct": _NUM_OR_NULL,
            "t_step_s": _NUM_OR_NULL,
            "step_id": {"type": "integer"},
        },
        title="oio_slam.SensorSample",
    ),
    "oio_slam.Observation": _OBSERVATION,
    "oio_slam.LandmarkBank": _obj(
        {"t_s": _NUM, "landmarks": {"type": "array", "items": _LANDMARK}},
        title="oio_slam.LandmarkBank",
    ),
    "oio_slam.Step": _obj(
        {
            "k": {"type": "integer"},
            "t_s": _NUM,
            "world_T_ee": _mat(4, 4),
            "odometry": {"oneOf": [{"type": "null"}, _ODOMETRY]},
            "observations": {"type": "array", "items": _OBSERVATION},
        },
        title="oio_slam.Step",
    ),
    "oio_slam.Command": _obj(
        {
            "t_s": _NUM,
            "world_t_target": {"oneOf": [{"type": "null"}, _vec(3)]},
            "joint_target_rad": {"oneOf": [{"type": "null"}, _vec(None)]},
            "note": {"type": "string"},
            "frame": {"type": ["string", "integer"]},
            "done": {"type": "boolean"},
            "phase": {"type": "string"},
            "expected_gain": {"oneOf": [{"type": "null"}, _NUM]},
            "propose": {
                "oneOf": [
                    {"type": "null"},
                    _obj(
                        {
                            "position_m": _vec(3),
                            "covariance_m2": _mat(3, 3),
                            "strength_db": _NUM,
                            "strength_sigma_db": _NUM,
                        }
                    ),
                ]
            },
        },
        required=["t_s", "world_t_target", "joint_target_rad", "note", "frame", "done"],
        title="oio_slam.Command",
    ),
    "oio_slam.GroundTruth": _obj(
        {
            "t_s": _NUM,
            "sources_m": _mat(None, 3),
            "plume": {"type": "object"},
        },
        title="oio_slam.GroundTruth",
    ),
    "oio_slam.TruePose": _obj({"t_s": _NUM, "world_T_ee": _mat(4, 4)}, title="oio_slam.TruePose"),
    "oio_slam.Summary": _obj(
        {"t_s": _NUM, "summary": {"type": "object"}}, title="oio_slam.Summary"
    ),
}


_DIALECT = "https://json-schema.org/draft/2020-12/schema"
SCHEMAS = {name: {"$schema": _DIALECT, **schema} for name, schema in SCHEMAS.items()}


def check(instance: Any, schema: dict[str, Any], where: str = "$") -> list[str]:
    """Check `instance` against the subset of JSON Schema used in SCHEMAS.

    Supports type (incl. lists of types), properties, required, items, minItems, maxItems,
    enum and oneOf. Returns a list of problems (empty when it conforms). It exists so the tests
    can prove every record we write matches its published schema without a jsonschema
    dependency; it is not a general validator.
    """
    problems: list[str] = []
    if "oneOf" in schema:
        matches = [s for s in schema["oneOf"] if not check(instance, s, where)]
        if len(matches) != 1:
            problems.append(f"{where}: matches {len(matches)} of oneOf, expected exactly 1")
        return problems
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else list(types)
        if not any(_is_type(instance, t) for t in types):
            return [f"{where}: {type(instance).__name__} is not {types}"]
    if "enum" in schema and instance not in schema["enum"]:
        problems.append(f"{where}: {instance!r} not in {schema['enum']}")
    if isinstance(instance, dict):
        for key in schema.get("required", []):
            if key not in instance:
                problems.append(f"{where}: missing required {key!r}")
        for key, sub in schema.get("properties", {}).items():
            if key in instance:
                problems.extend(check(instance[key], sub, f"{where}.{key}"))
    if isinstance(instance, list):
        if "minItems" in schema and len(instance) < schema["minItems"]:
            problems.append(f"{where}: {len(instance)} items < {schema['minItems']}")
        if "maxItems" in schema and len(instance) > schema["maxItems"]:
            problems.append(f"{where}: {len(instance)} items > {schema['maxItems']}")
        if "items" in schema:
            for idx, item in enumerate(instance):
                problems.extend(check(item, schema["items"], f"{where}[{idx}]"))
    return problems


def _is_type(x: Any, t: str) -> bool:
    if t == "null":
        return x is None
    if t == "boolean":
        return isinstance(x, bool)
    if t == "integer":
        return isinstance(x, int) and not isinstance(x, bool)
    if t == "number":
        return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
    if t == "string":
        return isinstance(x, str)
    if t == "array":
        return isinstance(x, list)
    if t == "object":
        return isinstance(x, dict)
    return False
