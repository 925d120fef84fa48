"""Non-detections (EstimatorConfig.rssi_censor_db): the one-sided residual reaches every model
site, censored readings never enter the initialisation pool, and on synthetic trials whose
readings sit at a sensor floor censoring beats treating the floor as an exact RSSI."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A as A_
from gtsam.symbol_shorthand import L as L_
from gtsam.symbol_shorthand import X as X_

from oio_slam.estimation import ESTIMATORS, EstimatorConfig, Isam2Estimator, make_estimator
from oio_slam.estimation.landmarks import LandmarkManager, _Group
from oio_slam.estimation.synthetic import (
    SyntheticTrial,
    SyntheticTrialConfig,
    estimator_config_kwargs,
    make_trial,
)
from oio_slam.factors import range_from_rssi, rssi_sigma_to_range_sigma

C = -17.0  # detection level [dB]


def test_censor_level_reaches_every_model_site():
    """iSAM2 per-reading and chunk factors, association and pruning use the one-sided residual."""
    n, a = 1.5, -10.0
    cfg = EstimatorConfig(rssi_censor_db=C, path_loss_n=n, robust_kernel="gaussian")
    est = Isam2Estimator(cfg)
    mount = cfg.ee_T_sensor[0].translation()
    v = gtsam.Values()
    v.insert(X_(0), gtsam.Pose3())
    v.insert(A_(0), np.array([a]))
    near, far = mount + [0.1, 0.0, 0.0], mount + [1000.0, 0.0, 0.0]  # predicted +5 dB, -55 dB
    pred_near = a - 10 * n * math.log10(0.1)
    for lm, expected in ((near, pred_near - C), (far, 0.0)):
        w = gtsam.Values(v)
        w.insert(L_(0), lm)
        assert est._rssi(0, 0, 0, -20.0).unwhitenedError(w)[0] == pytest.approx(expected, rel=1e-12)
        g = gtsam.NonlinearFactorGraph()
        est._extend_chunk(g, 0, [mount], [-20.0])
        assert g.at(0).unwhitenedError(w)[0] * cfg.rssi_factor_sigma_db == pytest.approx(expected, rel=1e-12)
        est._chunk_rows.clear()

    p = mount
    for censor, joins in ((C, True), (None, False)):
        m = LandmarkManager(EstimatorConfig(rssi_censor_db=censor, path_loss_n=n))
        m._groups[0] = _Group(0, [0, 1])
        m._group_of.update({0: 0, 1: 0})
        # hypothesis 0 far (predicts no detection at p), hypothesis 1 next to p (+5 dB)
        est_ = {0: (far, a), 1: (near, a)}
        assert (m.associate(p, -20.0, est_, n) == 0) is joins
        assert m.is_censored(-20.0) is (censor is not None)
        for _ in range(3):
            m.record(0, p, -20.0)
        # non-detections at p rule out the hypothesis that predicts a strong signal there; as
        # exact -20 dB readings (a source 4.6 m away) they rule out the far one instead
        assert m.prune(est_, n) == ([1] if censor is not None else [0])
    # with censoring, a non-detection where the only landmark predicts a strong signal fails
    # the association gate (residual pred - C >> gate) and is dropped, not pooled
    m = LandmarkManager(cfg)
    m._groups[0] = _Group(0, [1])
    m._group_of[1] = 0
    assert m.associate(p, -20.0, {1: (near, a)}, n) is None


@pytest.mark.parametrize("name", ESTIMATORS)
def test_non_detections_never_enter_the_pool(name, trial, est_cfg):
    """Before any landmark exists every non-detection is unassociated: counted, not pooled."""
    floor_trial = _at_floor(trial, lambda rng, o: True)
    est = make_estimator(name, dataclasses.replace(est_cfg, rssi_censor_db=C))
    for s in floor_trial.steps[:20]:
        est.add_step(s)
    manager = est._online.manager if name == "batch" else est.manager
    assert len(manager._pool) == 0 and manager.live_landmarks() == []
    assert est.counters.n_censored_unassociated == 2 * 20


def _at_floor(trial: SyntheticTrial, censored, floor_db: float = -20.0, clip_db: float | None = None,
              seed: int = 0, cfg: SyntheticTrialConfig | None = None) -> SyntheticTrial:
    """A copy of trial whose readings are clipped at clip_db and, where censored(rng, obs),
    replaced by the floor value (a non-detection), with range_m recomputed as a front end
    would (it does not know which readings are censored)."""
    cfg = cfg or SyntheticTrialConfig()
    rng = np.random.default_rng(seed)
    steps = []
    for s in trial.steps:
        obs = []
        for o in s.observations:
            r = o.rssi if clip_db is None else max(o.rssi, clip_db)
            if censored(rng, o):
                r = floor_db
            rm = range_from_rssi(r, cfg.calibrated_strength_db, cfg.path_loss_n)
            obs.append(dataclasses.replace(
                o, rssi=r, range_m=rm, value=10.0 ** (r / 10.0),
                range_sigma_m=rssi_sigma_to_range_sigma(cfg.rssi_sigma_db, rm, cfg.path_loss_n),
            ))
        steps.append(dataclasses.replace(s, observations=tuple(obs)))
    return dataclasses.replace(trial, steps=tuple(steps))


def _error(name: str, trial: SyntheticTrial, cfg: EstimatorConfig) -> float:
    est = make_estimator(name, cfg)
    for s in trial.steps:
        est.add_step(s)
    best = est.bank().best()
    return math.inf if best is None else float(np.linalg.norm(best.position_m - trial.sources_m[0]))


SEEDS = (0, 1, 2, 3)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_censoring_beats_exact_floor_readings_when_clipped(name):
    """Readings clipped at -3 dB (about half of them, the far half of the sweep), fed as exact
    values vs as non-detections at that level."""
    tcfg = SyntheticTrialConfig(n_steps=60, rssi_sigma_db=1.0)
    base = EstimatorConfig(**estimator_config_kwargs(tcfg))
    exact, cens = [], []
    for seed in SEEDS:
        t = make_trial(tcfg, np.random.default_rng(seed))
        clipped = _at_floor(t, lambda rng, o: False, clip_db=-3.0, cfg=tcfg)
        frac = np.mean([o.rssi <= -3.0 for s in clipped.steps for o in s.observations])
        assert 0.4 < frac < 0.6
        exact.append(_error(name, clipped, base))
        cens.append(_error(name, clipped, dataclasses.replace(base, rssi_censor_db=-3.0 + 1e-6)))
    # measured (seeds 0-3): exact 0.12-0.20 m, censored 0.01-0.12 m (isam2, batch, ekf)
    assert np.median(cens) < 0.75 * np.median(exact), (exact, cens)
    assert max(cens) < 0.13, cens


def test_censoring_handles_intermittent_non_detections():
    """15 % of the readings are non-detections at a -20 dB floor (as in the simulated plumes):
    as exact values they break the initialisation (the pool's spheres disagree) or drag the
    landmark; as censored readings the source is found."""
    tcfg = SyntheticTrialConfig(n_steps=60, rssi_sigma_db=1.0)
    base = EstimatorConfig(**estimator_config_kwargs(tcfg))
    exact, cens = [], []
    for seed in SEEDS:
        t = make_trial(tcfg, np.random.default_rng(seed))
        dropped = _at_floor(t, lambda rng, o: rng.random() < 0.15, seed=100 + seed, cfg=tcfg)
        exact.append(_error("isam2", dropped, base))
        cens.append(_error("isam2", dropped, dataclasses.replace(base, rssi_censor_db=C)))
    # measured: exact 0.036 m once, no landmark three times; censored 0.015-0.035 m
    assert max(cens) < 0.06, cens
    assert sum(e > 0.1 for e in exact) >= 2, exact
