"""The online iSAM2 under the summed measurement ([estimator.isam2] measurement = "sum"):
a two-source trial, the window's chunks per landmark set, the switch's validation."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError
from oio_slam.estimation import BatchEstimator, EstimatorConfig, Isam2Config, make_estimator
from oio_slam.estimation.isam2 import Isam2Estimator
from oio_slam.estimation.synthetic import arc_sources, estimator_config_kwargs, make_trial
from oio_slam.estimation.window import ChunkRow, ChunkWindow, SumChunkSlot
from oio_slam.models.rssi import RssiModel


def _config(tc, measurement: str, window_s: float = 10.0) -> EstimatorConfig:
    kw = estimator_config_kwargs(tc)
    isam2 = kw.get("isam2", Isam2Config())
    kw["isam2"] = dataclasses.replace(isam2, measurement=measurement, window_s=window_s)
    return EstimatorConfig(**kw)


def _errors(est: Isam2Estimator, sources_m: np.ndarray) -> np.ndarray:
    pos = np.array([lm.position_m for lm in est.bank().landmarks]).reshape(-1, 3)
    return np.linalg.norm(sources_m[:, None] - pos[None], axis=2)


@pytest.mark.parametrize("window_s", [10.0, math.inf])
def test_two_sources_the_summed_isam2_finds_both(window_s):
    tc = arc_sources(2, 0.8, n_steps=100)  # two sources 0.56 m apart
    trial = make_trial(tc, np.random.default_rng(3))
    est = make_estimator("isam2", _config(tc, "sum", window_s))
    assert isinstance(est, Isam2Estimator)
    for s in trial.steps:
        est.add_step(s)
    d = _errors(est, trial.sources_m)
    assert d.shape == (2, 2)
    assert sorted(np.argmin(d, axis=1)) == [0, 1]  # one landmark per source
    assert np.all(np.min(d, axis=1) < 0.05)
    # the second landmark came from readings the first left unexplained
    assert est.n_unexplained >= est.config.init.min_observations
    if not math.isfinite(window_s):  # the full smoother: one factor per reading, none frozen
        assert est.n_frozen_poses == 0
        return
    # readings left the window into chunks, some of them on both landmarks jointly
    assert est.n_frozen_poses > 0
    assert any(len(js) == 2 for js in est.window._sum_rows)
    chunks = [lf.slot for lf in est.window.live if isinstance(lf.slot, SumChunkSlot)]
    assert {c.js for c in chunks} == set(est.window._sum_rows)
    # the one-landmark graph on the same readings does worse (one source 0.17 m off)
    one = make_estimator("isam2", _config(tc, "one"))
    for s in trial.steps:
        one.add_step(s)
    assert np.max(np.min(_errors(one, trial.sources_m), axis=1)) > 0.1


def test_a_pruned_landmark_leaves_the_summed_chunks():
    cfg = EstimatorConfig(rssi=RssiModel(n=1.5, sigma_db=1.0, min_range_m=1e-3))
    w = ChunkWindow(cfg, 10.0)
    graph = gtsam.NonlinearFactorGraph()
    row = ChunkRow(np.array([0.3, 0.0, 0.2]), -5.0)
    w.extend_sum_chunk(graph, (1, 2), [row, row])
    w.extend_sum_chunk(graph, (2,), [row])
    w.extend_sum_chunk(graph, (1,), [row])
    w.register(list(range(graph.size())), w.take_pending())
    out = graph.__class__()
    rows: dict = {}
    removed = w._rekey_sum_chunks(out, {2}, rows)
    assert sorted(removed) == [0, 1]  # the chunks on (1, 2) and (2,)
    assert list(rows) == [(1,)] and len(rows[(1,)]) == 2  # (2,)'s row dropped
    assert set(w._sum_rows) == {(1,)}
    assert all(not isinstance(lf.slot, SumChunkSlot) or lf.slot.js == (1,) for lf in w.live)


def test_the_switch_is_validated():
    with pytest.raises(ConfigError, match="isam2.measurement"):
        Isam2Config(measurement="both")
    with pytest.raises(ConfigError, match="estimate_n"):
        Isam2Config(measurement="sum", estimate_n=True)
    ar1 = RssiModel(n=1.5, sigma_db=1.0, correlation_readings=4.0, residual_model="ar1")
    with pytest.raises(ConfigError, match="inflated"):
        EstimatorConfig(rssi=ar1, isam2=Isam2Config(measurement="sum"))
    with pytest.raises(ConfigError, match="batch"):
        BatchEstimator(EstimatorConfig(isam2=Isam2Config(measurement="sum")))
    cfg = EstimatorConfig.from_toml('[estimator.isam2]\nmeasurement = "sum"\n')
    assert cfg.isam2.measurement == "sum"
    assert EstimatorConfig().isam2.measurement == "one"


@pytest.mark.slow
def test_the_scan_adds_a_source_the_pool_alone_does_not_find():
    tc = arc_sources(5, 1.0, n_steps=300)  # five sources 0.18 m apart (the bench's arc5)
    trial = make_trial(tc, np.random.default_rng(0))
    found = {}
    for every in (10, 0):
        cfg = _config(tc, "sum")
        cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, sum_scan_every=every))
        est = make_estimator("isam2", cfg)
        assert isinstance(est, Isam2Estimator)
        for s in trial.steps:
            est.add_step(s)
        assert (est.n_scan_spawns > 0) == (every > 0)
        found[every] = int(np.sum(np.min(_errors(est, trial.sources_m), axis=1) < 0.05))
    assert found[10] >= 1 and found[0] == 0
