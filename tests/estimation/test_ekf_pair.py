"""The EKF's pair observation ([estimator.pair] mode = "pair"): on readings drawn from the
pair model (a common-mode fluctuation shared by both sensors, a small difference, a per-trial
difference offset) the pair update is consistent and the two readings taken independently
are not; the estimator takes an action's pair as one update; the configuration is checked."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from oio_slam.config import TrialConfig
from oio_slam.errors import ConfigError
from oio_slam.estimation import EstimatorConfig, PairConfig, make_estimator
from oio_slam.estimation.config import EkfConfig, Isam2Config
from oio_slam.estimation.ekf import EkfEstimator, _LandmarkEkf
from oio_slam.estimation.isam2 import Isam2Estimator
from oio_slam.estimation.synthetic import (
    SyntheticTrialConfig,
    estimator_config_kwargs,
    make_trial,
)
from oio_slam.models.pair import PairModel, PairNoise
from oio_slam.models.rssi import RssiModel

MODEL = RssiModel(a_db=-13.0, n=1.9, sigma_db=4.0, min_range_m=1e-3, max_range_m=1e3)
NOISE = PairNoise(common_sigma_db=6.0, difference_sigma_db=0.6, difference_offset_sigma_db=0.5)
SOURCE = np.array([0.30, 0.05, 0.12])
A_TRUE = -13.0
#: the median of a chi-square with 4 degrees of freedom
CHI2_4_MEDIAN = 3.357


def _draw(rng, noise: PairNoise, sensors: np.ndarray, b: float) -> tuple[float, float]:
    """Two simultaneous readings from the pair model: z_i = h_i + A + m +- (e + b) / 2."""
    h = [MODEL.predict(float(np.linalg.norm(SOURCE - s)), A_TRUE) for s in sensors]
    m = rng.normal(0.0, noise.common_factor_sigma_db)
    e = rng.normal(0.0, noise.difference_factor_sigma_db) + b
    return h[0] + m + 0.5 * e, h[1] + m - 0.5 * e


def _pair_at(rng) -> np.ndarray:
    """A fingertip pair (2, 3) 3 cm apart, 10-30 cm from the source in a random direction."""
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    c = SOURCE + rng.uniform(0.10, 0.30) * u
    v = rng.normal(size=3)
    v -= (v @ u) * u
    v /= np.linalg.norm(v)
    return np.array([c - 0.015 * v, c + 0.015 * v])


def _nees(pair: bool, iterations: int = 5, n_trials: int = 100, n_actions: int = 100):
    """NEES of [source position, A] of n_trials filters started at the truth plus a draw from
    their prior (5 cm, 3 dB), each taking n_actions pairs drawn from the pair model: as one
    pair update (pair, with the offset state) or as two independent readings at the
    marginal sigma of one."""
    rng = np.random.default_rng(0)
    pm = PairModel(MODEL, NOISE)
    sigma_one = math.sqrt(NOISE.reading_covariance[0] + 0.25 * NOISE.difference_offset_sigma_db**2)
    P0 = np.diag([0.05**2] * 3 + [3.0**2])
    out = []
    for _ in range(n_trials):
        x0 = np.concatenate([SOURCE, [A_TRUE]]) + rng.multivariate_normal(np.zeros(4), P0)
        b = rng.normal(0.0, NOISE.difference_offset_sigma_db)
        if pair:
            P = np.zeros((5, 5))
            P[:4, :4] = P0
            P[4, 4] = NOISE.difference_offset_sigma_db**2
            f = _LandmarkEkf(np.concatenate([x0, [0.0]]), P)
        else:
            f = _LandmarkEkf(x0, P0)
        for _k in range(n_actions):
            sensors = _pair_at(rng)
            z0, z1 = _draw(rng, NOISE, sensors, b)
            if pair:
                assert f.update_pair(z0, z1, sensors, pm, 1e3, iterations)
            else:
                f.update(z0, sensors[0], MODEL, sigma_one**2, gate=1e3)
                f.update(z1, sensors[1], MODEL, sigma_one**2, gate=1e3)
        err = f.x[:4] - np.concatenate([SOURCE, [A_TRUE]])
        out.append(float(err @ np.linalg.solve(f.P[:4, :4], err)))
    return np.array(out)


def test_pair_update_is_consistent_and_independent_readings_are_overconfident():
    pair, independent = _nees(True), _nees(False)
    # the median of 100 draws of a chi-square(4) lies within about +-0.5 of 3.36
    assert CHI2_4_MEDIAN - 0.7 < np.median(pair) < CHI2_4_MEDIAN + 1.5, np.median(pair)
    assert np.median(independent) > 2.0 * CHI2_4_MEDIAN, np.median(independent)
    # a few filters of the iterated update still settle on a wrong point (chi-square(4) > 20
    # has probability 5e-4)
    assert np.count_nonzero(pair > 20.0) <= 8


def test_one_linearisation_of_the_pair_overshoots():
    # the reason for the iterated update: with one linearisation some filters diverge
    one, iterated = _nees(True, iterations=1, n_trials=40), _nees(True, n_trials=40)
    assert np.mean(one) > 5.0 * np.mean(iterated)


def test_pair_update_without_an_offset_keeps_four_states_and_matches_the_rows():
    noise = dataclasses.replace(NOISE, difference_offset_sigma_db=0.0)
    pm = PairModel(MODEL, noise)
    sensors = _pair_at(np.random.default_rng(1))
    x0 = np.concatenate([SOURCE + 0.01, [A_TRUE + 1.0]])
    P0 = np.diag([0.03**2] * 3 + [9.0])
    f = _LandmarkEkf(x0, P0)
    assert f.update_pair(-20.0, -21.0, sensors, pm, gate=1e3)
    # the same update as two scalar updates of the (independent) rows at the prior's Jacobian
    pp = pm.predict(x0[:3], sensors, x0[3])
    H = np.hstack([pp.d_source, pp.d_a[:, None]])
    R = np.diag(noise.row_sigmas_db**2)
    S = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(S)
    np.testing.assert_allclose(
        f.x, x0 + K @ (pm.observe(-20.0, -21.0) - pp.pred_db), rtol=1e-12, atol=1e-12
    )
    np.testing.assert_allclose(f.P, P0 - K @ S @ K.T, atol=1e-12)
    assert not f.update_pair(60.0, -21.0, sensors, pm, gate=3.0)


def _pair_trial(seed: int, noise: PairNoise, n_steps: int = 120):
    """A synthetic sweep with both sensors read every step, its readings redrawn from the pair
    model about the true poses (a common mode and a small difference, no offset)."""
    cfg = SyntheticTrialConfig(n_steps=n_steps, rssi_sigma_db=1.0)
    trial = make_trial(cfg, np.random.default_rng(seed))
    model = estimator_config_kwargs(cfg)["rssi"]
    rng = np.random.default_rng(seed + 1000)
    src = np.asarray(cfg.sources_m[0])
    steps = []
    for step, pose in zip(trial.steps, trial.true_world_T_ee, strict=True):
        m = rng.normal(0.0, noise.common_factor_sigma_db)
        e = rng.normal(0.0, noise.difference_factor_sigma_db)
        obs = []
        for o, sign in zip(step.observations, (0.5, -0.5), strict=True):
            p = pose.compose(gtsam.Pose3(gtsam.Rot3(), np.array(cfg.ee_T_sensor[o.sensor_id])))
            h = model.predict(float(np.linalg.norm(src - p.translation())), cfg.strengths_db[0])
            obs.append(dataclasses.replace(o, rssi=h + m + sign * e))
        steps.append(dataclasses.replace(step, observations=tuple(obs)))
    return cfg, steps, src


def test_estimator_takes_each_action_as_one_pair_and_is_less_overconfident():
    noise = PairNoise(common_sigma_db=2.0, difference_sigma_db=0.3)
    nees = {"off": [], "pair": []}
    for seed in range(6):
        cfg, steps, src = _pair_trial(seed, noise)
        kw = estimator_config_kwargs(cfg)
        # each reading's marginal sigma: what an independent-readings model would calibrate
        kw["rssi"] = dataclasses.replace(
            kw["rssi"], sigma_db=math.sqrt(noise.reading_covariance[0])
        )
        for mode in ("off", "pair"):
            est = EkfEstimator(EstimatorConfig(**kw, pair=PairConfig(mode=mode, noise=noise)))
            for s in steps:
                est.add_step(s)
            best = est.bank().best()
            assert best is not None
            err = best.position_m - src
            nees[mode].append(float(err @ np.linalg.solve(best.covariance_m2, err)))
            if mode == "pair":
                assert est.n_pair_updates > 50
            else:
                assert est.n_pair_updates == 0
    assert np.mean(nees["pair"]) < np.mean(nees["off"]), nees


def test_isam2_takes_pair_factors_and_its_window_matches_the_full_smoother():
    """The graph's pair factors, frozen into pair chunks in the window, against the full
    smoother (no window: every pair factor on its pose) on the same readings."""
    noise = PairNoise(common_sigma_db=2.0, difference_sigma_db=0.3, difference_offset_sigma_db=0.2)
    cfg, steps, src = _pair_trial(0, noise)
    kw = estimator_config_kwargs(cfg)
    kw["rssi"] = dataclasses.replace(kw["rssi"], sigma_db=math.sqrt(noise.reading_covariance[0]))
    pair = PairConfig(mode="pair", noise=noise)
    out = {}
    for window_s in (10.0, math.inf):
        isam = kw["isam2"]
        est = Isam2Estimator(
            EstimatorConfig(
                **{**kw, "isam2": dataclasses.replace(isam, window_s=window_s)}, pair=pair
            )
        )
        for s in steps:
            est.add_step(s)
        assert est.graph.n_pair_factors > 50
        assert est.counters.n_failures == 0
        best = est.bank().best()
        assert best is not None
        out[window_s] = best
        if math.isfinite(window_s):
            assert est.window.n_frozen_poses > 50 and est.window._pair_chunks
    assert np.linalg.norm(out[10.0].position_m - src) < 0.08
    np.testing.assert_allclose(out[10.0].position_m, out[math.inf].position_m, atol=0.01)
    np.testing.assert_allclose(out[10.0].sigma_m, out[math.inf].sigma_m, rtol=0.2)


def test_default_config_has_the_pair_off():
    cfg = EstimatorConfig()
    assert cfg.pair.mode == "off" and cfg.pair.noise is None
    assert EkfEstimator(cfg).pair is None


def test_config_from_toml_and_validation():
    text = """
