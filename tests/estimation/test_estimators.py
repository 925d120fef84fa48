"""Contract tests run against every estimator, plus bad-input handling."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.estimation import ESTIMATORS, Estimator, Isam2Config, make_estimator
from oio_slam.types import LandmarkBank, Odometry


@pytest.fixture(scope="module", params=ESTIMATORS)
def fed(request, trial, est_cfg):
    est = make_estimator(request.param, est_cfg)
    for s in trial.steps:
        est.add_step(s)
    return est


def test_protocol(fed):
    assert isinstance(fed, Estimator)
    assert fed.name in ESTIMATORS


def test_best_landmark_finds_the_source(fed, trial):
    bank = fed.bank()
    assert isinstance(bank, LandmarkBank)
    best = bank.best()
    assert best is not None
    err = float(np.linalg.norm(best.position_m - trial.sources_m[0]))
    assert err < 0.12, f"{fed.name}: error {err:.3f} m"
    if fed.name != "ekf":  # the reference EKF is overconfident (its NEES is reported, not hidden)
        assert err < 4.0 * best.sigma_m + 0.01
    assert best.n_observations > 20
    assert abs(best.source_strength - (-10.0)) < 3.0
    if fed.name in ("isam2", "ekf"):  # the strength's marginal sigma comes with it
        assert 0.0 < best.strength_sigma_db < 3.0
    if fed.name == "isam2":  # (the EKF's, like its position covariance, is overconfident)
        assert abs(best.source_strength - (-10.0)) < 5.0 * best.strength_sigma_db + 0.5


def test_bank_is_ranked(fed):
    lms = fed.bank().landmarks
    assert [lm.rank for lm in lms] == list(range(len(lms)))
    for lm in lms:
        assert lm.covariance_m2.shape == (3, 3)
        np.testing.assert_allclose(lm.covariance_m2, lm.covariance_m2.T, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(lm.covariance_m2) > 0)


def test_empty_estimator_has_empty_bank():
    for name in ESTIMATORS:
        assert make_estimator(name).bank().best() is None


def test_unknown_name_and_bad_config():
    with pytest.raises(ConfigError):
        make_estimator("ukf")
    with pytest.raises(ConfigError):
        make_estimator("isam2", {"rssi": {"sigma_db": -1.0}})


@pytest.mark.parametrize("name", ESTIMATORS)
def test_bad_observations_are_counted_not_fatal(name, trial, est_cfg):
    est = make_estimator(name, est_cfg)
    bad_kinds = 0
    for s in trial.steps[:40]:
        obs = list(s.observations)
        o = obs[0]
        if s.k == 5:
            obs += [
                dataclasses.replace(o, rssi=math.nan),
                dataclasses.replace(o, range_m=0.0),
                dataclasses.replace(o, range_m=-1.0),
                dataclasses.replace(o, sensor_id=7),
                dataclasses.replace(o, t_s=math.nan),
                dataclasses.replace(o, value=math.nan),
                dataclasses.replace(o, value=math.inf),
                dataclasses.replace(o, range_sigma_m=math.inf),
            ]
            bad_kinds = 8
        if s.k == 6:
            obs = [dataclasses.replace(x, warm=False) for x in obs]
        est.add_step(dataclasses.replace(s, observations=tuple(obs)))
    c = est.counters
    assert c.n_bad_observations == bad_kinds
    assert c.n_cold == 2
    assert est.bank().best() is not None


def test_usable_observations_counts_and_logs_each_non_finite_field(trial, caplog):
    from oio_slam.estimation.common import InputCounters, usable_observations

    s = trial.steps[10]
    o = s.observations[0]
    bad = [
        dataclasses.replace(o, **{name: v})
        for name in ("t_s", "value", "rssi", "range_m", "range_sigma_m")
        for v in (math.nan, math.inf, -math.inf)
    ]
    c = InputCounters()
    with caplog.at_level("WARNING", logger="oio_slam.estimation.common"):
        out = usable_observations(dataclasses.replace(s, observations=(o, *bad)), 2, c)
    assert out == [o]
    assert c.n_observations == 1 + len(bad) and c.n_bad_observations == len(bad)
    assert len(caplog.records) == len(bad)
    assert "t_s is nan" in caplog.records[0].getMessage()


@pytest.mark.parametrize("name", ["isam2", "batch"])
def test_non_pd_odometry_is_dropped_and_counted(name, trial, est_cfg):
    est = make_estimator(name, est_cfg)
    for s in trial.steps[:30]:
        if s.k == 10:
            bad = Odometry(s.odometry.t0_s, s.odometry.t1_s, s.odometry.ee0_T_ee1, -np.eye(6))
            s = dataclasses.replace(s, odometry=bad)
        est.add_step(s)
    assert est.counters.n_bad_odometry == 1
    est.bank()


@pytest.mark.parametrize("name", ESTIMATORS)
def test_time_must_advance(name, trial, est_cfg):
    est = make_estimator(name, est_cfg)
    est.add_step(trial.steps[0])
    with pytest.raises(MeasurementError):
        est.add_step(dataclasses.replace(trial.steps[1], t_s=trial.steps[0].t_s))
    with pytest.raises(MeasurementError):
        est.add_step(trial.steps[2])  # k jumps from 0 to 2


def test_batch_agrees_with_online(trial, est_cfg):
    on = make_estimator("isam2", est_cfg)
    ba = make_estimator("batch", est_cfg)
    for s in trial.steps:
        on.add_step(s)
        ba.add_step(s)
    b_on, b_ba = on.bank().best(), ba.bank().best()
    assert b_on.j == b_ba.j
    d = float(np.linalg.norm(b_on.position_m - b_ba.position_m))
    assert d < 0.5 * b_ba.sigma_m, f"online and batch differ by {d:.4f} m"
    assert abs(b_on.sigma_m - b_ba.sigma_m) < 0.3 * b_ba.sigma_m
    assert ba.result is not None and ba.result.error_final <= ba.result.error_initial


def test_full_isam2_window_inf_agrees_with_batch(trial, est_cfg):
    full = make_estimator(
        "isam2",
        dataclasses.replace(est_cfg, isam2=dataclasses.replace(est_cfg.isam2, window_s=math.inf)),
    )
    ba = make_estimator("batch", est_cfg)
    for s in trial.steps:
        full.add_step(s)
        ba.add_step(s)
    d = float(np.linalg.norm(full.bank().best().position_m - ba.bank().best().position_m))
    assert d < 0.5 * ba.bank().best().sigma_m


def test_isam2_recovers_from_a_gtsam_failure(trial, est_cfg, caplog):
    from oio_slam.estimation import Isam2Estimator

    class Flaky(Isam2Estimator):
        fail_at = 25
        calls = 0

        def _smoother_update(self, graph, values, stamps, remove=None):
            Flaky.calls += 1
            if Flaky.calls == self.fail_at:
                raise RuntimeError(
                    f"Indeterminant linear system detected while working near variable "
                    f"{gtsam.symbol('l', 0)} (Symbol: l0)."
                )
            super()._smoother_update(graph, values, stamps, remove)

    est = Flaky(est_cfg)
    for s in trial.steps:
        est.add_step(s)
    assert est.counters.n_failures == 1
    assert any("l0" in r.getMessage() for r in caplog.records)
    ref = make_estimator("isam2", est_cfg)
    for s in trial.steps:
        ref.add_step(s)
    d = float(np.linalg.norm(est.bank().best().position_m - ref.bank().best().position_m))
    assert d < 0.05


@pytest.mark.parametrize("name", ["isam2", "batch"])
def test_path_loss_exponent_is_learnt(name, trial_cfg, est_cfg):
    from oio_slam.estimation.synthetic import make_trial
    from oio_slam.factors.keys import N_KEY

    cfg = dataclasses.replace(
        est_cfg,
        rssi=dataclasses.replace(est_cfg.rssi, n=1.2),  # truth: 1.5
        isam2=dataclasses.replace(est_cfg.isam2, estimate_n=True),
    )
    for seed in range(3):
        tr = make_trial(trial_cfg, np.random.default_rng(seed))
        est = make_estimator(name, cfg)
        for s in tr.steps:
            est.add_step(s)
        est.bank()
        values = est.estimate() if name == "isam2" else est.result.values
        n_hat = float(values.atVector(N_KEY)[0])
        assert abs(n_hat - 1.5) < 0.2, n_hat


@pytest.mark.parametrize("name", ESTIMATORS)
def test_estimators_run_with_a_near_field(name, trial, est_cfg):
    est = make_estimator(
        name,
        dataclasses.replace(est_cfg, rssi=dataclasses.replace(est_cfg.rssi, near_field_m=0.02)),
    )
    for s in trial.steps:
        est.add_step(s)
    best = est.bank().best()
    assert best is not None
    assert np.linalg.norm(best.position_m - trial.sources_m[0]) < 0.12


def test_dogleg_isam2_agrees_with_batch(trial, est_cfg):
    """The trust-region step (the trials' choice, the default) converges to the same landmark
    as LM."""
    dl = make_estimator(
        "isam2", dataclasses.replace(est_cfg, isam2=Isam2Config(optimizer="dogleg"))
    )
    ba = make_estimator("batch", est_cfg)
    for s in trial.steps:
        dl.add_step(s)
        ba.add_step(s)
    b_dl, b_ba = dl.bank().best(), ba.bank().best()
    assert float(np.linalg.norm(b_dl.position_m - b_ba.position_m)) < 0.5 * b_ba.sigma_m
    assert abs(b_dl.sigma_m - b_ba.sigma_m) < 0.3 * b_ba.sigma_m
    with pytest.raises(ConfigError):
        Isam2Config(optimizer="newton")
    with pytest.raises(ConfigError):
        Isam2Config(dogleg_initial_delta=0.0)
