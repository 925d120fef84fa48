from __future__ import annotations

import gtsam
import numpy as np
import pytest

from oio_slam.errors import EstimationError
from oio_slam.estimation.lm import levenberg_marquardt


def _pose2_graph():
    rng = np.random.default_rng(0)
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    g.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 0.01)))
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.02]))
    pose = gtsam.Pose2()
    v.insert(0, pose)
    for k in range(1, 30):
        step = gtsam.Pose2(1.0, 0.0, 0.2)
        g.add(gtsam.BetweenFactorPose2(k - 1, k, step, odo))
        pose = pose.compose(step)
        v.insert(k, pose.retract(rng.normal(0, 0.3, 3)))
    g.add(gtsam.BetweenFactorPose2(0, 29, gtsam.Pose2(0.5, 0.5, 0.1), odo))  # a loop closure
    return g, v


def test_matches_gtsam_levenberg_marquardt():
    g, v = _pose2_graph()
    ours = levenberg_marquardt(g, v, max_iterations=100)
    ref = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    assert ours.error_final == pytest.approx(g.error(ref), rel=1e-6, abs=1e-9)
    assert ours.error_final < ours.error_initial
    for k in range(30):
        assert ours.values.atPose2(k).equals(ref.atPose2(k), 1e-5)


def test_singular_system_raises_estimation_error():
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    v.insert(0, gtsam.Pose2())
    v.insert(1, gtsam.Pose2())
    g.add(
        gtsam.BetweenFactorPose2(
            0, 1, gtsam.Pose2(1, 0, 0), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
        )
    )
    # no prior: the system is gauge-free; damping hides it at first, so force lambda tiny
    with pytest.raises(EstimationError):
        levenberg_marquardt(g, v, lambda_initial=0.0)


def test_landmark_covariances_match_gtsam_marginals():
    from oio_slam.estimation.batch import landmark_covariances

    rng = np.random.default_rng(4)
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    lks = [gtsam.symbol("l", j) for j in range(2)]
    for lk in lks:
        v.insert(lk, rng.normal(size=3))
        g.add(gtsam.PriorFactorPoint3(lk, v.atPoint3(lk), gtsam.noiseModel.Isotropic.Sigma(3, 2.0)))
    for k in range(20):
        x = gtsam.symbol("x", k)
        pose = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
        v.insert(x, pose)
        g.add(gtsam.PriorFactorPose3(x, pose, gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
        for lk in lks:
            g.add(
                gtsam.RangeFactor3D(
                    x, lk, pose.range(v.atPoint3(lk)), gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
                )
            )
    ref = gtsam.Marginals(g, v)
    ours = landmark_covariances(g.linearize(v), lks)
    for lk in lks:
        np.testing.assert_allclose(ours[lk], ref.marginalCovariance(lk), rtol=1e-8, atol=1e-12)
