from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.estimation.ekf import EkfEstimator, _LandmarkEkf
from oio_slam.estimation.synthetic import SyntheticTrialConfig, make_trial
from oio_slam.models.rssi import RssiModel


def _m(n: float = 1.5, d0: float = 0.0, c: float | None = None) -> RssiModel:
    """The filter's model: exponent n, near field d0, detection level c, a 1 mm clamp."""
    return RssiModel(n=n, near_field_m=d0, min_range_m=1e-3).with_censor_db(c)


def test_joseph_update_keeps_covariance_symmetric_pd_and_shrinks_it():
    rng = np.random.default_rng(0)
    f = _LandmarkEkf(np.array([0.3, 0.0, 0.1, -10.0]), np.diag([0.01, 0.01, 0.01, 4.0]))
    for _ in range(200):
        p = rng.uniform(-0.3, 0.3, 3) + [0.0, 0.0, 0.3]
        d = np.linalg.norm(p - [0.35, 0.05, 0.12])
        z = -10.0 - 15.0 * np.log10(d) + rng.normal(0, 1.0)
        f.update(z, p, _m(1.5), 1.0, gate=100.0)
    np.testing.assert_allclose(f.P, f.P.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(f.P) > 0)
    assert np.trace(f.P[:3, :3]) < 0.03 * 0.1
    assert np.linalg.norm(f.x[:3] - [0.35, 0.05, 0.12]) < 0.05


def test_gate_rejects_a_wild_innovation():
    f = _LandmarkEkf(np.array([0.3, 0.0, 0.1, -10.0]), np.diag([1e-4] * 3 + [0.01]))
    x0 = f.x.copy()
    assert not f.update(60.0, np.array([0.0, 0.0, 0.3]), _m(1.5), 1.0, gate=9.0)
    np.testing.assert_array_equal(f.x, x0)


def test_ekf_ranks_and_counts(trial, est_cfg):
    est = EkfEstimator(est_cfg)
    for s in trial.steps:
        est.add_step(s)
    assert est.counters.n_steps == len(trial.steps)
    assert est.bank().best() is not None


def test_synthetic_trial_is_reproducible_bit_for_bit():
    cfg = SyntheticTrialConfig(n_steps=20)
    a = make_trial(cfg, np.random.default_rng(3))
    b = make_trial(cfg, np.random.default_rng(3))
    for sa, sb in zip(a.steps, b.steps, strict=True):
        assert [o.rssi for o in sa.observations] == [o.rssi for o in sb.observations]
        np.testing.assert_array_equal(sa.world_T_ee.matrix(), sb.world_T_ee.matrix())
    c = make_trial(cfg, np.random.default_rng(4))
    assert c.steps[3].observations[0].rssi != a.steps[3].observations[0].rssi


def _numerical_h(f: _LandmarkEkf, p, n, d0, eps=1e-7):
    J = np.zeros(4)
    for i in range(4):
        dx = np.zeros(4)
        dx[i] = eps
        hp = _LandmarkEkf(f.x + dx, f.P).h(p, _m(n, d0))[0]
        hm = _LandmarkEkf(f.x - dx, f.P).h(p, _m(n, d0))[0]
        J[i] = (hp - hm) / (2 * eps)
    return J


def test_ekf_near_field_prediction_and_jacobian():
    d0, n, A = 0.05, 1.5, -10.0
    src = np.array([0.3, 0.0, 0.1])
    f = _LandmarkEkf(np.concatenate([src, [A]]), np.eye(4))
    rng = np.random.default_rng(1)
    for d in (0.0, 0.01, 0.05, 0.3):
        u = rng.normal(0, 1, 3)
        p = src + d * u / np.linalg.norm(u)
        hx, H = f.h(p, _m(n, d0))
        assert hx == pytest.approx(A - 10 * n * np.log10(np.sqrt(d**2 + d0**2)), rel=1e-12)
        assert np.all(np.isfinite(H))
        np.testing.assert_allclose(H[0], _numerical_h(f, p, n, d0), rtol=1e-6, atol=1e-6)
        assert np.linalg.norm(H[0, :3]) <= 10 * n / np.log(10) / (2 * d0) * (1 + 1e-12)
    # d0 = 0: the plain model, bit for bit
    p = src + [0.0, 0.2, 0.0]
    assert f.h(p, _m(n, 0.0))[0] == A - 10.0 * n * math.log10(float(np.linalg.norm(src - p)))
    np.testing.assert_array_equal(f.h(p, _m(n, 0.0))[1], f.h(p, _m(n))[1])


