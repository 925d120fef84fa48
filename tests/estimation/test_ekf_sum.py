"""The joint EKF under the summed measurement (oio_slam.estimation.ekf_sum)."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.estimation import EkfEstimator, EstimatorConfig, make_estimator
from oio_slam.estimation.config import EkfConfig
from oio_slam.estimation.ekf import _LandmarkEkf
from oio_slam.estimation.ekf_sum import JointEkf, SumEkfEstimator, summed_reading
from oio_slam.estimation.synthetic import (
    SyntheticTrialConfig,
    arc_sources,
    estimator_config_kwargs,
    make_trial,
)
from oio_slam.models.rssi import RssiModel
from oio_slam.types import LandmarkProposal, Step


def _model(censor_db: float | None = None) -> RssiModel:
    return RssiModel(n=1.5, sigma_db=1.0, min_range_m=1e-3).with_censor_db(censor_db)


def _sum_config(tc: SyntheticTrialConfig, **ekf) -> EstimatorConfig:
    return EstimatorConfig(**estimator_config_kwargs(tc), ekf=EkfConfig(measurement="sum", **ekf))


@pytest.mark.parametrize("censor_db", [None, -3.0])
def test_joint_update_with_one_landmark_equals_the_per_landmark_ekf(censor_db):
    rng = np.random.default_rng(3)
    model = _model(censor_db)
    x0 = np.array([0.3, 0.05, 0.12, -10.0])
    P0 = np.diag([0.01, 0.02, 0.01, 4.0])
    one = _LandmarkEkf(x0, P0)
    joint = JointEkf()
    joint.add(7, x0, P0)
    outcomes = {True: 0, False: 0, None: 0}
    for _ in range(60):
        p = rng.uniform(-0.3, 0.3, 3) + [0.3, 0.0, 0.2]
        z = -10.0 - 15.0 * np.log10(np.linalg.norm(p - x0[:3])) + rng.normal(0.0, 3.0)
        ok = one.update(z, p, model, 1.0, gate=2.5)
        rd = summed_reading(model, p, joint.landmarks(), z, 20.0)
        got = joint.correct(rd, 1.0, 2.5) if rd.informative else None
        assert got == ok
        outcomes[ok] += 1
        np.testing.assert_allclose(joint.x, one.x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(joint.P, one.P, rtol=1e-9, atol=1e-15)
    assert outcomes[True] > 10 and outcomes[False] > 0  # both updates and gated readings
    assert (outcomes[None] > 0) == (censor_db is not None)  # explained non-detections


def _numeric_jacobian(model, p, X, z, eps=1e-7):
    flat = X.ravel()
    out = np.zeros(flat.size)
    for q in range(flat.size):
        d = np.zeros(flat.size)
        d[q] = eps
        hi = model.residual_sum(p[None], *_split(flat + d), [z])[0][0]
        lo = model.residual_sum(p[None], *_split(flat - d), [z])[0][0]
        out[q] = (hi - lo) / (2 * eps)
    return out


def _split(flat):
    X = flat.reshape(-1, 4)
    return X[:, :3], X[:, 3]


@pytest.mark.parametrize("censor_db", [None, -25.0])
def test_summed_jacobian_matches_numeric_derivatives_of_residual_sum(censor_db):
    rng = np.random.default_rng(5)
    model = _model(censor_db)
    X = np.array([[0.30, -0.10, 0.25, -10.0], [0.35, 0.08, 0.30, -12.0], [0.10, 0.40, 0.20, -30.0]])
    n_checked = 0
    for _ in range(10):
        p = rng.uniform(-0.1, 0.1, 3) + [0.3, 0.0, 0.3]
        z = float(rng.normal(-5.0, 2.0))
        full = summed_reading(model, p, X, z, 1e3)  # every landmark contributes
        np.testing.assert_allclose(
            full.H[0], _numeric_jacobian(model, p, X, z), rtol=1e-5, atol=1e-7
        )
        assert full.contributes.all()
        assert full.shares.sum() == pytest.approx(1.0)
        if not full.informative:  # a non-detection predicted below the level
            np.testing.assert_array_equal(full.H, 0.0)
            continue
        cut = summed_reading(model, p, X, z, 15.0)  # the far, weak one is left out
        np.testing.assert_array_equal(cut.contributes, full.shares >= 10**-1.5)
        assert not cut.contributes[2] and cut.contributes.any()
        cols = np.repeat(cut.contributes, 4)
        np.testing.assert_array_equal(cut.H[0, ~cols], 0.0)
        np.testing.assert_array_equal(cut.H[0, cols], full.H[0, cols])
        assert cut.r == full.r
        n_checked += 1
    assert n_checked > 0


def test_two_sources_one_landmark_cannot_explain_spawn_two():
    tc = arc_sources(2, 0.8, n_steps=100)  # two sources 0.56 m apart
    trial = make_trial(tc, np.random.default_rng(3))
    est = make_estimator("ekf", _sum_config(tc))
    assert isinstance(est, SumEkfEstimator)
    for s in trial.steps:
        est.add_step(s)
    lms = est.bank().landmarks
    assert len(lms) == 2 and len(est.joint) == 2
    d = np.linalg.norm(trial.sources_m[:, None] - [lm.position_m for lm in lms], axis=2)
    assert sorted(np.argmin(d, axis=0)) == [0, 1]  # one landmark per source
    assert np.all(np.min(d, axis=0) < 0.05)
    assert est.n_unexplained >= est.config.init.min_observations  # the second came from these
    # the joint covariance couples the two
    assert np.any(np.abs(est.joint.P[:4, 4:]) > 0.0)
    np.testing.assert_allclose(est.joint.P, est.joint.P.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(est.joint.P) > 0.0)


def test_a_spurious_landmark_is_pruned():
    tc = SyntheticTrialConfig(n_steps=50, rssi_sigma_db=1.0)
    trial = make_trial(tc, np.random.default_rng(9))
    est = SumEkfEstimator(_sum_config(tc))
    ghost = np.array([0.25, -0.20, 0.25])  # on the sweep, 0.27 m from the source
    j_ghost = None
    for s in trial.steps:
        est.add_step(s)
        if s.k == 25:  # once the source's landmark has formed
            assert len(est.joint) == 1
            j_ghost = est.propose(LandmarkProposal(ghost, np.eye(3) * 0.03**2, -14.0, 3.0))
            assert j_ghost is not None and len(est.joint) == 2
    live = {lm.j for lm in est.bank().landmarks}
    assert j_ghost not in live
    assert est.n_count_pruned >= 1
    best = est.bank().best()
    assert best is not None
    assert np.linalg.norm(best.position_m - trial.sources_m[0]) < 0.05


def test_one_source_the_summed_filter_finds_it_as_the_per_landmark_one():
    tc = SyntheticTrialConfig(n_steps=60, rssi_sigma_db=1.0)
    trial = make_trial(tc, np.random.default_rng(9))
    one = EkfEstimator(EstimatorConfig(**estimator_config_kwargs(tc)))
    summed = SumEkfEstimator(_sum_config(tc))
    for s in trial.steps:
        one.add_step(s)
        summed.add_step(s)
    a, b = one.bank().best(), summed.bank().best()
    assert a is not None and b is not None
    assert len(summed.bank().landmarks) == 1
    np.testing.assert_allclose(b.position_m, a.position_m, atol=5e-3)


def test_nan_reading_is_dropped_and_counted_and_a_nan_pose_raises():
    tc = SyntheticTrialConfig(n_steps=20, rssi_sigma_db=1.0)
    trial = make_trial(tc, np.random.default_rng(2))
    est = SumEkfEstimator(_sum_config(tc))
    for s in trial.steps[:10]:
        est.add_step(s)
    s = trial.steps[10]
    bad = dataclasses.replace(s.observations[0], rssi=math.nan)
    est.add_step(dataclasses.replace(s, observations=(bad, *s.observations[1:])))
    assert est.counters.n_bad_observations == 1
    assert np.all(np.isfinite(est.joint.x)) and np.all(np.isfinite(est.joint.P))
    nan_pose = gtsam.Pose3(gtsam.Rot3(), np.array([math.nan, 0.0, 0.0]))
    with pytest.raises(MeasurementError):
        est.add_step(Step(11, s.t_s + 1.0, nan_pose, None, ()))


def test_the_switch_is_validated_and_dispatched():
    assert isinstance(make_estimator("ekf"), EkfEstimator)
    est = make_estimator("ekf", {"ekf": {"measurement": "sum"}})
    assert isinstance(est, SumEkfEstimator) and est.name == "ekf"
    with pytest.raises(ConfigError, match="ekf.measurement"):
        EkfConfig(measurement="both")
    with pytest.raises(ConfigError, match="reweight_settled"):
        EkfConfig(measurement="sum", reweight_settled=True)
    with pytest.raises(ConfigError, match="residual_model"):
        EstimatorConfig(
            rssi=RssiModel(residual_model="ar1", correlation_readings=3.0),
            ekf=EkfConfig(measurement="sum"),
        )
    with pytest.raises(ConfigError, match="sum_window_readings"):
        EkfConfig(sum_window_readings=0)
