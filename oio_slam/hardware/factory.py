"""One-call constructors for the CLI (`oio-slam run --arm URL --nose URL`) and configs from
TOML tables.

    arm = open_arm("serial:///dev/ttyACM0", calibration="~/.cache/.../so101_follower.json",
                   clock=clock.now)
    nose = open_nose("serial:///dev/ttyUSB0", clock=clock.now, on_raw=log.board_raw)
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from oio_slam.errors import ConfigError
from oio_slam.hardware.arm import SerialArm, SerialArmConfig
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.nose import SerialNose, SerialNoseConfig

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

C = TypeVar("C", bound="DataclassInstance")


def config_from_dict(cls: type[C], table: dict[str, Any] | None) -> C:
    """A frozen config dataclass from a TOML table; unknown keys are a ConfigError."""
    table = dict(table or {})
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} keys {unknown}; known: {sorted(known)}")
    try:
        return cls(**table)
    except TypeError as e:
        raise ConfigError(f"bad {cls.__name__} table: {e}") from e


def lerobot_calibration_path(robot_id: str, robot_type: str = "so101_follower") -> Path:
    """Where LeRobot keeps a robot's calibration: $HF_LEROBOT_CALIBRATION, else
    $HF_LEROBOT_HOME/calibration, else $HF_HOME/lerobot/calibration (~/.cache/huggingface)."""
    base = os.environ.get("HF_LEROBOT_CALIBRATION")
    if base is None:
        home = os.environ.get("HF_LEROBOT_HOME") or os.path.join(
            os.environ.get("HF_HOME", os.path.expanduser("~/.cache/huggingface")), "lerobot"
        )
        base = os.path.join(home, "calibration")
    return Path(base) / "robots" / robot_type / f"{robot_id}.json"


def open_arm(
    url: str,
    *,
    calibration: ArmCalibration | str | Path | None = None,
    config: SerialArmConfig | dict | None = None,
    clock: Callable[[], float] | None = None,
) -> SerialArm:
    """SerialArm on ``url``; ``calibration`` an ArmCalibration or a LeRobot JSON path."""
    if isinstance(calibration, (str, Path)):
        calibration = ArmCalibration.from_lerobot_json(Path(calibration).expanduser())
    if isinstance(config, dict):
        config = config_from_dict(SerialArmConfig, config)
    return SerialArm(url, calibration, config, clock)


def open_nose(
    url: str,
    *,
    config: SerialNoseConfig | dict | None = None,
    clock: Callable[[], float] | None = None,
    on_raw: Callable[[float, bytes], None] | None = None,
) -> SerialNose:
    if isinstance(config, dict):
        config = config_from_dict(SerialNoseConfig, config)
    return SerialNose(url, config, clock, on_raw)
