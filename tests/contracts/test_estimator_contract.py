"""The Estimator contract against every estimator of make_estimator."""

from __future__ import annotations

import dataclasses

import pytest

from contracts.estimator_contract import EstimatorContract
from oio_slam.estimation import ESTIMATORS, make_estimator

pytestmark = pytest.mark.timeout(120)


def test_every_estimator_has_a_contract_class():
    names = {c.name for c in (TestIsam2, TestBatch, TestEkf, TestEkfSum)}
    assert names == set(ESTIMATORS)


class TestIsam2(EstimatorContract):
    name = "isam2"

    def make(self, config):
        return make_estimator(self.name, config)


class TestBatch(EstimatorContract):
    name = "batch"

    def make(self, config):
        return make_estimator(self.name, config)


class TestEkf(EstimatorContract):
    name = "ekf"
    uses_odometry = False  # the filter places each reading at the step's FK pose

    def make(self, config):
        return make_estimator(self.name, config)


class TestEkfSum(EstimatorContract):
    """The EKF under the summed measurement ([estimator.ekf] measurement = "sum")."""

    name = "ekf"
    uses_odometry = False

    def make(self, config):
        ekf = dataclasses.replace(config.ekf, measurement="sum")
        return make_estimator(self.name, dataclasses.replace(config, ekf=ekf))
