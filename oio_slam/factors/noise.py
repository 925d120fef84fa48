"""Noise models: Gaussian from a covariance (checked positive definite) and robust kernels."""

from __future__ import annotations

import math
from typing import Literal

import gtsam
import numpy as np

from oio_slam.errors import ConfigError, MeasurementError

RobustKernel = Literal["huber", "tukey", "gaussian"]
ROBUST_KERNELS: tuple[str, ...] = ("huber", "tukey", "gaussian")


def gaussian_from_covariance(covariance: np.ndarray) -> gtsam.noiseModel.Gaussian:
    """Gaussian noise from a (d, d) covariance; MeasurementError unless finite, symmetric, PD."""
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1]:
        raise MeasurementError(f"covariance must be square, got shape {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise MeasurementError("covariance contains NaN/inf; drop this measurement")
    if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-15):
        raise MeasurementError("covariance is not symmetric; fix the odometry model")
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError as e:
        raise MeasurementError(
            "covariance is not positive definite; the odometry model must give a PD (6, 6) matrix"
        ) from e
    return gtsam.noiseModel.Gaussian.Covariance(cov)


def robust_noise(sigma: float, kernel: RobustKernel, k: float) -> gtsam.noiseModel.Base:
    """Scalar noise with sigma (measurement units) wrapped in a Huber/Tukey kernel of width k
    (in sigmas); kernel "gaussian" returns the plain isotropic model."""
    if not (math.isfinite(sigma) and sigma > 0.0):
        raise MeasurementError(f"noise sigma must be finite and > 0, got {sigma}")
    base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
    if kernel == "gaussian":
        return base
    if not (math.isfinite(k) and k > 0.0):
        raise ConfigError(f"robust kernel width must be > 0, got {k}")
    m: gtsam.noiseModel.mEstimator.Base
    if kernel == "huber":
        m = gtsam.noiseModel.mEstimator.Huber.Create(float(k))
    elif kernel == "tukey":
        m = gtsam.noiseModel.mEstimator.Tukey.Create(float(k))
    else:
        raise ConfigError(f"robust kernel must be one of {ROBUST_KERNELS}, got {kernel!r}")
    return gtsam.noiseModel.Robust.Create(m, base)
