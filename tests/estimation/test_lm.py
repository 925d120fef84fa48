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
    g.add(gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(1, 0, 0), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    # no prior: the system is gauge-free; damping hides it at first, so force lambda tiny
    with pytest.raises(EstimationError):
        levenberg_marquardt(g, v, lambda_initial=0.0)
