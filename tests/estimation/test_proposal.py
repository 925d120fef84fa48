"""Landmark proposals: LandmarkManager.propose's gate, the iSAM2 and EKF priors it seeds, and
the honesty (NEES) of landmarks a grid belief proposes on synthetic trials."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.control.active import grid_proposal
from oio_slam.control.policy_base import Workspace
from oio_slam.estimation import EstimatorConfig, make_estimator
from oio_slam.estimation.belief import GridBelief, GridBeliefConfig
from oio_slam.estimation.config import LandmarkInitConfig
from oio_slam.estimation.estimator_base import SeedableEstimator
from oio_slam.estimation.landmarks import LandmarkManager, PoolEntry
from oio_slam.estimation.synthetic import (
    SyntheticTrialConfig,
    estimator_config_kwargs,
    make_trial,
    rssi_model,
)
from oio_slam.types import LandmarkProposal

CHI2_3_95 = 7.815


def _proposal(p=(0.3, 0.0, 0.15), sigma_m=0.05, strength=-10.0) -> LandmarkProposal:
    cov = np.diag([sigma_m**2, (0.8 * sigma_m) ** 2, (0.6 * sigma_m) ** 2])
    return LandmarkProposal(np.asarray(p, float), cov, strength, 3.0)


def test_the_manager_accepts_a_proposal_and_empties_its_pool():
    m = LandmarkManager(EstimatorConfig())
    for k in range(5):
        m.pool_add(PoolEntry(k, float(k), 0, np.array([0.2, 0.0, 0.1 + 0.01 * k]), -20, 0.2, 0.1))
    h = m.propose(_proposal(), {})
    assert h is not None and m.live_landmarks() == [h.j] and m.leaders() == {h.j}
    np.testing.assert_allclose(h.position_m, [0.3, 0.0, 0.15])
    assert h.source_strength == -10.0 and m.n_observations(h.j) == 0
    assert m.try_spawn(1.5) is None  # the pool's readings went into the proposal
    # a second proposal next to the live landmark is the same source: rejected
    assert m.propose(_proposal((0.32, 0.0, 0.15)), {h.j: (h.position_m, -10.0)}) is None


@pytest.mark.parametrize(
    "bad",
    [
        _proposal(sigma_m=0.8),  # wider than init.max_sigma_m (0.5 m)
        LandmarkProposal(np.array([np.nan, 0, 0]), np.eye(3) * 1e-3, -10.0, 3.0),
        LandmarkProposal(np.zeros(3), np.diag([1e-3, 1e-3, 0.0]), -10.0, 3.0),  # singular
        LandmarkProposal(np.zeros(3), np.eye(3) * 1e-3, -10.0, 0.0),  # no strength sigma
    ],
)
def test_the_manager_rejects_a_proposal_it_cannot_use(bad):
    m = LandmarkManager(EstimatorConfig())
    assert m.propose(bad, {}) is None and m.live_landmarks() == []


@pytest.mark.parametrize("name", ["isam2", "ekf"])
def test_a_proposed_landmark_starts_at_its_prior(name):
    tc = SyntheticTrialConfig(n_steps=3)
    tr = make_trial(tc, np.random.default_rng(0))
    est = make_estimator(name, EstimatorConfig(**estimator_config_kwargs(tc)))
    assert isinstance(est, SeedableEstimator)
    est.add_step(tr.steps[0])
    prop = _proposal()
    j = est.propose(prop)
    assert j is not None
    (lm,) = est.bank().landmarks
    assert lm.j == j
    np.testing.assert_allclose(lm.position_m, prop.position_m, atol=1e-9)
    np.testing.assert_allclose(lm.covariance_m2, prop.covariance_m2, rtol=1e-6, atol=1e-12)
    for s in tr.steps[1:]:  # later readings join it
        est.add_step(s)
    assert est.bank().landmarks[0].n_observations > 0


def _nees_of_proposed(name: str, seeds: range, n_early: int = 8, n_steps: int = 30):
    """(NEES of each accepted proposal, NEES of that landmark at the end of the trial)."""
    ws = Workspace(
        r_min_m=0.15,
        r_max_m=0.5,
        z_min_m=0.02,
        z_max_m=0.4,
        azimuth_min_rad=-1.0,
        azimuth_max_rad=1.0,
    )
    at_prop, at_end = [], []
    for seed in seeds:
        tc = SyntheticTrialConfig(n_steps=n_steps, rssi_sigma_db=2.0)
        tr = make_trial(tc, np.random.default_rng(2000 + seed))
        # the pool waits 24 spheres: the landmark, if any, is the proposed one
        kw = {**estimator_config_kwargs(tc), "init": LandmarkInitConfig(min_observations=24)}
        cfg = EstimatorConfig(**kw)
        est = make_estimator(name, cfg)
        belief = GridBelief.for_workspace(
            ws,
            rssi_model(tc),
            GridBeliefConfig(
                resolution_m=0.02,
                strength_offsets_db=(-4.0, -2.0, 0.0, 2.0, 4.0),
                strength_prior_sigma_db=3.0,
            ),
        )
        j = None
        for s in tr.steps:
            est.add_step(s)
            if s.k < n_early:  # the grid sees the early readings only
                z = [o.rssi for o in s.observations]
                p = [
                    s.world_T_ee.compose(cfg.mounts[o.sensor_id]).translation()
                    for o in s.observations
                ]
                belief.update(np.array(z), np.array(p))
            if s.k == n_early - 1:
                prop = grid_proposal(belief, min_detections=3, max_sigma_m=0.12)
                if prop is not None:
                    j = est.propose(prop)
                if j is not None:
                    e = prop.position_m - tr.sources_m[0]
                    at_prop.append(float(e @ np.linalg.solve(prop.covariance_m2, e)))
        if j is None:
            continue
        lm = next(lm for lm in est.bank().landmarks if lm.j == j)
        e = lm.position_m - tr.sources_m[0]
        at_end.append(float(e @ np.linalg.solve(lm.covariance_m2, e)))
    return np.array(at_prop), np.array(at_end)


def test_grid_proposed_isam2_landmarks_stay_honest():
    """The grid's moment-matched prior is honest, and the iSAM2 landmark it seeds (later
    readings on top, none counted twice) stays honest: NEES ~ chi2(3), mean 3, 95 % below 7.8
    (allowing the heavier tail of a nonlinear problem)."""
    at_prop, at_end = _nees_of_proposed("isam2", range(16))
    assert len(at_end) >= 8, at_end
    for nees in (at_prop, at_end):
        assert 1.0 < np.median(nees) < 4.5, nees
        assert np.mean(nees < CHI2_3_95) >= 0.75, nees
