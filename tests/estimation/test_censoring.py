"""Non-detections (the RSSI model's censor_db): association and pruning use the one-sided
residual, censored readings never enter the initialisation pool, and on synthetic trials whose
readings sit at a sensor floor censoring beats treating the floor as an exact RSSI."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from oio_slam.estimation import ESTIMATORS, EstimatorConfig, RobustConfig, make_estimator
from oio_slam.estimation.landmarks import LandmarkManager, _Group
from oio_slam.estimation.synthetic import (
    SyntheticTrial,
    SyntheticTrialConfig,
    estimator_config_kwargs,
    make_trial,
    rssi_model,
)
from oio_slam.models.rssi import RssiModel

C = -17.0  # detection level [dB]


def _censored(cfg: EstimatorConfig, censor_db: float | None) -> EstimatorConfig:
    return dataclasses.replace(cfg, rssi=cfg.rssi.with_censor_db(censor_db))


def test_censored_association_and_pruning():
    """Association and pruning use the one-sided residual of a non-detection."""
    n, a = 1.5, -10.0
    cfg = _censored(
        EstimatorConfig(
            rssi=RssiModel(n=n, sigma_db=2.0, min_range_m=1e-3),
            robust=RobustConfig(kernel="gaussian"),
        ),
        C,
    )
    mount = cfg.mounts[0].translation()
    near, far = mount + [0.1, 0.0, 0.0], mount + [1000.0, 0.0, 0.0]  # predicted +5 dB, -55 dB
    p = mount
    for censor, joins in ((C, True), (None, False)):
        m = LandmarkManager(_censored(cfg, censor))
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
    est = make_estimator(name, _censored(est_cfg, C))
    for s in floor_trial.steps[:20]:
        est.add_step(s)
    manager = est.manager
    assert len(manager._pool) == 0 and manager.live_landmarks() == []
    assert est.counters.n_censored_unassociated == 2 * 20


def _at_floor(
    trial: SyntheticTrial,
    censored,
    floor_db: float = -20.0,
    clip_db: float | None = None,
    seed: int = 0,
    cfg: SyntheticTrialConfig | None = None,
) -> SyntheticTrial:
    """A copy of trial whose readings are clipped at clip_db and, where censored(rng, obs),
    replaced by the floor value (a non-detection), with range_m recomputed as a front end
    would (it does not know which readings are censored)."""
    model = rssi_model(cfg or SyntheticTrialConfig())
    rng = np.random.default_rng(seed)
    steps = []
    for s in trial.steps:
        obs = []
        for o in s.observations:
            r = o.rssi if clip_db is None else max(o.rssi, clip_db)
            if censored(rng, o):
                r = floor_db
            rm = model.range_from_rssi(r)
            obs.append(
                dataclasses.replace(
                    o,
                    rssi=r,
                    range_m=rm.range_m,
                    value=10.0 ** (r / 10.0),
                    range_sigma_m=rm.sigma_m,
                )
            )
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
        cens.append(_error(name, clipped, _censored(base, -3.0 + 1e-6)))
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
        cens.append(_error("isam2", dropped, _censored(base, C)))
    # measured: exact 0.036 m once, no landmark three times; censored 0.015-0.035 m
    assert max(cens) < 0.06, cens
    assert sum(e > 0.1 for e in exact) >= 2, exact
