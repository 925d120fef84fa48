"""The EKF's re-weighting of settled readings (EkfConfig.reweight_settled): off by default; a
settled reading taken at the sigma of an uncertain landmark is weighed again once the landmark
is known better, by exactly the information the smaller sigma adds."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError
from oio_slam.estimation import EstimatorConfig, make_estimator
from oio_slam.estimation.common import reading_sigma_db
from oio_slam.estimation.config import EkfConfig
from oio_slam.estimation.ekf import EkfEstimator
from oio_slam.estimation.synthetic import SyntheticTrialConfig, estimator_config_kwargs, make_trial
from oio_slam.models.rssi import RssiModel
from oio_slam.types import LandmarkProposal, Observation, Step

HET = RssiModel(n=1.5, sigma_db=4.0, sigma_near_db=0.5, sigma_length_m=0.2, min_range_m=1e-3)
SRC = np.array([0.2, 0.1, 0.2])


def test_off_by_default_and_validated():
    assert EkfConfig().reweight_settled is False
    with pytest.raises(ConfigError, match="reweight_settled"):
        EkfConfig(reweight_settled="yes")
    with pytest.raises(ConfigError, match="reweight_move_m"):
        EkfConfig(reweight_move_m=0.0)


def _estimator(reweight: bool, model: RssiModel = HET) -> EkfEstimator:
    """An EKF with one landmark proposed at SRC with sigma 10 cm (one sensor at the
    fingertip)."""
    cfg = EstimatorConfig(
        rssi=model,
        mounts=(gtsam.Pose3(),),
        priors=dataclasses.replace(
            EstimatorConfig().priors, fk_trans_sigma_m=None, fk_rot_sigma_rad=None
        ),
        ekf=EkfConfig(reweight_settled=reweight),
    )
    est = EkfEstimator(cfg)
    pose0 = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.4]))
    est.add_step(Step(k=0, t_s=0.0, world_T_ee=pose0, odometry=None, observations=()))
    prop = LandmarkProposal(
        position_m=SRC, covariance_m2=np.eye(3) * 0.1**2, strength_db=-10.0, strength_sigma_db=1.0
    )
    assert est.propose(prop) == 0
    return est


def _step(k: int, p: np.ndarray, still_s: float) -> Step:
    z = float(HET.predict(float(np.linalg.norm(p - SRC)), -10.0))
    obs = Observation(float(k), 0, z, 0.1, 0.1, False, 1.0, True, still_s)
    return Step(
        k=k,
        t_s=float(k),
        world_T_ee=gtsam.Pose3(gtsam.Rot3(), p),
        odometry=None,
        observations=(obs,),
    )


def test_a_settled_reading_is_weighed_again_by_exactly_the_information_it_lacked():
    est = _estimator(True)
    near = SRC + [0.02, 0.0, 0.0]
    est.add_step(_step(1, near, still_s=10.0))
    (kept,) = est._settled[0].readings
    f = est.filters[0]
    s_old = kept.sigma_db
    # the sigma of its arrival, on a landmark known to 10 cm: close to the far one
    assert s_old == reading_sigma_db(HET, near, SRC, 3 * 0.1**2, 10.0) > 0.7 * 4.0
    # the landmark becomes known to 1 cm (as other readings would make it)
    f.P[:3, :3] = np.eye(3) * 0.01**2
    info_before = np.linalg.inv(f.P)
    x = f.x.copy()
    s_new = reading_sigma_db(HET, near, x[:3], float(np.trace(f.P[:3, :3])), 10.0)
    _, H = f.h(near, HET)
    gate = 3.0 * est.config.robust.association_gate_sigma
    est._reweigh(gate)
    assert est.n_reweighted == 1 and kept.sigma_db == s_new < 0.5 * 4.0
    added = np.linalg.inv(f.P) - info_before
    want = H.T @ H * (1.0 / s_new**2 - 1.0 / s_old**2)
    np.testing.assert_allclose(added, want, rtol=1e-6, atol=1e-6 * np.abs(want).max())
    # nothing moved since: the next step does not weigh it again
    est._reweigh(gate)
    assert est.n_reweighted == 1


def test_moving_readings_and_the_switch_off_keep_the_sigma_of_arrival():
    near = SRC + [0.02, 0.0, 0.0]
    moving = _estimator(True)
    moving.add_step(_step(1, near, still_s=0.0))
    assert 0 not in moving._settled
    off, on = _estimator(False), _estimator(True)
    for est in (off, on):
        est.add_step(_step(1, near, still_s=10.0))
    assert not off._settled and on._settled[0].readings
    np.testing.assert_array_equal(off.filters[0].P, on.filters[0].P)  # no move yet: same
    # a constant-sigma model keeps nothing to re-weigh
    const = _estimator(True, dataclasses.replace(HET, sigma_near_db=0.0))
    const.add_step(_step(1, near, still_s=10.0))
    assert not const._settled


TRIAL = SyntheticTrialConfig(
    n_steps=60,
    sources_m=((0.16, 0.25, 0.30),),
    rssi_sigma_db=4.0,
    rssi_sigma_near_db=0.5,
    rssi_sigma_length_m=0.2,
)


def test_reweighting_on_synthetic_trials_tightens_the_landmark_and_stays_honest():
    """6 synthetic trials drawn from the model (every reading settled): re-weighting
    tightens the final landmark, and its NEES mean stays in a loose band about 3 (the 95 %
    band of the mean of 6 chi-square(3) is about [1.2, 5.2])."""
    out = {}
    for reweight in (False, True):
        rows = []
        for seed in range(6):
            tr = make_trial(TRIAL, np.random.default_rng(2000 + seed))
            kw = estimator_config_kwargs(TRIAL)
            kw["ekf"] = EkfConfig(reweight_settled=reweight)
            est = make_estimator("ekf", EstimatorConfig(**kw))
            for s in tr.steps:
                est.add_step(s)
            best = est.bank().best()
            e = best.position_m - tr.sources_m[0]
            rows.append((float(e @ np.linalg.solve(best.covariance_m2, e)), best.sigma_m))
        out[reweight] = np.array(rows)
    on, off = out[True], out[False]
    assert 1.2 < on[:, 0].mean() < 5.2, on[:, 0]
    assert np.median(on[:, 1]) < np.median(off[:, 1])
    assert math.isfinite(on[:, 1].max())
