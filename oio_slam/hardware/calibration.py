"""Joint calibration of a Feetech arm, compatible with LeRobot's SO-101 calibration JSON.

LeRobot format: ``{motor_name: {"id", "drive_mode", "homing_offset", "range_min", "range_max"}}``.
The servo itself reports Present_Position = Actual_Position - Homing_Offset once the offset is
in its EEPROM. Mapping of (offset-corrected) ticks to radians, the SO-101 "new calibration"
convention (joint zero at the middle of the calibrated range, as in so101_new_calib.urdf)::

    q_rad = sign * (ticks - (range_min + range_max) / 2) * 2*pi / 4096,  sign = -1 if drive_mode

Note 4096 (not LeRobot's 4095 of its DEGREES mode): 2*pi/4096 rad per tick. Without a
calibration file every joint gets range 1..4095, i.e. zero at tick 2048 (the zero tick of
oio_slam.kinematics.encoder.EncoderModel, and of the STS "set position to 2048" command).
A LeRobot range of 0..4095 (wrist_roll) puts zero at 2047.5, half a tick away.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.hardware.feetech import TICKS_PER_REV

RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_REV
SO101_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")


@dataclass(frozen=True, slots=True, kw_only=True)
class JointCalibration:
    """One servo: bus id, direction, EEPROM homing offset [ticks], calibrated range [ticks]."""

    servo_id: int
    drive_mode: int = 0
    homing_offset: int = 0
    range_min: int = 1  # default range 1..4095: zero at tick 2048, as oio_slam.kinematics.encoder
    range_max: int = TICKS_PER_REV - 1

    def __post_init__(self) -> None:
        if not 0 <= self.servo_id <= 252:
            raise ConfigError(f"servo id must be 0..252, got {self.servo_id}")
        if self.drive_mode not in (0, 1):
            raise ConfigError(f"drive_mode must be 0 or 1, got {self.drive_mode}")
        if not -2047 <= self.homing_offset <= 2047:
            raise ConfigError(f"homing_offset must be within +-2047, got {self.homing_offset}")
        if not 0 <= self.range_min < self.range_max <= TICKS_PER_REV - 1:
            raise ConfigError(
                f"need 0 <= range_min < range_max <= 4095, got {self.range_min}..{self.range_max}"
            )

    @property
    def mid_ticks(self) -> float:
        return 0.5 * (self.range_min + self.range_max)

    @property
    def sign(self) -> float:
        return -1.0 if self.drive_mode else 1.0


@dataclass(frozen=True, slots=True, kw_only=True)
class ArmCalibration:
    """Calibration of every arm joint, in joint order."""

    joint_names: tuple[str, ...] = SO101_JOINTS
    joints: tuple[JointCalibration, ...] = tuple(
        JointCalibration(servo_id=i + 1) for i in range(len(SO101_JOINTS))
    )

    def __post_init__(self) -> None:
        if len(self.joint_names) != len(self.joints) or not self.joints:
            raise ConfigError(
                f"{len(self.joint_names)} joint names but {len(self.joints)} calibrations"
            )
        ids = [j.servo_id for j in self.joints]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"servo ids must be distinct, got {ids}")

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(j.servo_id for j in self.joints)

    @property
    def mid_ticks(self) -> np.ndarray:
        return np.array([j.mid_ticks for j in self.joints], dtype=np.float64)

    @property
    def signs(self) -> np.ndarray:
        return np.array([j.sign for j in self.joints], dtype=np.float64)

    @property
    def range_min(self) -> np.ndarray:
        return np.array([j.range_min for j in self.joints], dtype=np.int64)

    @property
    def range_max(self) -> np.ndarray:
        return np.array([j.range_max for j in self.joints], dtype=np.int64)

    def ticks_to_rad(self, ticks: np.ndarray) -> np.ndarray:
        """(N,) Present_Position ticks -> (N,) joint angles [rad]."""
        t = np.asarray(ticks, dtype=np.float64)
        return self.signs * (t - self.mid_ticks) * RAD_PER_TICK

    def rad_to_ticks(self, q_rad: np.ndarray) -> np.ndarray:
        """(N,) joint angles [rad] -> (N,) float ticks (not rounded, not clipped)."""
        q = np.asarray(q_rad, dtype=np.float64)
        return self.mid_ticks + self.signs * q / RAD_PER_TICK

    @classmethod
    def from_lerobot_json(
        cls, path: str | Path, joint_names: tuple[str, ...] = SO101_JOINTS
    ) -> ArmCalibration:
        """Load LeRobot's calibration JSON; ``joint_names`` picks the joints (gripper ignored)."""
        try:
            raw = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"cannot read calibration {path}: {e}") from e
        return cls.from_lerobot_dict(raw, joint_names)

    @classmethod
    def from_lerobot_dict(
        cls, raw: dict, joint_names: tuple[str, ...] = SO101_JOINTS
    ) -> ArmCalibration:
        if not isinstance(raw, dict):
            raise ConfigError("a LeRobot calibration is a JSON object {motor: {...}}")
        joints = []
        for name in joint_names:
            entry = raw.get(name)
            if not isinstance(entry, dict):
                raise ConfigError(f"calibration has no entry for joint {name!r}")
            try:
                joints.append(
                    JointCalibration(
                        servo_id=int(entry["id"]),
                        drive_mode=int(entry.get("drive_mode", 0)),
                        homing_offset=int(entry["homing_offset"]),
                        range_min=int(entry["range_min"]),
                        range_max=int(entry["range_max"]),
                    )
                )
            except (KeyError, TypeError, ValueError) as e:
                raise ConfigError(f"calibration entry {name!r} is incomplete: {e}") from e
        return cls(joint_names=tuple(joint_names), joints=tuple(joints))

    def to_lerobot_dict(self) -> dict:
        return {
            name: {
                "id": j.servo_id,
                "drive_mode": j.drive_mode,
                "homing_offset": j.homing_offset,
                "range_min": j.range_min,
                "range_max": j.range_max,
            }
            for name, j in zip(self.joint_names, self.joints, strict=True)
        }
