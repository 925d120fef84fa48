"""The batch estimator on its own: association from its pose filter and landmark tracker (no
online smoother inside), the same graph and optimum as re-solving an online recording."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from oio_slam.errors import EstimationError
from oio_slam.estimation import BatchEstimator, EstimatorConfig, Isam2Estimator
from oio_slam.estimation.batch import LandmarkTracker, PoseFilter
from oio_slam.models.rssi import RssiModel


def test_standalone_batch_records_the_online_association_and_reaches_its_optimum(trial, est_cfg):
    online = Isam2Estimator(est_cfg, record=True)
    alone = BatchEstimator(est_cfg)
    for s in trial.steps:
        online.add_step(s)
        alone.add_step(s)
    assert not any(isinstance(v, Isam2Estimator) for v in vars(alone).values())
    got = [(r.k, r.j, r.i, r.rssi) for r in alone.recording.recorded_readings]
    want = [(r.k, r.j, r.i, r.rssi) for r in online.graph.recorded_readings]
    assert got == want and len(got) > 20
    ref = BatchEstimator.from_online(online).bank()
    bank = alone.bank()
    assert [lm.j for lm in bank.landmarks] == [lm.j for lm in ref.landmarks]
    for a, b in zip(bank.landmarks, ref.landmarks, strict=True):
        assert np.linalg.norm(a.position_m - b.position_m) < 1e-4
        np.testing.assert_allclose(a.covariance_m2, b.covariance_m2, rtol=1e-2)
    # the running estimate association used is close to the optimum
    j = bank.best().j
    tracked = alone.estimate().atPoint3(gtsam.symbol("l", j))
    assert np.linalg.norm(tracked - bank.best().position_m) < 0.05


def test_a_re_solving_batch_refuses_new_steps(trial, est_cfg):
    online = Isam2Estimator(est_cfg, record=True)
    online.add_step(trial.steps[0])
    b = BatchEstimator.from_online(online)
    with pytest.raises(EstimationError, match="re-solves a recording"):
        b.add_step(trial.steps[1])
    with pytest.raises(EstimationError, match="record=True"):
        BatchEstimator.from_online(Isam2Estimator(est_cfg))


def test_pose_filter_fuses_odometry_with_the_fk_prior(trial, est_cfg):
    """Between dead reckoning and the FK pose, and with a covariance that stops growing."""
    pri = replace(est_cfg.priors, fk_trans_sigma_m=0.01, fk_rot_sigma_rad=0.02)
    est_cfg = replace(est_cfg, priors=pri)
    f = PoseFilter(est_cfg)
    pose = None
    for s in trial.steps[:30]:
        pred = s.world_T_ee if pose is None else pose.compose(s.odometry.ee0_T_ee1)
        pose = f.update(s, pred, odometry_used=pose is not None)
        fk = s.world_T_ee.localCoordinates(pose)
        assert np.all(np.isfinite(fk))
        assert np.linalg.norm(fk[3:]) < 3.0 * est_cfg.priors.fk_trans_sigma_m
    sig = np.sqrt(np.diag(f.cov))
    assert np.all(sig[3:] < est_cfg.priors.fk_trans_sigma_m)  # better than FK alone
    # without FK priors it dead-reckons: the odometry composed, the covariance growing
    dr = PoseFilter(
        replace(est_cfg, priors=replace(pri, fk_trans_sigma_m=None, fk_rot_sigma_rad=None))
    )
    pose = dr.update(trial.steps[0], trial.steps[0].world_T_ee, odometry_used=False)
    before = np.trace(dr.cov)
    for s in trial.steps[1:10]:
        pred = pose.compose(s.odometry.ee0_T_ee1)
        pose = dr.update(s, pred, odometry_used=True)
        assert pose.equals(pred, 1e-12)
    assert np.trace(dr.cov) > before


def test_landmark_tracker_converges_on_exact_readings():
    model = RssiModel(n=1.5, sigma_db=1.0, min_range_m=1e-3)
    cfg = EstimatorConfig(rssi=model)
    tracker = LandmarkTracker(cfg)
    source, strength = np.array([0.3, 0.1, 0.15]), -10.0
    tracker.spawn(0, source + np.array([0.05, -0.04, 0.03]), strength + 2.0)
    rng = np.random.default_rng(1)
    for _ in range(40):
        for p in rng.normal([0.2, 0.0, 0.2], 0.12, (3, 3)):
            tracker.add(0, p, float(model.predict(np.linalg.norm(p - source), strength)))
        tracker.update()
    np.testing.assert_allclose(tracker.x[0][:3], source, atol=2e-3)
    assert tracker.x[0][3] == pytest.approx(strength, abs=0.05)
    tracker.remove(0)
    assert not tracker.x and not tracker.tracks
