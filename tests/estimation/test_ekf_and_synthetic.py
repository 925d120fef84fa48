from __future__ import annotations

import numpy as np

from oio_slam.estimation.ekf import EkfEstimator, _LandmarkEkf
from oio_slam.estimation.synthetic import SyntheticTrialConfig, make_trial


def test_joseph_update_keeps_covariance_symmetric_pd_and_shrinks_it():
    rng = np.random.default_rng(0)
    f = _LandmarkEkf(np.array([0.3, 0.0, 0.1, -10.0]), np.diag([0.01, 0.01, 0.01, 4.0]))
    for _ in range(200):
        p = rng.uniform(-0.3, 0.3, 3) + [0.0, 0.0, 0.3]
        d = np.linalg.norm(p - [0.35, 0.05, 0.12])
        z = -10.0 - 15.0 * np.log10(d) + rng.normal(0, 1.0)
        f.update(z, p, 1.5, 1.0, 1e-3, gate=100.0)
    np.testing.assert_allclose(f.P, f.P.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(f.P) > 0)
    assert np.trace(f.P[:3, :3]) < 0.03 * 0.1
    assert np.linalg.norm(f.x[:3] - [0.35, 0.05, 0.12]) < 0.05


def test_gate_rejects_a_wild_innovation():
    f = _LandmarkEkf(np.array([0.3, 0.0, 0.1, -10.0]), np.diag([1e-4] * 3 + [0.01]))
    x0 = f.x.copy()
    assert not f.update(60.0, np.array([0.0, 0.0, 0.3]), 1.5, 1.0, 1e-3, gate=9.0)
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
    for sa, sb in zip(a.steps, b.steps):
        assert [o.rssi for o in sa.observations] == [o.rssi for o in sb.observations]
        np.testing.assert_array_equal(sa.world_T_ee.matrix(), sb.world_T_ee.matrix())
    c = make_trial(cfg, np.random.default_rng(4))
    assert c.steps[3].observations[0].rssi != a.steps[3].observations[0].rssi
