"""Covariance honesty (NEES of the best landmark) and several sources."""

from __future__ import annotations

import numpy as np

from oio_slam.estimation import EstimatorConfig, make_estimator
from oio_slam.estimation.synthetic import SyntheticTrialConfig, estimator_config_kwargs, make_trial

CHI2_3_95 = 7.815


def _nees(name: str, n_trials: int, sigma_db: float, n_steps: int) -> np.ndarray:
    out = []
    for seed in range(n_trials):
        tc = SyntheticTrialConfig(n_steps=n_steps, rssi_sigma_db=sigma_db)
        tr = make_trial(tc, np.random.default_rng(1000 + seed))
        est = make_estimator(name, EstimatorConfig(**estimator_config_kwargs(tc)))
        for s in tr.steps:
            est.add_step(s)
        best = est.bank().best()
        assert best is not None
        e = best.position_m - tr.sources_m[0]
        out.append(float(e @ np.linalg.solve(best.covariance_m2, e)))
    return np.array(out)


def test_isam2_nees_consistent_with_chi2_3():
    """chi2(3): mean 3, 95% below 7.81. Allow the heavier tail of a nonlinear problem."""
    nees = _nees("isam2", 20, 2.0, 60)
    assert 1.5 < np.median(nees) < 4.5, nees
    assert np.mean(nees < CHI2_3_95) >= 0.75, nees


def test_two_sources_become_two_landmarks():
    """A target and a 3 dB weaker distractor 0.42 m away. The stated association rule (best
    RSSI prediction within the gate, else pool and initialise) gives each its own landmark in
    most trials; readings mix both plumes, so the target estimate carries a ~0.1 m bias."""
    found = 0
    seeds = range(6)
    for seed in seeds:
        tc = SyntheticTrialConfig(
            n_steps=90,
            rssi_sigma_db=1.0,
            sources_m=((0.35, 0.05, 0.12), (0.17, -0.32, 0.15)),
            strengths_db=(-10.0, -13.0),
        )
        tr = make_trial(tc, np.random.default_rng(seed))
        est = make_estimator("isam2", EstimatorConfig(**estimator_config_kwargs(tc)))
        for s in tr.steps:
            est.add_step(s)
        lms = est.bank().landmarks
        # the stronger target (more evidence, tighter) ranks first
        assert np.linalg.norm(lms[0].position_m - tr.sources_m[0]) < 0.2, seed
        found += any(np.linalg.norm(lm.position_m - tr.sources_m[1]) < 0.15 for lm in lms[1:])
    assert found >= 4, found
