"""The plume's drift term of RssiModel: advection-diffusion mean, exact Jacobians."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.models.rssi import RssiModel

K = 10.0 / math.log(10.0)


def _model(**kw) -> RssiModel:
    base = dict(a_db=-12.0, n=1.8, near_field_m=0.02, detect_ppm=0.01, min_range_m=0.005)
    return RssiModel(**{**base, **kw})


def _offsets(rng: np.random.Generator, m: int = 40) -> np.ndarray:
    """Offsets sensor - source [m], 1-50 cm in random directions."""
    u = rng.normal(size=(m, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * rng.uniform(0.01, 0.5, size=(m, 1))


def test_zero_drift_is_the_isotropic_model_bit_for_bit():
    rng = np.random.default_rng(0)
    delta = _offsets(rng)
    m = _model()
    assert not m.has_drift
    d_sq = np.einsum("mk,mk->m", delta, delta)
    np.testing.assert_array_equal(m.predict_offsets(delta), m.predict_sq(d_sq))
    np.testing.assert_array_equal(m.drift_db(delta), np.zeros(len(delta)))
    jac = m.predict_jacobians(delta)
    np.testing.assert_array_equal(jac.pred_db, m.predict_sq(d_sq))
    np.testing.assert_array_equal(jac.d_source, m.gradient(-delta))
    # an explicitly zero drift is the default model
    assert _model(drift_per_m=(0.0, 0.0, 0.0)) == m


def test_up_and_downwind_asymmetry():
    w = 20.0
    m = _model(drift_per_m=(w, 0.0, 0.0), drift_eps_per_m=1e-6)
    d = 0.1
    down, up, cross = m.predict_offsets(np.array([[d, 0, 0], [-d, 0, 0], [0, d, 0]]))
    iso = m.predict(d)
    assert down == pytest.approx(iso, abs=1e-4)  # straight downwind: no change
    assert up == pytest.approx(iso - 2.0 * w * d * K, abs=1e-4)  # 2 |w| d (10 / ln 10) below
    assert cross == pytest.approx(iso - w * d * K, abs=1e-4)
    assert down - up == pytest.approx(2.0 * w * d * K, abs=1e-4)  # 17.4 dB at 10 cm
    # at the source the term vanishes
    assert m.drift_db(np.zeros((1, 3)))[0] == 0.0


def test_drift_matches_the_steady_advection_diffusion_mean():
    """The term is the log of the steady plume's exp((V . delta - |V| d) / (2 D)) in dB."""
    from oio_slam.sim.plumes import steady_point_source

    rng = np.random.default_rng(1)
    wind, diff = np.array([0.05, 0.02, 0.0]), 4e-3
    src = np.array([0.1, -0.2, 0.15])
    pts = src + _offsets(rng)
    c = steady_point_source(pts, src, 1.0, diff, wind, 1e-4)
    c0 = steady_point_source(pts, src, 1.0, diff, np.zeros(3), 1e-4)
    m = _model(drift_per_m=tuple(wind / (2 * diff)), drift_eps_per_m=1e-9)
    np.testing.assert_allclose(m.drift_db(pts - src), 10 * np.log10(c / c0), atol=1e-6)