def test_ekf_near_field_update_on_the_source_stays_modest():
    """Readings with the nose on the source: with d0 each shrinks P a bounded amount; without,
    the 1 cm gradient collapses the position variance along the line to the source."""
    src = np.array([0.3, 0.0, 0.1])
    P0 = np.diag([0.01, 0.01, 0.01, 1.0])
    traces = {}
    for d0 in (0.0, 0.05):
        f = _LandmarkEkf(np.concatenate([src, [-10.0]]), P0)
        p = src + [0.01, 0.0, 0.0]
        z = f.h(p, _m(1.5, d0))[0]
        for _ in range(5):
            assert f.update(z, p, _m(1.5, d0), 1.0, gate=100.0)
        traces[d0] = f.P[0, 0]  # along the direction to the source
    assert traces[0.05] > 1e-3  # sigma 4 cm
    assert traces[0.0] < 1e-5  # sigma 1.7 mm


def test_ekf_spawn_information_uses_the_near_field():
    from oio_slam.estimation import EstimatorConfig
    from oio_slam.estimation.landmarks import Hypothesis, PoolEntry, Spawn

    src = np.array([0.3, 0.0, 0.1])
    rng = np.random.default_rng(2)
    u = rng.normal(0, 1, (12, 3))
    pts = src + 0.01 * u / np.linalg.norm(u, axis=1, keepdims=True)
    entries = tuple(PoolEntry(k, 0.1 * k, 0, q, -10.0, 0.01, 0.01) for k, q in enumerate(pts))
    spawn = Spawn(0, (Hypothesis(0, 0, src, -10.0),), entries)
    sig = {}
    for d0 in (0.0, 0.05):
        est = EkfEstimator(
            EstimatorConfig(rssi=RssiModel(n=1.5, sigma_db=2.0, near_field_m=d0, min_range_m=1e-3))
        )
        est._spawn(spawn)
        P = est.filters[0].P
        d2 = np.sum((src - pts) ** 2, axis=1) + d0**2
        J = (
            np.hstack([-1.5 * 10 / np.log(10) * (src - pts) / d2[:, None], np.ones((12, 1))])
            / est.config.rssi.factor_sigma_db
        )
        cfg = est.config
        info = J.T @ J + np.diag(
            [1 / cfg.priors.landmark_sigma_m**2] * 3 + [1 / cfg.priors.strength_sigma_db**2]
        )
        np.testing.assert_allclose(P, np.linalg.inv(info), rtol=1e-9, atol=1e-15)
        sig[d0] = np.sqrt(np.max(np.linalg.eigvalsh(P[:3, :3])))
    assert sig[0.05] > 10 * sig[0.0]


# -- non-detections (the model's censor_db) -------------------------------------------------


def test_ekf_censored_reading_far_from_the_landmark_changes_nothing():
    src, A, n, c = np.array([0.3, 0.0, 0.1]), -10.0, 1.5, _m(c=-17.0).censor_db
    f = _LandmarkEkf(np.concatenate([src, [A]]), np.diag([0.01, 0.01, 0.01, 1.0]))
    x0, P0 = f.x.copy(), f.P.copy()
    p = src + [4.0, 0.0, 0.0]  # predicted -19.0 dB < c: a non-detection is what it predicts
    assert f.h(p, _m(n))[0] < c
    for z in (c, -20.0, -40.0):
        assert f.update(z, p, _m(n, c=-17.0), 1.0, gate=100.0) is None
    np.testing.assert_array_equal(f.x, x0)
    np.testing.assert_array_equal(f.P, P0)
    # without censoring the same reading is an exact one and moves the landmark
    assert f.update(-40.0, p, _m(n), 1.0, gate=100.0)
    assert not np.array_equal(f.x, x0)


def test_ekf_censored_reading_where_a_strong_signal_is_predicted_pushes_the_landmark_away():
    src, A, n, c = np.array([0.3, 0.0, 0.1]), -10.0, 1.5, _m(c=-17.0).censor_db
    f = _LandmarkEkf(np.concatenate([src, [A]]), np.diag([0.01, 0.01, 0.01, 1.0]))
    p = src + [0.05, 0.1, 0.0]
    hx = f.h(p, _m(n))[0]
    assert hx > c + 5.0
    g = _LandmarkEkf(f.x.copy(), f.P.copy())
    d0 = np.linalg.norm(f.x[:3] - p)
    assert f.update(-40.0, p, _m(n, c=-17.0), 1.0, gate=100.0) is True
    assert np.linalg.norm(f.x[:3] - p) > d0
    # it is the update of a reading at the level, not at the floor
    assert g.update(c, p, _m(n), 1.0, gate=100.0)
    np.testing.assert_array_equal(f.x, g.x)
    np.testing.assert_array_equal(f.P, g.P)
    # a detection above the level is unaffected by censoring
    h1 = _LandmarkEkf(f.x.copy(), f.P.copy())
    h2 = _LandmarkEkf(f.x.copy(), f.P.copy())
    assert h1.update(-12.0, p, _m(n, c=-17.0), 1.0, gate=100.0)
    assert h2.update(-12.0, p, _m(n), 1.0, gate=100.0)
    np.testing.assert_array_equal(h1.x, h2.x)
