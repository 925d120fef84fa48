"""oio_slam.factors: odometry, prior, olfactory range and RSSI factors, noise models."""

from oio_slam.factors.noise import ROBUST_KERNELS, gaussian_from_covariance, robust_noise
from oio_slam.factors.odometry import odometry_factor, pose_prior_factor
from oio_slam.factors.range import range_factor
from oio_slam.factors.rssi import (
    effective_range,
    range_from_rssi,
    rssi_batch_factor,
    rssi_factor,
    rssi_prediction,
    rssi_residual,
    rssi_sigma_to_range_sigma,
)

__all__ = [
    "ROBUST_KERNELS",
    "effective_range",
    "gaussian_from_covariance",
    "odometry_factor",
    "pose_prior_factor",
    "range_factor",
    "range_from_rssi",
    "robust_noise",
    "rssi_batch_factor",
    "rssi_factor",
    "rssi_prediction",
    "rssi_residual",
    "rssi_sigma_to_range_sigma",
]
