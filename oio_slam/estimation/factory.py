"""make_estimator: build an estimator by name."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from oio_slam.errors import ConfigError
from oio_slam.estimation.batch import BatchEstimator
from oio_slam.estimation.config import EstimatorConfig
from oio_slam.estimation.ekf import EkfEstimator
from oio_slam.estimation.estimator_base import Estimator
from oio_slam.estimation.isam2 import Isam2Estimator

ESTIMATORS = ("isam2", "batch", "ekf")


def make_estimator(
    name: str, config: EstimatorConfig | Mapping[str, Any] | None = None
) -> Estimator:
    """name in {"isam2", "batch", "ekf"}; config an EstimatorConfig, a dict of its fields, or
    None for the defaults. "ekf" with ekf.measurement = "sum" is the joint EKF under the
    summed measurement (oio_slam.estimation.ekf_sum)."""
    if config is None:
        cfg = EstimatorConfig()
    elif isinstance(config, EstimatorConfig):
        cfg = config
    elif isinstance(config, Mapping):
        cfg = EstimatorConfig.from_dict(config)
    else:
        raise ConfigError(
            f"estimator config must be EstimatorConfig or a mapping, got {type(config).__name__}"
        )
    if cfg.pair.on and name == "batch":
        raise ConfigError(
            "estimator 'batch': pair.mode = 'pair' is implemented in the EKF and iSAM2; the "
            "batch estimator takes each reading on its own (pair.mode = 'off')"
        )
    if name == "isam2":
        return Isam2Estimator(cfg)
    if name == "batch":
        return BatchEstimator(cfg)
    if name == "ekf":
        if cfg.ekf.measurement == "sum":
            from oio_slam.estimation.ekf_sum import SumEkfEstimator

            return SumEkfEstimator(cfg)
        return EkfEstimator(cfg)
    raise ConfigError(f"unknown estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")
