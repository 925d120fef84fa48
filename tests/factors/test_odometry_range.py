"""Odometry, prior and range factors: built-in agreement, numerical Jacobians, bad input."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.factors import (
    odometry_factor,
    pose_prior_factor,
    range_factor,
    robust_noise,
)
from oio_slam.types import Odometry

OFFSET = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.10]))


def _odo(cov: np.ndarray) -> Odometry:
    return Odometry(0.0, 1.0, gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([0.01, 0, 0])), cov)


def test_odometry_factor_whitens_with_covariance():
    cov = np.diag([1e-4] * 3 + [1e-6] * 3)
    f = odometry_factor(X(0), X(1), _odo(cov))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3())
    v.insert(X(1), gtsam.Pose3(gtsam.Rot3.Rz(0.1 + 1e-2), np.array([0.01, 0, 0])))
    # error 0.5 * (0.01 / 0.01)^2 from the yaw residual alone
    assert f.error(v) == pytest.approx(0.5, rel=1e-3)


@pytest.mark.parametrize(
    "cov",
    [np.diag([1e-4] * 5 + [-1e-6]), np.zeros((6, 6)), np.full((6, 6), math.nan), np.eye(3)],
)
def test_odometry_rejects_non_pd_covariance(cov):
    with pytest.raises(MeasurementError):
        odometry_factor(X(0), X(1), _odo(cov))


def test_pose_prior():
    f = pose_prior_factor(X(0), gtsam.Pose3(), 0.01, 0.001)
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3(), np.array([0.001, 0, 0])))
    assert f.error(v) == pytest.approx(0.5)
    with pytest.raises(MeasurementError):
        pose_prior_factor(X(0), gtsam.Pose3(), 0.0, 0.001)


def test_range_factor_matches_range_factor3d_at_identity_mount():
    rng = np.random.default_rng(0)
    pose = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
    lm = rng.normal(size=3)
    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(L(0), lm)
    f = range_factor(X(0), L(0), 1.0, 0.1, gtsam.Pose3(), kernel="gaussian")
    ref = gtsam.RangeFactor3D(X(0), L(0), 1.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1))
    np.testing.assert_allclose(
        f.linearize(v).jacobian()[0], ref.linearize(v).jacobian()[0], atol=1e-12
    )


def test_range_factor_with_mount_numerical_jacobian():
    rng = np.random.default_rng(1)
    pose = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
    lm = rng.normal(size=3)
    f = range_factor(X(0), L(0), 0.5, 1.0, OFFSET, kernel="gaussian")

    def h(p, q):
        v = gtsam.Values()
        v.insert(X(0), p)
        v.insert(L(0), q)
        return f.unwhitenedError(v)

    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(L(0), lm)
    Ab = f.linearize(v).jacobian()[0]
    np.testing.assert_allclose(Ab[:, :6], numericalDerivative21(h, pose, lm), atol=1e-6)
    np.testing.assert_allclose(Ab[:, 6:9], numericalDerivative22(h, pose, lm), atol=1e-6)


def test_robust_kernels_downweight_outliers():
    gauss = robust_noise(0.1, "gaussian", 1.0)
    huber = robust_noise(0.1, "huber", 1.345)
    tukey = robust_noise(0.1, "tukey", 4.685)
    r = np.array([2.0])  # 20 sigma
    assert huber.loss(huber.mahalanobisDistance(r)) < 0.5 * gauss.mahalanobisDistance(r) ** 2
    assert tukey.loss(tukey.mahalanobisDistance(r)) < huber.loss(huber.mahalanobisDistance(r))
    with pytest.raises(ConfigError):
        robust_noise(0.1, "cauchy", 1.0)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [0.0, -0.1, math.nan])
def test_range_rejects_bad_range(bad):
    with pytest.raises(MeasurementError):
        range_factor(X(0), L(0), bad, 0.1, OFFSET)
