"""oio_slam.factors: the key scheme, odometry, prior, olfactory range and RSSI factors, noise
models."""

from oio_slam.factors.keys import N_KEY, A, L, N, X, copy_value, key_name
from oio_slam.factors.noise import ROBUST_KERNELS, gaussian_from_covariance, robust_noise
from oio_slam.factors.odometry import odometry_factor, pose_prior_factor
from oio_slam.factors.range import range_factor
from oio_slam.factors.rssi import (
    Ar1Rows,
    RssiChunk,
    rssi_ar1_batch_factor,
    rssi_ar1_factor,
    rssi_batch_factor,
    rssi_factor,
    rssi_sum_batch_factor,
    rssi_sum_factor,
    rssi_sum_pose_factor,
)

__all__ = [
    "N_KEY",
    "Ar1Rows",
    "ROBUST_KERNELS",
    "RssiChunk",
    "A",
    "L",
    "N",
    "X",
    "copy_value",
    "gaussian_from_covariance",
    "key_name",
    "odometry_factor",
    "pose_prior_factor",
    "range_factor",
    "robust_noise",
    "rssi_ar1_batch_factor",
    "rssi_ar1_factor",
    "rssi_batch_factor",
    "rssi_factor",
    "rssi_sum_batch_factor",
    "rssi_sum_factor",
    "rssi_sum_pose_factor",
]
