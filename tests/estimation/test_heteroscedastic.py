"""A residual sigma that grows with distance (RssiModel.sigma_near_db > 0): each reading is
weighed with the sigma of its distance to the landmark estimate when it arrives; a constant
model weighs as before (the golden replays and the other tests hold that)."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError
from oio_slam.estimation import EstimatorConfig, make_estimator
from oio_slam.estimation.batch import BatchEstimator
from oio_slam.estimation.common import SIGMA_STEP_DB, reading_sigma_db, reading_sigmas_db
from oio_slam.estimation.config import BatchConfig
from oio_slam.estimation.ekf import EkfEstimator
from oio_slam.estimation.isam2 import Isam2Estimator
from oio_slam.estimation.synthetic import (
    SyntheticTrialConfig,
    estimator_config_kwargs,
    make_trial,
)
from oio_slam.models.rssi import RssiModel
from oio_slam.types import LandmarkProposal, Observation, Odometry, Step

HET = RssiModel(n=1.5, sigma_db=4.0, sigma_near_db=0.5, sigma_length_m=0.2, min_range_m=1e-3)
# a sweep that passes 5-10 cm from the source, readings drawn with HET's sigma_at
TRIAL = SyntheticTrialConfig(
    n_steps=60,
    sources_m=((0.16, 0.25, 0.30),),
    rssi_sigma_db=4.0,
    rssi_sigma_near_db=0.5,
    rssi_sigma_length_m=0.2,
)
CHI2_3_95 = 7.815


def test_reading_sigma_is_the_factor_sigma_at_arrival_rounded_up():
    const = dataclasses.replace(HET, sigma_near_db=0.0)
    p, lm = np.array([0.1, 0.0, 0.2]), np.array([0.13, 0.0, 0.2])
    assert reading_sigma_db(const, p, lm, 1e-4) == const.factor_sigma_db
    assert reading_sigma_db(const, p, None, 1e-4) == const.factor_sigma_db
    exact = HET.factor_sigma_at(0.03, 1e-4)
    s = reading_sigma_db(HET, p, lm, 1e-4)
    assert exact <= s < exact + SIGMA_STEP_DB
    assert s < reading_sigma_db(HET, p + [0.3, 0.0, 0.0], lm, 1e-4)  # near weighs more
    assert s < reading_sigma_db(HET, p, lm, 0.05)  # an uncertain landmark weighs less
    far = reading_sigma_db(HET, p, None, 0.0)
    assert HET.factor_sigma_db <= far < HET.factor_sigma_db + SIGMA_STEP_DB
    assert reading_sigma_db(HET, p, lm, math.inf) == far
    np.testing.assert_array_equal(
        reading_sigmas_db(HET, np.array([0.03, 1.0]), np.array([1e-4, math.inf])),
        [s, far],
    )


def test_ar1_with_a_near_sigma_is_refused():
    with pytest.raises(ConfigError, match="inflated"):
        EstimatorConfig(rssi=dataclasses.replace(HET, residual_model="ar1"))


def _obs(t: float, i: int, rssi: float, still_s: float = math.inf) -> Observation:
    return Observation(
        t_s=t, sensor_id=i, rssi=rssi, range_m=0.1, range_sigma_m=0.1, bout=False,
        value=1.0, warm=True, still_s=still_s,
    )  # fmt: skip


def _proposed(estimator_cls, model: RssiModel = HET):
    """An estimator with one landmark proposed at src (sigma 2 cm) after a first step, two
    sensors 0.3 m apart, and the next step, whose sensor 0 is 1 cm from the landmark."""
    mounts = (gtsam.Pose3(), gtsam.Pose3(gtsam.Rot3(), np.array([0.3, 0.0, 0.0])))
    cfg = EstimatorConfig(
        rssi=model,
        mounts=mounts,
        priors=dataclasses.replace(EstimatorConfig().priors, fk_trans_sigma_m=None,
                                   fk_rot_sigma_rad=None),
    )  # fmt: skip
    est = estimator_cls(cfg)
    src = np.array([0.2, 0.1, 0.2])
    pose0 = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.4]))
    est.add_step(Step(k=0, t_s=0.0, world_T_ee=pose0, odometry=None, observations=()))
    prop = LandmarkProposal(
        position_m=src, covariance_m2=np.eye(3) * 4e-4, strength_db=-10.0, strength_sigma_db=1.0
    )
    assert est.propose(prop) == 0
    pose1 = gtsam.Pose3(gtsam.Rot3(), src + [0.01, 0.0, 0.0])
    p = [pose1.compose(m).translation() for m in mounts]
    z = [HET.predict(float(np.linalg.norm(q - src)), -10.0) for q in p]
    odo = Odometry(0.0, 1.0, pose0.between(pose1), np.eye(6) * 1e-6)
    step1 = Step(
        k=1, t_s=1.0, world_T_ee=pose1, odometry=odo,
        observations=(_obs(1.0, 0, z[0]), _obs(1.0, 1, z[1])),
    )  # fmt: skip
    return est, step1, p


def test_isam2_weighs_each_reading_at_the_landmark_estimate_of_its_arrival():
    est, step1, p = _proposed(Isam2Estimator)
    lm = est.bank().best()
    var = float(np.trace(lm.covariance_m2))
    est.add_step(step1)
    slots = {r.i: r for r in est.window.pose_readings(1)}
    assert set(slots) == {0, 1}
    for i in (0, 1):
        assert slots[i].sigma_db == reading_sigma_db(HET, p[i], lm.position_m, var)
    assert slots[0].sigma_db < 0.6 * slots[1].sigma_db  # 1 cm from it vs 0.3 m
    # the pose's factor weighs each reading with its sigma: the error of the per-reading
    # factors with those noise models
    (pose_factor,) = [lf.factor for lf in est.window.live if getattr(lf.slot, "k", None) == 1]
    single = [est.graph.rssi_factor(1, r.j, r.i, r.rssi, r.sigma_db) for r in slots.values()]
    x = est.estimate()
    assert pose_factor.error(x) == pytest.approx(sum(f.error(x) for f in single), rel=1e-12)


def test_ekf_update_r_is_taken_at_the_prior_estimate():
    """The reading 1 cm from the landmark (along x) shrinks its x variance by far more than
    under the constant model, whose R is the far sigma's."""
    est, step1, _ = _proposed(EkfEstimator)
    const, step1_c, _ = _proposed(EkfEstimator, dataclasses.replace(HET, sigma_near_db=0.0))
    est.add_step(step1)
    const.add_step(step1_c)
    assert est.n_gated == const.n_gated == 0
    assert est.filters[0].P[0, 0] < 0.25 * const.filters[0].P[0, 0]


