"""Robust kernels on whitened residuals, as GTSAM's mEstimators apply them.

One definition for every place that evaluates a robust RSSI residual outside GTSAM's own
noise models: the chunk factors (oio_slam.factors.rssi.rssi_batch_factor) and the vectorised
batch solver (oio_slam.estimation.batch_solver). Kernels: "huber", "tukey", "gaussian" (plain
least squares), width k in the residual's sigmas; e is a whitened residual (residual / sigma).
They equal gtsam.noiseModel.mEstimator.Huber / Tukey .weight and .loss elementwise (tested).
"""

from __future__ import annotations

import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.factors.noise import ROBUST_KERNELS


def _check(kernel: str) -> None:
    if kernel not in ROBUST_KERNELS:
        raise ConfigError(f"robust kernel must be one of {ROBUST_KERNELS}, got {kernel!r}")


def kernel_weight(e: np.ndarray, kernel: str, k: float | np.ndarray) -> np.ndarray:
    """IRLS weight w(e) (same shape as e) of whitened residuals e: the factor a robust noise
    model puts on a row's squared residual and on its Jacobian's normal equations. k: the
    kernel width in sigmas, one for every row or one per row (same shape as e)."""
    _check(kernel)
    e = np.asarray(e, dtype=np.float64)
    a = np.abs(e)
    if kernel == "huber":
        # min(1, k / |e|) is 1 exactly where |e| <= k (and cheaper than a select)
        return np.minimum(1.0, k / np.maximum(a, 1e-300))
    if kernel == "tukey":
        return np.where(a <= k, (1.0 - (e / k) ** 2) ** 2, 0.0)
    return np.ones_like(e)


def kernel_loss(e: np.ndarray, kernel: str, k: float) -> np.ndarray:
    """Robust loss rho(e) (same shape as e) of whitened residuals e; e^2 / 2 for "gaussian"
    (a graph's error is the sum of these)."""
    _check(kernel)
    e = np.asarray(e, dtype=np.float64)
    a = np.abs(e)
    if kernel == "huber":
        return np.where(a <= k, 0.5 * e * e, k * a - 0.5 * k * k)
    if kernel == "tukey":
        return np.where(a <= k, k * k / 6.0 * (1.0 - (1.0 - (e / k) ** 2) ** 3), k * k / 6.0)
    return 0.5 * e * e
