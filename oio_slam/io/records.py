"""Records of a trial log that are not in oio_slam.types, and their JSON codec.

encode_* turn a record into a JSON-ready dict (numpy arrays -> nested lists, NaN -> None);
decode_* turn such a dict back into the same frozen dataclass with float64 numpy arrays.
Floats survive the round trip bit for bit (Python's json writes the shortest repr).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from oio_slam.errors import LogError
from oio_slam.types import (
    JointState,
    Landmark,
    LandmarkBank,
    LandmarkProposal,
    Observation,
    Odometry,
    SensorSample,
    Step,
)


@dataclass(frozen=True, slots=True)
class RawBytes:
    """Bytes exactly as a device sent them.

    t_s: trial time when the bytes were received [s]; host_time_ns: host wall clock at
    reception [ns since the Unix epoch]; source: the device ("arm", "nose", ...).
    """

    t_s: float
    source: str
    data: bytes
    host_time_ns: int


@dataclass(frozen=True, slots=True)
class CommandRecord:
    """What the controller asked the arm to do (a policy Command plus the IK result).

    world_t_target: (3,) target of the tool point `frame` in the world frame [m] or None;
    frame: "ee" the fingertip, "nose" the sensor midpoint, or a sensor index (as in
    oio_slam.control.policy_base.Command); joint_target_rad: (5,) [rad] or None;
    done: the policy declared the source found. propose: the landmark hypothesis the policy
    offered the estimator with this command (replay offers it again), or None. phase: which
    part of the policy chose the action ("" when it did not say; logs written before the
    field was added read as ""); expected_gain: what the policy expected the action to gain
    (its own criterion, e.g. nats per second), None when it gave none or a non-finite one.
    """

    t_s: float
    world_t_target: np.ndarray | None
    joint_target_rad: np.ndarray | None
    note: str = ""
    frame: str | int = "ee"
    done: bool = False
    propose: LandmarkProposal | None = None
    phase: str = ""
    expected_gain: float | None = None


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """Ground truth of a simulated trial: sources_m (K, 3) world frame [m], plume parameters."""

    t_s: float
    sources_m: np.ndarray
    plume: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class TruePose:
    """Ground truth of a simulated trial's motion: the fingertip's true pose at t_s [s]
    (world_T_ee, world = robot base frame [m]), from the true joint angles (the encoders'
    drift not included)."""

    t_s: float
    world_T_ee: gtsam.Pose3


# ---------------------------------------------------------------- helpers


def _f(x: float) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


def _uf(x: Any) -> float:
    return math.nan if x is None else float(x)


def _arr(a: np.ndarray) -> list[Any]:
    """float array -> nested lists, NaN -> None. Inf is refused (not JSON)."""
    a = np.asarray(a, dtype=np.float64)
    if all(map(math.isfinite, a.ravel().tolist())):  # fast path (cheaper than np.isfinite)
        return a.tolist()
    if np.isinf(a).any():
        raise LogError("cannot log an infinite value; clip or drop it before logging")
    # numpy's stubs do not take None as a value, though an object array holds it
    return np.where(np.isnan(a), None, a.astype(object)).tolist()  # type: ignore[call-overload]


def _uarr(x: Any) -> np.ndarray:
    return np.array(x, dtype=np.float64)  # None -> nan for float dtype


def _pose(T: gtsam.Pose3) -> list[Any]:
    return _arr(T.matrix())


def _upose(x: Any) -> gtsam.Pose3:
    return gtsam.Pose3(_uarr(x))


def sanitize(obj: Any) -> Any:
    """Make a free-form dict JSON-ready: numpy -> lists/scalars, NaN -> None, tuples -> lists."""
    if isinstance(obj, dict):
        return {str(k): sanitize(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [sanitize(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return sanitize(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        v = float(obj)
        return None if not math.isfinite(v) else v
    return obj


# ---------------------------------------------------------------- encoders


def encode_joint_state(r: JointState) -> dict[str, Any]:
    return {
        "t_s": float(r.t_s),
        "q_rad": _arr(r.q_rad),
        "ticks": None if r.ticks is None else np.asarray(r.ticks).ravel().astype(np.int64).tolist(),
    }


def encode_sensor_sample(r: SensorSample) -> dict[str, Any]:
    return {
        "t_s": float(r.t_s),
        "sensor_id": int(r.sensor_id),
        "kind": str(r.kind),
        "value": _f(r.value),
        "temperature_c": _f(r.temperature_c),
        "humidity_pct": _f(r.humidity_pct),
        "t_step_s": _f(r.t_step_s),
        "step_id": int(r.step_id),
    }


def encode_observation(r: Observation) -> dict[str, Any]:
    return {
        "t_s": float(r.t_s),
        "sensor_id": int(r.sensor_id),
        "rssi": _f(r.rssi),
        "range_m": _f(r.range_m),
        "range_sigma_m": _f(r.range_sigma_m),
        "bout": bool(r.bout),
        "value": _f(r.value),
        "warm": bool(r.warm),
    }


def encode_landmark(r: Landmark) -> dict[str, Any]:
    return {
        "j": int(r.j),
        "position_m": _arr(r.position_m),
        "covariance_m2": _arr(r.covariance_m2),
        "source_strength": _f(r.source_strength),
        "n_observations": int(r.n_observations),
        "rank": int(r.rank),
        "strength_sigma_db": _f(r.strength_sigma_db),
    }


def encode_bank(r: LandmarkBank) -> dict[str, Any]:
    return {"t_s": float(r.t_s), "landmarks": [encode_landmark(lm) for lm in r.landmarks]}


def encode_odometry(r: Odometry) -> dict[str, Any]:
    return {
        "t0_s": float(r.t0_s),
        "t1_s": float(r.t1_s),
        "ee0_T_ee1": _pose(r.ee0_T_ee1),
        "covariance": _arr(r.covariance),
    }


def encode_step(r: Step) -> dict[str, Any]:
    return {
        "k": int(r.k),
        "t_s": float(r.t_s),
        "world_T_ee": _pose(r.world_T_ee),
        "odometry": None if r.odometry is None else encode_odometry(r.odometry),
        "observations": [encode_observation(o) for o in r.observations],
    }


def encode_command(r: CommandRecord) -> dict[str, Any]:
    return {
        "t_s": float(r.t_s),
        "world_t_target": None if r.world_t_target is None else _arr(r.world_t_target),
        "joint_target_rad": None if r.joint_target_rad is None else _arr(r.joint_target_rad),
        "note": str(r.note),
        "frame": r.frame if isinstance(r.frame, str) else int(r.frame),
        "done": bool(r.done),
        "propose": None if r.propose is None else encode_proposal(r.propose),
        "phase": str(r.phase),
        "expected_gain": _finite_or_none(r.expected_gain),
    }


def _finite_or_none(x: float | None) -> float | None:
    """x as a float, or None when it is None or not finite (JSON has no inf or NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def encode_proposal(p: LandmarkProposal) -> dict[str, Any]:
    return {
        "position_m": _arr(p.position_m),
        "covariance_m2": _arr(p.covariance_m2),
        "strength_db": float(p.strength_db),
        "strength_sigma_db": float(p.strength_sigma_db),
    }


def decode_proposal(d: dict[str, Any]) -> LandmarkProposal:
    return LandmarkProposal(
        _uarr(d["position_m"]),
        _uarr(d["covariance_m2"]),
        float(d["strength_db"]),
        float(d["strength_sigma_db"]),
    )


def encode_truth(r: GroundTruth) -> dict[str, Any]:
    return {
        "t_s": float(r.t_s),
        "sources_m": _arr(np.asarray(r.sources_m, dtype=np.float64).reshape(-1, 3)),
        "plume": sanitize(r.plume),
    }


def encode_true_pose(r: TruePose) -> dict[str, Any]:
    return {"t_s": float(r.t_s), "world_T_ee": _pose(r.world_T_ee)}


# ---------------------------------------------------------------- decoders


def decode_joint_state(d: dict[str, Any]) -> JointState:
    ticks = d.get("ticks")
    return JointState(
        t_s=float(d["t_s"]),
        q_rad=_uarr(d["q_rad"]),
        ticks=None if ticks is None else np.array(ticks, dtype=np.int64),
    )


def decode_sensor_sample(d: dict[str, Any]) -> SensorSample:
    return SensorSample(
        t_s=float(d["t_s"]),
        sensor_id=int(d["sensor_id"]),
        kind=d["kind"],
        value=_uf(d["value"]),
        temperature_c=_uf(d.get("temperature_c")),
        humidity_pct=_uf(d.get("humidity_pct")),
        t_step_s=_uf(d.get("t_step_s")),
        step_id=int(d.get("step_id", -1)),
    )


def decode_observation(d: dict[str, Any]) -> Observation:
    return Observation(
        t_s=float(d["t_s"]),
        sensor_id=int(d["sensor_id"]),
        rssi=_uf(d["rssi"]),
        range_m=_uf(d["range_m"]),
        range_sigma_m=_uf(d["range_sigma_m"]),
        bout=bool(d["bout"]),
        value=_uf(d["value"]),
        warm=bool(d.get("warm", True)),
    )


def decode_landmark(d: dict[str, Any]) -> Landmark:
    return Landmark(
        j=int(d["j"]),
        position_m=_uarr(d["position_m"]),
        covariance_m2=_uarr(d["covariance_m2"]),
        source_strength=_uf(d["source_strength"]),
        n_observations=int(d["n_observations"]),
        rank=int(d.get("rank", 0)),
        strength_sigma_db=_uf(d.get("strength_sigma_db")),
    )


def decode_bank(d: dict[str, Any]) -> LandmarkBank:
    return LandmarkBank(
        t_s=float(d["t_s"]), landmarks=tuple(decode_landmark(x) for x in d["landmarks"])
    )


def decode_odometry(d: dict[str, Any]) -> Odometry:
    return Odometry(
        t0_s=float(d["t0_s"]),
        t1_s=float(d["t1_s"]),
        ee0_T_ee1=_upose(d["ee0_T_ee1"]),
        covariance=_uarr(d["covariance"]),
    )


def decode_step(d: dict[str, Any]) -> Step:
    odo = d.get("odometry")
    return Step(
        k=int(d["k"]),
        t_s=float(d["t_s"]),
        world_T_ee=_upose(d["world_T_ee"]),
        odometry=None if odo is None else decode_odometry(odo),
        observations=tuple(decode_observation(o) for o in d.get("observations", [])),
    )


def decode_command(d: dict[str, Any]) -> CommandRecord:
    ft = d.get("world_t_target")
    jt = d.get("joint_target_rad")
    return CommandRecord(
        t_s=float(d["t_s"]),
        world_t_target=None if ft is None else _uarr(ft),
        joint_target_rad=None if jt is None else _uarr(jt),
        note=str(d.get("note", "")),
        frame=d.get("frame", "ee"),
        done=bool(d.get("done", False)),
        propose=None if d.get("propose") is None else decode_proposal(d["propose"]),
        phase=str(d.get("phase", "")),
        expected_gain=_finite_or_none(d.get("expected_gain")),
    )


def decode_truth(d: dict[str, Any]) -> GroundTruth:
    return GroundTruth(
        t_s=float(d["t_s"]),
        sources_m=_uarr(d["sources_m"]).reshape(-1, 3),
        plume=dict(d.get("plume", {})),
    )


def decode_true_pose(d: dict[str, Any]) -> TruePose:
    return TruePose(t_s=float(d["t_s"]), world_T_ee=_upose(d["world_T_ee"]))
