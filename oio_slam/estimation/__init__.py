"""oio_slam.estimation: iSAM2 online estimator, batch LM, reference EKF, landmark bank."""

from oio_slam.estimation.batch import BatchEstimator
from oio_slam.estimation.config import (
    BatchConfig,
    EkfConfig,
    EstimatorConfig,
    Isam2Config,
    LandmarkInitConfig,
    PairConfig,
    PriorConfig,
    RobustConfig,
)
from oio_slam.estimation.ekf import EkfEstimator
from oio_slam.estimation.estimator_base import Estimator
from oio_slam.estimation.factory import ESTIMATORS, make_estimator
from oio_slam.estimation.isam2 import Isam2Estimator

__all__ = [
    "ESTIMATORS",
    "BatchConfig",
    "BatchEstimator",
    "EkfConfig",
    "EkfEstimator",
    "Estimator",
    "EstimatorConfig",
    "Isam2Config",
    "Isam2Estimator",
    "LandmarkInitConfig",
    "PairConfig",
    "PriorConfig",
    "RobustConfig",
    "make_estimator",
]