def _final(name: str, model_of, seeds: range):
    out = []
    for seed in seeds:
        tr = make_trial(TRIAL, np.random.default_rng(2000 + seed))
        kw = estimator_config_kwargs(TRIAL)
        kw["rssi"] = model_of(kw["rssi"])
        est = make_estimator(name, EstimatorConfig(**kw))
        for s in tr.steps:
            est.add_step(s)
        best = est.bank().best()
        assert best is not None
        e = best.position_m - tr.sources_m[0]
        out.append((float(e @ np.linalg.solve(best.covariance_m2, e)), best.sigma_m))
    return np.array(out)


def test_ekf_heteroscedastic_covariance_is_honest_and_tighter_than_constant():
    """15 synthetic trials with readings drawn at sigma_at: the final NEES mean lies in a loose
    band about 3 (chi-square(3); the 95 % band of the mean of 15 is [1.95, 4.35]) and the
    landmark is tighter than under the constant (far) sigma, which is conservative here."""
    het = _final("ekf", lambda m: m, range(15))
    const = _final("ekf", lambda m: dataclasses.replace(m, sigma_near_db=0.0), range(15))
    assert 1.6 < het[:, 0].mean() < 4.8, het[:, 0]
    assert np.mean(het[:, 0] < CHI2_3_95) >= 0.8, het[:, 0]
    assert const[:, 0].mean() < het[:, 0].mean()
    assert np.median(het[:, 1]) < 0.9 * np.median(const[:, 1])
    assert np.mean(het[:, 1] < const[:, 1]) >= 0.75


def test_batch_engines_reach_the_same_reweighted_optimum():
    """Both batch engines run the same reweighting rounds (weights at the last solution) to
    the same optimum and covariance; the rounds move it from the arrival weights' one."""
    tr = make_trial(TRIAL, np.random.default_rng(5))
    out = {}
    for engine in ("vectorized", "gtsam"):
        for rounds in (1, 3):
            cfg = EstimatorConfig(
                **estimator_config_kwargs(TRIAL),
                batch=BatchConfig(engine=engine, weight_rounds=rounds),
            )
            b = BatchEstimator(cfg)
            for s in tr.steps:
                b.add_step(s)
            out[engine, rounds] = b.bank().best()
    for rounds in (1, 3):
        v, g = out["vectorized", rounds], out["gtsam", rounds]
        np.testing.assert_allclose(v.position_m, g.position_m, atol=1e-5)
        np.testing.assert_allclose(v.covariance_m2, g.covariance_m2, rtol=1e-3, atol=1e-9)
    moved = np.linalg.norm(out["vectorized", 3].position_m - out["vectorized", 1].position_m)
    assert moved > 1e-3


def test_a_moving_reading_keeps_the_far_sigma():
    est, step1, p = _proposed(Isam2Estimator)
    lm = est.bank().best()
    var = float(np.trace(lm.covariance_m2))
    moving = tuple(dataclasses.replace(o, still_s=0.0) for o in step1.observations)
    est.add_step(dataclasses.replace(step1, observations=moving))
    slots = {r.i: r for r in est.window.pose_readings(1)}
    far = reading_sigma_db(HET, p[0], None, var)
    assert slots[0].sigma_db == pytest.approx(far)  # 1 cm from it, but the sensor moved
    assert slots[0].sigma_db > reading_sigma_db(HET, p[0], lm.position_m, var)
