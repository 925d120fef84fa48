"""The Estimator contract (oio_slam.estimation.Estimator), run against every implementation.

A subclass provides :meth:`EstimatorContract.make`, a fresh estimator for an EstimatorConfig.
The trial is the synthetic one of oio_slam.estimation.synthetic (no plume simulator), short.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import gtsam
import numpy as np
import pytest

from oio_slam.errors import MeasurementError
from oio_slam.estimation import Estimator, EstimatorConfig
from oio_slam.estimation.synthetic import (
    SyntheticTrial,
    SyntheticTrialConfig,
    estimator_config_kwargs,
    make_trial,
)
from oio_slam.types import LandmarkBank, Odometry

TRIAL = SyntheticTrialConfig(n_steps=40, rssi_sigma_db=1.0)
CONFIG = EstimatorConfig(**estimator_config_kwargs(TRIAL))
#: Observation fields whose NaN must be dropped (counted) or refused with MeasurementError
NAN_FIELDS = ("rssi", "range_m", "range_sigma_m")


@functools.cache
def _trial() -> SyntheticTrial:
    return make_trial(TRIAL, np.random.default_rng(11))


def _dropped(est) -> int:
    """Everything an estimator's counters say it dropped (0 when it keeps no counters)."""
    c = getattr(est, "counters", None)
    if c is None:
        return 0
    return c.n_bad_observations + c.n_bad_odometry + c.n_cold


def _assert_finite_bank(bank: LandmarkBank) -> None:
    for lm in bank.landmarks:
        assert np.all(np.isfinite(lm.position_m)), lm
        assert np.all(np.isfinite(lm.covariance_m2)), lm


class EstimatorContract:
    """Base class of the Estimator contract tests; subclasses name themselves ``Test...``."""

    def make(self, config: EstimatorConfig) -> Estimator:
        raise NotImplementedError("a contract subclass builds its estimator")

    #: False for an estimator that takes the FK poses and ignores Step.odometry
    uses_odometry = True

    @pytest.fixture
    def trial(self) -> SyntheticTrial:
        return _trial()

    @pytest.fixture
    def fed(self, trial):
        est = self.make(CONFIG)
        for s in trial.steps:
            est.add_step(s)
        return est

    def test_is_an_estimator(self):
        est = self.make(CONFIG)
        assert isinstance(est, Estimator)
        assert isinstance(est.name, str) and est.name

    def test_empty_estimator_has_an_empty_bank(self):
        bank = self.make(CONFIG).bank()
        assert isinstance(bank, LandmarkBank)
        assert bank.landmarks == () and bank.best() is None

    def test_steps_without_observations_give_an_empty_bank(self, trial):
        est = self.make(CONFIG)
        for s in trial.steps[:10]:
            est.add_step(dataclasses.replace(s, observations=()))
        bank = est.bank()
        assert bank.landmarks == ()
        assert math.isfinite(bank.t_s)

    def test_trial_gives_finite_ranked_landmarks(self, fed, trial):
        bank = fed.bank()
        assert bank.landmarks, f"{fed.name}: no landmark after {len(trial.steps)} steps"
        _assert_finite_bank(bank)
        lms = bank.landmarks
        assert [lm.rank for lm in lms] == list(range(len(lms)))
        for lm in lms:
            assert lm.position_m.shape == (3,) and lm.covariance_m2.shape == (3, 3)
            np.testing.assert_allclose(lm.covariance_m2, lm.covariance_m2.T, atol=1e-12)
            assert np.all(np.linalg.eigvalsh(lm.covariance_m2) > 0), lm.covariance_m2
        sigmas = [lm.sigma_m for lm in lms]
        assert sigmas == sorted(sigmas), f"rank 0 is the least uncertain: {sigmas}"
        err = float(np.linalg.norm(lms[0].position_m - trial.sources_m[0]))
        assert err < 0.15, f"{fed.name}: best landmark {err:.3f} m from the source"

    @pytest.mark.parametrize("field", NAN_FIELDS)
    def test_nan_observation_is_dropped_or_refused(self, trial, field):
        est = self.make(CONFIG)
        k_bad = 8
        for s in trial.steps[:20]:
            if s.k == k_bad:
                bad = dataclasses.replace(s.observations[0], **{field: math.nan})
                s = dataclasses.replace(s, observations=(bad, *s.observations[1:]))
                before = _dropped(est)
                try:
                    est.add_step(s)
                except MeasurementError as e:
                    assert field in str(e) or "nan" in str(e).lower(), e
                    return
                assert _dropped(est) == before + 1, f"{field}=NaN neither refused nor counted"
                continue
            est.add_step(s)
        _assert_finite_bank(est.bank())

    def test_nan_odometry_is_dropped_or_refused(self, trial):
        est = self.make(CONFIG)
        for s in trial.steps[:20]:
            if s.k == 8:
                o = s.odometry
                bad = Odometry(o.t0_s, o.t1_s, o.ee0_T_ee1, np.full((6, 6), math.nan))
                s = dataclasses.replace(s, odometry=bad)
                before = _dropped(est)
                try:
                    est.add_step(s)
                except MeasurementError:
                    return
                if self.uses_odometry:
                    assert _dropped(est) == before + 1, "NaN odometry neither refused nor counted"
                continue
            est.add_step(s)
        _assert_finite_bank(est.bank())

    def test_nan_pose_is_refused_or_survived(self, trial):
        est = self.make(CONFIG)
        for s in trial.steps[:20]:
            if s.k == 8:
                nan_pose = gtsam.Pose3(gtsam.Rot3(), np.array([math.nan, 0.0, 0.0]))
                s = dataclasses.replace(s, world_T_ee=nan_pose)
                try:
                    est.add_step(s)
                except MeasurementError:
                    return
                continue
            est.add_step(s)
        _assert_finite_bank(est.bank())
