"""The sensor's rise/decay response as a forward model, against the simulator's own sensors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.models.response import (
    ResponseTracker,
    SensorResponse,
    forward_prediction,
    lag_states,
    lag_weights,
    readout_index,
)
from oio_slam.models.rssi import RssiModel
from oio_slam.sim.sensors import EcCell, EcSensorConfig, MoxChannel, MoxSensorConfig

MOX = SensorResponse.for_kind("mox", 2.0, 8.0)
EC = SensorResponse.for_kind("ec", 4.0, 12.0)


def _air(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) a positive, rising and falling concentration [ppm]: puffs on a slow wave."""
    t = np.arange(n)
    wave = 1.0 + 0.8 * np.sin(2 * np.pi * t / 37.0)
    return wave * np.exp(rng.normal(0.0, 0.6, n))


@pytest.mark.parametrize("kind", ["mox", "ec"])
def test_lag_equals_the_simulators_sensor_state(kind):
    rng = np.random.default_rng(0)
    dt = 0.05
    c = _air(rng, 400)
    t = dt * np.arange(c.size)
    if kind == "mox":
        cfg = MoxSensorConfig(drift_sigma_per_sqrt_s=0.0)
        ch: MoxChannel | EcCell = MoxChannel(cfg, rng, c0_ppm=float(c[0]))
        resp = SensorResponse.for_kind(kind, cfg.tau_rise_s, cfg.tau_decay_s)
    else:
        cfg_ec = EcSensorConfig(background_drift_a_per_sqrt_s=0.0)
        ch = EcCell(cfg_ec, rng, c0_ppm=float(c[0]))
        resp = SensorResponse.for_kind(kind, cfg_ec.tau_rise_s, cfg_ec.tau_decay_s)
    sim = [float(c[0])]
    for cj in c[1:]:
        ch.step(dt, float(cj))
        sim.append(ch.c_eff_ppm if kind == "mox" else ch.c_cell_ppm)  # type: ignore[union-attr]
    np.testing.assert_allclose(lag_states(t, c, resp), sim, rtol=1e-13, atol=0.0)


def test_step_up_rises_with_tau_rise_and_step_down_decays_with_tau_decay():
    t = np.linspace(0.0, 20.0, 201)
    up = np.r_[0.0, np.ones(200)]
    np.testing.assert_allclose(lag_states(t, up, MOX)[1:], 1.0 - np.exp(-t[1:] / 2.0), rtol=1e-12)
    down = np.r_[1.0, np.zeros(200)]
    np.testing.assert_allclose(lag_states(t, down, MOX), np.exp(-t / 8.0), rtol=1e-12)
    # a step down then up again: decay until the air is above the state, then rise
    c = np.r_[1.0, np.zeros(50), np.full(150, 0.8)]
    y = lag_states(t, c, MOX)
    y5 = math.exp(-5.0 / 8.0)
    assert y[50] == pytest.approx(y5, rel=1e-12)
    assert y[51] == pytest.approx(0.8 + (y5 - 0.8) * math.exp(-0.1 / 2.0), rel=1e-12)
    # below the air's new level from above: the decay constant again
    c2 = np.r_[1.0, np.zeros(50), np.full(150, 0.3)]
    y2 = lag_states(t, c2, MOX)
    assert y2[51] == pytest.approx(0.3 + (y5 - 0.3) * math.exp(-0.1 / 8.0), rel=1e-12)


def test_homogeneous_of_degree_one_and_shift_equivariant():
    rng = np.random.default_rng(1)
    c = _air(rng, 300)
    t = 0.1 * np.arange(c.size)
    y = lag_states(t, c, EC)
    np.testing.assert_allclose(lag_states(t, 7.5 * c, EC), 7.5 * y, rtol=1e-12)
    np.testing.assert_allclose(lag_states(t, c + 0.01, EC), y + 0.01, rtol=1e-12)
    # the dB prediction: a strength offset of the static predictions is an offset of it
    g = 10.0 * np.log10(c)
    a = forward_prediction(g, t, MOX, read_from=290)
    b = forward_prediction(g + 6.0, t, MOX, read_from=290)
    assert b.pred_db == pytest.approx(a.pred_db + 6.0, abs=1e-10)