[estimator.pair]
mode = "pair"
[estimator.pair.noise]
common_sigma_db = 10.3
common_correlation_readings = 6.6
difference_sigma_db = 2.16
difference_correlation_readings = 4.3
"""
    cfg = EstimatorConfig.from_toml(text)
    assert cfg.pair.on and cfg.pair.noise is not None
    assert cfg.pair.noise.difference_sigma_db == 2.16
    with pytest.raises(ConfigError, match="needs the pair's noise"):
        PairConfig(mode="pair")
    with pytest.raises(ConfigError, match="pair.mode"):
        PairConfig(mode="both")
    with pytest.raises(ConfigError, match="different channels"):
        PairConfig(sensors=(1, 1))
    on = PairConfig(mode="pair", noise=NOISE)
    with pytest.raises(ConfigError, match="inflated"):
        EstimatorConfig(rssi=RssiModel(residual_model="ar1"), pair=on)
    with pytest.raises(ConfigError, match="measurement = 'one'"):
        EstimatorConfig(ekf=EkfConfig(measurement="sum"), pair=on)
    with pytest.raises(ConfigError, match="isam2.measurement = 'one'"):
        EstimatorConfig(isam2=Isam2Config(measurement="sum"), pair=on)
    with pytest.raises(ConfigError, match="isotropic"):
        EstimatorConfig(rssi=RssiModel(drift_per_m=(1.0, 0.0, 0.0)), pair=on)
    with pytest.raises(ConfigError, match="mount"):
        EstimatorConfig(pair=PairConfig(mode="pair", noise=NOISE, sensors=(0, 2)))
    with pytest.raises(ConfigError, match="batch"):
        make_estimator("batch", EstimatorConfig(pair=on))
    with pytest.raises(ConfigError, match="estimate_n"):
        EstimatorConfig(isam2=Isam2Config(estimate_n=True), pair=on)
    with pytest.raises(ConfigError, match="iterations"):
        PairConfig(mode="pair", noise=NOISE, iterations=0)
    assert isinstance(make_estimator("ekf", EstimatorConfig(pair=on)), EkfEstimator)
    assert isinstance(make_estimator("isam2", EstimatorConfig(pair=on)), Isam2Estimator)


def test_a_trial_with_the_pair_needs_a_nose_that_reads_both_sensors():
    from oio_slam.app.trial import check_pair_nose

    cfg = TrialConfig(estimator={"pair": {"mode": "pair"}})
    with pytest.raises(ConfigError, match="read_mode"):
        check_pair_nose(cfg, "alternate")
    check_pair_nose(cfg, "all")
    check_pair_nose(TrialConfig(), "alternate")


def test_paired_readings_and_entries_follow_the_pair_rule():
    from oio_slam.estimation.common import paired_entries, paired_readings
    from oio_slam.estimation.landmarks import PoolEntry
    from oio_slam.types import Observation

    model = RssiModel(detect_ppm=10**-0.5 - 0.01)  # detection level -5 dB
    pm = PairModel(model, NOISE)

    def obs(i, z):
        return Observation(
            t_s=0.0, sensor_id=i, rssi=z, range_m=0.1, range_sigma_m=0.1, bout=False, value=1.0
        )

    assert paired_readings([obs(1, 0.0), obs(0, 1.0)], (0, 1), pm) == ((1, 0), True)
    assert paired_readings([obs(0, 0.0), obs(1, -9.0)], (0, 1), pm) == (None, True)
    assert paired_readings([obs(0, 0.0)], (0, 1), pm) == (None, True)
    assert paired_readings([obs(2, 0.0)], (0, 1), pm) == (None, False)

    def entry(k, i, z):
        return PoolEntry(k, float(k), i, np.full(3, 0.1 * k), z, 0.1, 0.1)

    entries = [entry(0, 0, 1.0), entry(0, 1, 2.0), entry(1, 1, 1.0), entry(2, 1, 0.0),
               entry(2, 0, 3.0), entry(3, 0, -9.0), entry(3, 1, 0.0)]  # fmt: skip
    pairs, rest = paired_entries(entries, (0, 1), pm)
    assert [(a.k, a.i, b.k, b.i) for a, b in pairs] == [(0, 0, 0, 1), (2, 0, 2, 1)]
    assert [(e.k, e.i) for e in rest] == [(1, 1), (3, 0), (3, 1)]


def test_the_example_trial_file_loads_with_the_pair_on():
    from pathlib import Path

    from oio_slam.app.pipeline import load_trial_config
    from oio_slam.config import override

    path = Path(__file__).resolve().parents[2] / "examples/ablations/pair-stillair-mox.toml"
    cfg = load_trial_config(path)
    assert cfg.nose["read_mode"] == "all"
    est = override(EstimatorConfig(), cfg.estimator, "estimator")
    assert est.pair.on and est.pair.noise is not None
    assert est.pair.noise.difference_offset_sigma_db > 0.0