@pytest.mark.parametrize("drift", [(0.0, 0.0, 0.0), (12.0, -3.0, 0.0), (0.02, 0.0, 0.01)])
def test_jacobians_against_finite_differences(drift):
    rng = np.random.default_rng(2)
    m = _model(drift_per_m=drift)
    src = np.array([0.05, -0.25, 0.12])
    sensors = src + _offsets(rng, 30)
    a, n = -9.0, 1.7
    w = np.asarray(drift, dtype=np.float64)

    def f(src_, a_, n_, w_):
        return m.predict_offsets(sensors - src_, a_, n=n_, drift_per_m=w_)

    jac = m.predict_jacobians(sensors - src, a, n=n)
    np.testing.assert_allclose(jac.pred_db, f(src, a, n, w), rtol=0, atol=1e-12)
    h = 1e-6
    e = np.eye(3)
    num_src = np.column_stack(
        [(f(src + h * e[k], a, n, w) - f(src - h * e[k], a, n, w)) / (2 * h) for k in range(3)]
    )
    num_w = np.column_stack(
        [(f(src, a, n, w + h * e[k]) - f(src, a, n, w - h * e[k])) / (2 * h) for k in range(3)]
    )
    np.testing.assert_allclose(jac.d_source, num_src, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(jac.d_drift, num_w, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(jac.d_a, (f(src, a + h, n, w) - f(src, a - h, n, w)) / (2 * h))
    np.testing.assert_allclose(
        jac.d_n, (f(src, a, n + h, w) - f(src, a, n - h, w)) / (2 * h), rtol=1e-6, atol=1e-6
    )


def test_the_smoothed_magnitude_is_differentiable_at_zero_drift():
    """At w = 0 the drift Jacobian is the linear part (10 / ln 10) delta: |w|_s has a zero
    gradient there, and one-sided differences agree."""
    rng = np.random.default_rng(3)
    m = _model()
    delta = _offsets(rng, 10)
    jac = m.predict_jacobians(delta)
    np.testing.assert_allclose(jac.d_drift, K * delta, rtol=1e-12)
    h = 1e-7
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        plus = (m.predict_offsets(delta, drift_per_m=e) - m.predict_offsets(delta)) / h
        minus = (m.predict_offsets(delta) - m.predict_offsets(delta, drift_per_m=-e)) / h
        np.testing.assert_allclose(plus, minus, atol=1e-5)


def test_coincident_sensor_and_source_has_finite_jacobians():
    m = _model(drift_per_m=(10.0, 0.0, 0.0), near_field_m=0.0)
    jac = m.predict_jacobians(np.zeros((2, 3)))
    for arr in (jac.pred_db, jac.d_source, jac.d_n, jac.d_drift):
        assert np.all(np.isfinite(arr))
    np.testing.assert_array_equal(jac.d_drift, 0.0)
    # the clamped log-distance part contributes no direction; the drift's linear part remains
    np.testing.assert_allclose(jac.d_source, np.tile([-10.0 * K, 0.0, 0.0], (2, 1)))


def test_bad_drift_is_a_config_error():
    with pytest.raises(ConfigError, match="drift_per_m"):
        _model(drift_per_m=(1.0, 2.0))
    with pytest.raises(ConfigError, match="drift_per_m"):
        _model(drift_per_m=(1.0, math.nan, 0.0))
    with pytest.raises(ConfigError, match="drift_eps_per_m"):
        _model(drift_eps_per_m=0.0)
    with pytest.raises(MeasurementError, match="drift"):
        _model().drift_db(np.zeros((1, 3)), drift_per_m=(1.0, 2.0))
    # a list from a TOML table becomes a tuple
    assert _model(drift_per_m=[1, 0, 0]).drift_per_m == (1.0, 0.0, 0.0)


def test_drift_fit_recovers_the_model_that_drew_the_readings():
    from oio_slam.models.rssi import fit_log_distance_drift

    rng = np.random.default_rng(8)
    truth = _model(a_db=-8.0, n=1.7, sigma_db=3.0, drift_per_m=(14.0, -4.0, 0.0))
    delta = _offsets(rng, 3000)
    z = truth.predict_offsets(delta) + truth.sigma_db * rng.standard_normal(len(delta))
    z = np.maximum(z, truth.censor_db)  # non-detections reported at the level
    assert np.count_nonzero(z <= truth.censor_db) > 300  # censoring matters here
    start = _model(a_db=-15.0, n=2.4, sigma_db=8.0)
    fit = fit_log_distance_drift(delta, z, start)
    se = np.sqrt(np.diag(fit.cov))
    assert abs(fit.a_db - truth.a_db) < 4 * se[0]
    assert abs(fit.n - truth.n) < 4 * se[1]
    np.testing.assert_allclose(fit.drift_per_m[:2], truth.drift_per_m[:2], atol=4 * se[2:4].max())
    assert fit.drift_per_m[2] == 0.0  # horizontal by default
    assert fit.sigma_db == pytest.approx(3.0, rel=0.05)
    model = fit.to_model(start)
    assert model.drift_per_m == fit.drift_per_m and model.near_field_m == start.near_field_m


def test_drift_fit_rejects_bad_input():
    from oio_slam.models.rssi import fit_log_distance_drift

    with pytest.raises(MeasurementError, match="offsets"):
        fit_log_distance_drift(np.zeros((5, 3)), np.zeros(6), _model())
    with pytest.raises(MeasurementError, match="finite"):
        fit_log_distance_drift(np.full((6, 3), np.nan), np.zeros(6), _model())
