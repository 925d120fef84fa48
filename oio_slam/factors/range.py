"""Olfactory range factor: sensor mounted at ee_T_sensor on the fingertip, robust noise."""

from __future__ import annotations

import math

import gtsam

from oio_slam.errors import MeasurementError
from oio_slam.factors.noise import RobustKernel, robust_noise


def range_factor(
    pose_key: int,
    landmark_key: int,
    range_m: float,
    sigma_m: float,
    ee_T_sensor: gtsam.Pose3,
    kernel: RobustKernel = "huber",
    kernel_k: float = 1.345,
) -> gtsam.RangeFactorWithTransform3D:
    """Range [m] from the sensor at world_T_ee * ee_T_sensor to landmark Point3 [m]."""
    if not (math.isfinite(range_m) and range_m > 0.0):
        raise MeasurementError(f"range must be finite and > 0 m, got {range_m}")
    noise = robust_noise(sigma_m, kernel, kernel_k)
    return gtsam.RangeFactorWithTransform3D(
        pose_key, landmark_key, float(range_m), noise, ee_T_sensor
    )
