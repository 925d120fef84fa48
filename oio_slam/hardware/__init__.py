"""oio_slam.hardware: the SO-101's Feetech servo bus and the fingertip sensor board.

- feetech: the STS protocol (pure); bus: FeetechBus, ServoError, scan; arm: SerialArm;
- health: servo identity, feedback and EEPROM limits, the start-up check before torque;
- board: the $OIO line protocol and clock alignment (pure); nose: SerialNose;
- sim_servo / sim_board: simulated devices speaking the same bytes (reach them through
  oio_slam.testing: a pty pair or the oiosim:// URL handler).
pyserial is imported here (transport, bus, arm, nose) and in oio_slam.testing only.
"""

from __future__ import annotations

from oio_slam.hardware.arm import ArmStats, SerialArm, SerialArmConfig
from oio_slam.hardware.bus import FeetechBus, PortLostError, ServoError, ServoInfo, scan
from oio_slam.hardware.calibration import ArmCalibration, JointCalibration
from oio_slam.hardware.health import ServoCheckError, ServoHealth, check_servos, read_health
from oio_slam.hardware.nose import NoseStats, SerialNose, SerialNoseConfig
from oio_slam.hardware.sim_board import SimBoard, SimBoardConfig
from oio_slam.hardware.sim_servo import SimServoBus, sim_bus_for_arm

__all__ = [
    "ArmCalibration",
    "ArmStats",
    "FeetechBus",
    "JointCalibration",
    "NoseStats",
    "PortLostError",
    "SerialArm",
    "SerialArmConfig",
    "SerialNose",
    "SerialNoseConfig",
    "ServoCheckError",
    "ServoError",
    "ServoHealth",
    "ServoInfo",
    "SimBoard",
    "SimBoardConfig",
    "SimServoBus",
    "check_servos",
    "read_health",
    "scan",
    "sim_bus_for_arm",
]
