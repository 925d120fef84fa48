"""Vectorised SE(3) against gtsam.Pose3 and GTSAM's pose factors."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from oio_slam.estimation import se3


def _xis(rng: np.random.Generator, angle: float, n: int = 20) -> np.ndarray:
    xi = rng.normal(0.0, 1.0, (n, 6))
    xi[:, :3] *= angle / np.linalg.norm(xi[:, :3], axis=1, keepdims=True)
    return xi


# angles across the series / closed-form switch points (0.02, 0.1) and near pi
ANGLES = [0.0, 1e-9, 1e-4, 0.0199, 0.0201, 0.05, 0.0999, 0.1001, 0.7, 2.0, 3.1]


@pytest.mark.parametrize("angle", ANGLES)
def test_exp_log_and_log_derivative_match_gtsam(angle):
    rng = np.random.default_rng(int(angle * 1e4) + 1)
    xi = _xis(rng, angle)
    R, t = se3.exp(xi)
    back = se3.log(R, t)
    dlog = se3.log_derivative(xi)
    for q in range(len(xi)):
        T = gtsam.Pose3.Expmap(xi[q])
        np.testing.assert_allclose(np.c_[R[q], t[q]], T.matrix()[:3], atol=1e-14)
        np.testing.assert_allclose(back[q], gtsam.Pose3.Logmap(T), atol=1e-12)
        np.testing.assert_allclose(dlog[q], gtsam.Pose3.LogmapDerivative(xi[q]), atol=1e-12)


def test_retract_is_gtsams():
    rng = np.random.default_rng(3)
    for _ in range(10):
        T = gtsam.Pose3.Expmap(rng.normal(0.0, 1.0, 6))
        d = rng.normal(0.0, 0.3, 6)
        R, t = se3.retract(T.rotation().matrix(), T.translation(), d)
        np.testing.assert_allclose(np.c_[R, t], T.retract(d).matrix()[:3], atol=1e-14)


def _rt(T: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
    return T.rotation().matrix(), T.translation()


def test_pose_factor_residuals_and_jacobians_match_gtsams_linearisation():
    rng = np.random.default_rng(4)
    unit = gtsam.noiseModel.Unit.Create(6)
    for scale in (1e-3, 0.5):  # near the measurement and far from it
        for _ in range(5):
            T0 = gtsam.Pose3.Expmap(rng.normal(0.0, 1.0, 6))
            M = gtsam.Pose3.Expmap(rng.normal(0.0, 0.5, 6))
            T1 = T0.compose(M).retract(rng.normal(0.0, scale, 6))
            v = gtsam.Values()
            v.insert(1, T0)
            v.insert(2, T1)
            jac, b = gtsam.BetweenFactorPose3(1, 2, M, unit).linearize(v).jacobian()
            e, J0, J1 = se3.between_residual(*_rt(T0), *_rt(T1), *_rt(M))
            np.testing.assert_allclose(-e, b, atol=1e-12)
            np.testing.assert_allclose(np.c_[J0, J1], jac, atol=1e-12)
            jac, b = gtsam.PriorFactorPose3(2, M, unit).linearize(v).jacobian()
            e, J = se3.prior_residual(*_rt(T1), *_rt(M))
            np.testing.assert_allclose(-e, b, atol=1e-12)
            np.testing.assert_allclose(J, jac, atol=1e-12)
