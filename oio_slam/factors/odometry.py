"""Odometry (BetweenFactorPose3) and pose prior factors."""

from __future__ import annotations

import math
from functools import lru_cache

import gtsam
import numpy as np

from oio_slam.errors import MeasurementError
from oio_slam.factors.noise import gaussian_from_covariance
from oio_slam.types import Odometry


def odometry_factor(key0: int, key1: int, odometry: Odometry) -> gtsam.BetweenFactorPose3:
    """BetweenFactorPose3 X(k-1) -> X(k) with the kinematics' (6, 6) covariance
    (GTSAM order [rotation, translation], [rad^2, m^2]). MeasurementError if it is not PD."""
    if not np.all(np.isfinite(odometry.ee0_T_ee1.matrix())):
        raise MeasurementError("odometry pose contains NaN/inf; drop this step's odometry")
    if np.shape(odometry.covariance) != (6, 6):
        raise MeasurementError(
            f"odometry covariance must be (6, 6), got {np.shape(odometry.covariance)}"
        )
    cov = np.ascontiguousarray(odometry.covariance, dtype=np.float64)
    return gtsam.BetweenFactorPose3(key0, key1, odometry.ee0_T_ee1, _odometry_noise(cov.tobytes()))


@lru_cache(maxsize=64)
def _odometry_noise(covariance: bytes) -> gtsam.noiseModel.Gaussian:
    """The checked Gaussian noise of a (6, 6) covariance given as its float64 bytes: an arm's
    odometry covariance repeats from step to step, and the check costs more than the factor."""
    return gaussian_from_covariance(np.frombuffer(covariance, dtype=np.float64).reshape(6, 6))


def pose_prior_factor(
    key: int, world_T_ee: gtsam.Pose3, rot_sigma_rad: float, trans_sigma_m: float
) -> gtsam.PriorFactorPose3:
    """PriorFactorPose3 with isotropic rotation [rad] and translation [m] sigmas."""
    for s in (rot_sigma_rad, trans_sigma_m):
        if not (math.isfinite(s) and s > 0.0):
            raise MeasurementError(f"prior sigmas must be finite and > 0, got {s}")
    sig = np.array([rot_sigma_rad] * 3 + [trans_sigma_m] * 3, dtype=np.float64)
    return gtsam.PriorFactorPose3(key, world_T_ee, gtsam.noiseModel.Diagonal.Sigmas(sig))
