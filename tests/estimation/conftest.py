from __future__ import annotations

import numpy as np
import pytest

from oio_slam.estimation import EstimatorConfig
from oio_slam.estimation.synthetic import (
    SyntheticTrialConfig,
    estimator_config_kwargs,
    make_trial,
)


@pytest.fixture(scope="session")
def trial_cfg() -> SyntheticTrialConfig:
    return SyntheticTrialConfig(n_steps=60, rssi_sigma_db=1.0)


@pytest.fixture(scope="session")
def trial(trial_cfg):
    return make_trial(trial_cfg, np.random.default_rng(7))


@pytest.fixture(scope="session")
def est_cfg(trial_cfg) -> EstimatorConfig:
    return EstimatorConfig(**estimator_config_kwargs(trial_cfg))
