"""The AR(1) residual model in the estimators: chain bookkeeping, consistency on data with a
known AR(1) residual, iSAM2 and the EKF on the same model, the switch in a trial TOML."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, L
from scipy.stats import chi2

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.estimation import EstimatorConfig, make_estimator
from oio_slam.estimation.ar1 import Ar1Chains, ChainEnd, ReadingClock
from oio_slam.estimation.synthetic import (
    SyntheticTrialConfig,
    estimator_config_kwargs,
    make_trial,
)
from oio_slam.estimation.window import ChunkRow, ChunkWindow, FactorSlot
from oio_slam.models.rssi import RssiModel

SRC = np.array([0.3, 0.05, 0.12])


def _model(phi: float, residual_model: str) -> RssiModel:
    return RssiModel(
        a_db=-10.0,
        n=1.5,
        sigma_db=2.0,
        correlation_readings=(1.0 + phi) / (1.0 - phi),
        residual_model=residual_model,
        min_range_m=1e-3,
        max_range_m=1e3,
    )


def test_reading_clock_counts_usable_readings_of_every_sensor():
    clock = ReadingClock()
    clock.add_step(5, (0, 1))
    clock.add_step(6, ())
    clock.add_step(7, (1,))
    assert [clock.n(5, 0), clock.n(5, 1), clock.n(7, 1)] == [0, 1, 2]
    with pytest.raises(MeasurementError):
        clock.n(6, 0)
    with pytest.raises(MeasurementError):
        clock.add_step(9, (0,))  # steps are consecutive


def test_chain_links_the_previous_reading_by_the_power_of_phi():
    m = _model(0.8, "ar1")
    chains = Ar1Chains(m)
    first = chains.link(3, 10)
    assert first.prev is None and first.coefficient == 0.0 and first.sigma_db == m.sigma_db
    end = ChainEnd(10, 4, 0, np.zeros(3), -12.0)
    chains.advance(3, end)
    lk = chains.link(3, 13)  # two readings in between (other landmarks, non-detections)
    assert lk.prev is end
    assert lk.coefficient == pytest.approx(0.8**3)
    assert lk.sigma_db == pytest.approx(2.0 * np.sqrt(1.0 - 0.8**6))
    assert chains.link(4, 13).prev is None  # chains are per landmark
    far = chains.link(3, 10 + 200)
    assert far.prev is None and far.sigma_db == m.sigma_db  # too far back: a new chain
    with pytest.raises(MeasurementError):
        chains.link(3, 10)


def _chunk_fit(seed: int, residual_model: str, phi: float = 0.8, m: int = 120):
    """(NEES, sigma [m]) of the source fitted from m readings with AR(1) noise (stationary
    2 dB) along a fixed sensor path, through the window's chunk factor and the chains."""
    rng = np.random.default_rng(seed)
    model = _model(phi, residual_model)
    cfg = EstimatorConfig(rssi=model)
    t = np.arange(m)
    pos = SRC + np.column_stack(
        [
            0.25 * np.cos(2 * np.pi * t / 60),
            0.25 * np.sin(2 * np.pi * t / 40),
            0.1 + 0.05 * np.sin(2 * np.pi * t / 25),
        ]
    )
    v = np.empty(m)
    v[0] = rng.normal(0.0, 2.0)
    for q in range(1, m):
        v[q] = phi * v[q - 1] + rng.normal(0.0, 2.0 * np.sqrt(1.0 - phi * phi))
    z = model.predict(np.linalg.norm(pos - SRC, axis=1)) + v
    chains = Ar1Chains(model)
    rows = []
    for q in range(m):
        link = chains.link(0, q) if model.ar1 else None
        chains.advance(0, ChainEnd(q, q, 0, pos[q], float(z[q])))
        rows.append(ChunkRow(pos[q], float(z[q]), link))
    g = gtsam.NonlinearFactorGraph()
    ChunkWindow(cfg, 10.0).extend_chunk(g, 0, rows)
    g.add(gtsam.PriorFactorPoint3(L(0), SRC, gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
    g.add(gtsam.PriorFactorVector(A(0), np.array([-10.0]), gtsam.noiseModel.Isotropic.Sigma(1, 10)))
    init = gtsam.Values()
    init.insert(L(0), SRC + np.array([0.05, -0.03, 0.02]))
    init.insert(A(0), np.array([-10.0]))
    est = gtsam.LevenbergMarquardtOptimizer(g, init).optimize()
    P = gtsam.Marginals(g, est).marginalCovariance(L(0))
    e = est.atPoint3(L(0)) - SRC
    return float(e @ np.linalg.solve(P, e)), float(np.sqrt(np.linalg.eigvalsh(P).max()))


def test_ar1_fit_is_consistent_and_tighter_than_inflated():
    """30 seeded fits of data whose residual is AR(1) (phi 0.8, tau 9 readings): the AR(1)
    model's mean NEES lies in the 95 % band of chi2(3 * 30) / 30, and its sigma is well below
    the inflated model's (which is honest only about a constant offset, so it is
    conservative here)."""
    ar1 = np.array([_chunk_fit(s, "ar1") for s in range(30)])
    inflated = np.array([_chunk_fit(s, "inflated") for s in range(30)])
    lo, hi = chi2.ppf(0.025, 90) / 30, chi2.ppf(0.975, 90) / 30
    assert lo <= ar1[:, 0].mean() <= hi, ar1[:, 0].mean()
    assert inflated[:, 0].mean() < lo  # the inflated model is conservative on this data
    assert np.median(ar1[:, 1]) < 0.75 * np.median(inflated[:, 1])


def _trial_config(phi: float, residual_model: str, sigma_db: float, n_steps: int):
    tc = SyntheticTrialConfig(n_steps=n_steps, rssi_sigma_db=sigma_db, rssi_ar1_phi=phi)
    kw = estimator_config_kwargs(tc)
    kw["rssi"] = dataclasses.replace(
        kw["rssi"], correlation_readings=(1.0 + phi) / (1.0 - phi), residual_model=residual_model
    )
    return tc, EstimatorConfig(**kw)


def _best(name: str, steps, cfg: EstimatorConfig):
    est = make_estimator(name, cfg)
    for s in steps:
        est.add_step(s)
    best = est.bank().best()
    assert best is not None
    return est, best


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_isam2_and_ekf_agree_under_ar1_and_are_tighter_than_inflated(seed):
    """A 40-step synthetic trial (two sensors, AR(1) noise phi 0.6 along the reading stream,
    0.5 dB): iSAM2 (with its window's chunks) and the EKF run the same model, so their best
    landmarks agree within 1.5 sigma (the EKF linearises once per reading and takes the FK
    poses as exact; under the inflated model they differ as much) and their sigmas within
    20 %; both are tighter than under the inflated model."""
    tc, cfg = _trial_config(0.6, "ar1", 0.5, 40)
    tr = make_trial(tc, np.random.default_rng(seed))
    isam, b_isam = _best("isam2", tr.steps, cfg)
    _, b_ekf = _best("ekf", tr.steps, cfg)
    assert isam.n_frozen_poses > 0  # the chunk factors took part
    d = np.linalg.norm(b_isam.position_m - b_ekf.position_m)
    assert d < 1.5 * max(b_isam.sigma_m, b_ekf.sigma_m), d
    assert b_ekf.sigma_m == pytest.approx(b_isam.sigma_m, rel=0.2)
    _, cfg_inf = _trial_config(0.6, "inflated", 0.5, 40)
    _, b_inf = _best("isam2", tr.steps, cfg_inf)
    assert b_isam.sigma_m < 0.95 * b_inf.sigma_m


def test_graph_chains_a_landmark_over_both_sensors():
    """Detected readings of one landmark form one chain across the sensors: each link points
    at the landmark's previous reading and carries phi^gap."""
    tc, cfg = _trial_config(0.6, "ar1", 0.5, 25)
    tr = make_trial(tc, np.random.default_rng(0))
    est = make_estimator("isam2", cfg)
    for s in tr.steps:
        est.add_step(s)
    slots = [lf.slot for lf in est.window.live if isinstance(lf.slot, FactorSlot)]
    links = [s for s in slots if s.link is not None and s.link.prev is not None]
    assert links, "no chained readings"
    phi = cfg.rssi.ar1_phi
    clock = est.graph.clock
    sensors = set()
    for s in links:
        gap = clock.n(s.k, s.i) - s.link.prev.n
        assert gap >= 1
        assert s.link.coefficient == pytest.approx(phi**gap)
        sensors.add((s.i, s.link.prev.i))
    assert (0, 1) in sensors and (1, 0) in sensors  # links cross the sensors


def test_batch_refuses_ar1_with_a_clear_error():
    _, cfg = _trial_config(0.6, "ar1", 0.5, 5)
    with pytest.raises(ConfigError, match="inflated"):
        make_estimator("batch", cfg)


def test_residual_model_is_switched_in_a_trial_toml(tmp_path):
    from oio_slam.app.pipeline import build_arm_model, build_pipeline, load_trial_config

    path = tmp_path / "trial.toml"
    path.write_text('[trial]\nalgo = "ekf"\n\n[estimator.rssi]\nresidual_model = "ar1"\n')
    cfg = load_trial_config(path)
    pipe = build_pipeline(cfg, build_arm_model(cfg), with_policy=False)
    assert pipe.estimator is not None
    assert pipe.estimator.config.rssi.ar1
    # the rest of the calibrated model is kept
    assert pipe.estimator.config.rssi.a_db == pipe.range_model.a_db
    path.write_text('[estimator.rssi]\nresidual_model = "ar2"\n')
    with pytest.raises(ConfigError, match="residual_model"):
        load_trial_config(path)