def test_weights_are_the_exact_derivative():
    rng = np.random.default_rng(2)
    c = _air(rng, 60)
    t = 0.1 * np.arange(c.size)
    y, w = lag_weights(t, c, MOX)
    np.testing.assert_allclose(y, lag_states(t, c, MOX), rtol=1e-13)
    np.testing.assert_allclose(w @ c, y, rtol=1e-12)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=1e-12)
    g = 10.0 * np.log10(c)
    fp = forward_prediction(g, t, MOX, read_from=50)
    assert fp.weights.sum() == pytest.approx(1.0)
    assert np.all(fp.weights >= 0.0)
    h = 1e-6
    num = np.empty(g.size)
    for i in range(g.size):
        e = np.zeros(g.size)
        e[i] = h
        hi = forward_prediction(g + e, t, MOX, 50).pred_db
        lo = forward_prediction(g - e, t, MOX, 50).pred_db
        num[i] = (hi - lo) / (2 * h)
    np.testing.assert_allclose(fp.weights, num, atol=1e-7)
    # "start" reads one state: the mean of readout "mean" over one row is that state
    st = forward_prediction(g, t, EC, read_from=50)
    assert st.pred_db == pytest.approx(10.0 * math.log10(lag_states(t, c, EC)[50]))
    assert np.all(st.weights[51:] == 0.0)


def _path(n_actions: int) -> np.ndarray:
    """(K, 2, 3) two sensors 3 cm apart moving on an arc through a source's neighbourhood."""
    k = np.arange(n_actions, dtype=float)
    ang = 0.06 * k
    ee = np.column_stack([0.25 * np.cos(ang), 0.25 * np.sin(ang), 0.15 + 0.002 * k])
    return np.stack([ee, ee + [0.0, 0.0, 0.03]], axis=1)


@pytest.mark.parametrize("kind", ["mox", "ec"])
def test_tracker_on_a_path_equals_the_simulated_reading(kind):
    """Noiseless: the air of a log-distance field along a path through the simulator's own
    channels (at the tracker's grid step) and read out as the nose and frontend do (MOX: the
    mean of the action's samples; EC: the cell at the action's potential step), in dB."""
    model = RssiModel(a_db=-2.0, n=2.0, near_field_m=0.02)
    src = np.array([0.22, 0.10, 0.16])
    path = _path(30)
    m = 10
    dt = 1.0 / m
    resp = MOX if kind == "mox" else EC

    def air(p: np.ndarray) -> np.ndarray:  # (S, 3) -> (S,) c + floor [ppm]
        return np.power(10.0, np.asarray(model.predict_offsets(p - src)) / 10.0)

    rng = np.random.default_rng(0)
    c0 = air(path[0]) - model.floor_ppm
    if kind == "mox":
        cfg = MoxSensorConfig(drift_sigma_per_sqrt_s=0.0)
        chans: list = [MoxChannel(cfg, rng, float(v)) for v in c0]
    else:
        cfg_ec = EcSensorConfig(background_drift_a_per_sqrt_s=0.0)
        chans = [EcCell(cfg_ec, rng, float(v)) for v in c0]
    tracker = ResponseTracker(resp, m)
    g0 = np.asarray(model.predict_offsets(path[0] - src, a_db=0.0))[:, None]
    tracker.start(g0)
    for k in range(1, path.shape[0]):
        if kind == "ec":
            for ch in chans:
                ch.potential_step()
        grid = []
        samples = np.zeros(2)
        for j in range(m + 1):
            p = path[k - 1] + (j / m) * (path[k] - path[k - 1])
            grid.append(np.asarray(model.predict_offsets(p - src, a_db=0.0))[:, None])
            if j == 0:
                continue
            for i, ch in enumerate(chans):
                ch.step(dt, float(air(p)[i] - model.floor_ppm))
                if kind == "mox":
                    samples[i] += ch.c_eff_ppm / m
        sim = samples if kind == "mox" else np.array([ch.c_step_ppm for ch in chans])
        pred = tracker.action(np.array(grid), dt)[:, 0] + model.a_db
        np.testing.assert_allclose(pred, 10.0 * np.log10(sim + model.floor_ppm), atol=1e-9)


def test_bad_input_is_refused():
    with pytest.raises(ConfigError):
        SensorResponse(tau_rise_s=0.0, tau_decay_s=8.0)
    with pytest.raises(ConfigError):
        SensorResponse(tau_rise_s=2.0, tau_decay_s=8.0, readout="peak")
    with pytest.raises(ConfigError):
        SensorResponse.for_kind("pid", 2.0, 8.0)
    with pytest.raises(ConfigError):
        readout_index(MOX, 0)
    with pytest.raises(MeasurementError):
        lag_states([0.0, 1.0], [1.0, -1.0], MOX)
    with pytest.raises(MeasurementError):
        lag_states([1.0, 0.0], [1.0, 1.0], MOX)
    with pytest.raises(MeasurementError):
        lag_states([0.0, 1.0], [1.0], MOX)
    tracker = ResponseTracker(MOX, 4)
    with pytest.raises(MeasurementError):
        tracker.action(np.zeros((3, 2, 5)), 0.25)
    with pytest.raises(MeasurementError):
        tracker.action(np.zeros((5, 2, 5)), 0.0)
    with pytest.raises(MeasurementError):
        forward_prediction(np.zeros(4), np.arange(4.0), MOX, read_from=4)
