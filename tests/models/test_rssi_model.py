"""RSSI: paper conversion, log-distance model, range inverse with sigma, calibration fit, TOML."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.models.rssi import (
    LogDistanceFit,
    RssiModel,
    detected_residuals,
    fit_log_distance,
    paper_rssi,
    residual_correlation_time,
)


def test_frontend_names_are_the_model():
    from oio_slam.frontend import LogDistanceModel
    from oio_slam.frontend.rssi import RssiModel as FrontendRssiModel

    assert LogDistanceModel is RssiModel and FrontendRssiModel is RssiModel


def test_paper_rssi_inverts_and_negates():
    assert paper_rssi(2.0) == -0.5
    np.testing.assert_allclose(paper_rssi(np.array([1.0, 4.0])), [-1.0, -0.25])
    assert paper_rssi(10.0) > paper_rssi(1.5)  # larger value (closer) -> larger rssi
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(MeasurementError):
            paper_rssi(bad)


@settings(max_examples=100, deadline=None)
@given(
    a=st.floats(-20, 30),
    n=st.floats(0.5, 4.0),
    d=st.floats(0.01, 1.9),
)
def test_range_from_rssi_inverts_predict(a, n, d):
    m = RssiModel(a_db=a, n=n, sigma_db=2.0, max_range_m=2.0)
    r = m.range_from_rssi(m.predict(d))
    assert r.range_m == pytest.approx(d, rel=1e-9)
    assert not r.capped


def test_range_sigma_is_first_order_propagation():
    m = RssiModel(a_db=5.0, n=2.0, sigma_db=1.5)
    rssi = m.predict(0.3)
    eps = 1e-6
    dd = (m.range_from_rssi(rssi + eps).range_m - m.range_from_rssi(rssi - eps).range_m) / (2 * eps)
    r = m.range_from_rssi(rssi, meas_sigma_db=2.0)
    assert r.sigma_m == pytest.approx(abs(dd) * math.hypot(1.5, 2.0), rel=1e-6)
    # the Jacobian the estimator uses agrees with a numerical derivative of predict
    dr = m.slope(0.3)
    num = (m.predict(0.3 + eps) - m.predict(0.3 - eps)) / (2 * eps)
    assert dr == pytest.approx(num, rel=1e-6)
    assert m.predict(0.3, a_db=7.0) == pytest.approx(m.predict(0.3) + 2.0)


def test_weak_reading_is_capped_at_max_range():
    m = RssiModel(a_db=0.0, n=2.0, sigma_db=3.0, max_range_m=1.5)
    r = m.range_from_rssi(m.rssi_from_concentration(0.0))  # 10 log10(floor) = -20 dB -> 10 m
    assert r.capped and r.range_m == 1.5 and r.sigma_m <= 1.5
    far = m.range_from_rssi(-1e6)  # no overflow
    assert far.capped and math.isfinite(far.sigma_m)
    near = m.range_from_rssi(1e3)
    assert near.range_m == m.min_range_m and not near.capped
    with pytest.raises(MeasurementError):
        m.range_from_rssi(math.nan)


def test_rssi_from_concentration_and_its_sigma():
    m = RssiModel(floor_ppm=0.01)
    assert m.rssi_from_concentration(0.99) == pytest.approx(0.0)
    assert m.rssi_from_concentration(-1.0) == pytest.approx(-20.0)  # clipped at 0 ppm
    c, se = 2.0, 0.01
    num = (m.rssi_from_concentration(c + se) - m.rssi_from_concentration(c - se)) / 2
    assert m.rssi_sigma_from_concentration(c, se) == pytest.approx(num, rel=1e-4)


def _sweep(rng, a, n, sigma, n_per=20):
    d = np.repeat(np.geomspace(0.05, 1.0, 10), n_per)
    return d, a - 10 * n * np.log10(d) + rng.normal(0, sigma, d.size)


def test_fit_recovers_known_a_and_n():
    rng = np.random.default_rng(11)
    fit = fit_log_distance(*_sweep(rng, 8.0, 2.3, 1.5))
    se = np.sqrt(np.diag(fit.cov))
    assert abs(fit.a_db - 8.0) < 4 * se[0] and se[0] < 0.5
    assert abs(fit.n - 2.3) < 4 * se[1] and se[1] < 0.1
    assert fit.sigma_db == pytest.approx(1.5, rel=0.15)
    assert fit.n_samples == 200


def test_fit_covariance_is_calibrated():
    """Across 300 seeded sweeps the spread of (A, n) matches the reported covariance."""
    rng = np.random.default_rng(5)
    est, covs = [], []
    for _ in range(300):
        fit = fit_log_distance(*_sweep(rng, 3.0, 1.8, 2.0, n_per=3))
        est.append((fit.a_db, fit.n))
        covs.append(fit.cov)
    est = np.array(est)
    emp = np.cov(est.T)
    mean_cov = np.mean(covs, axis=0)
    np.testing.assert_allclose(np.diag(emp), np.diag(mean_cov), rtol=0.25)
    tol = 3 * np.sqrt(np.diag(mean_cov) / 300)
    assert np.all(np.abs(est.mean(axis=0) - [3.0, 1.8]) < tol)


def test_fit_from_simulated_concentrations_through_the_frontend_model():
    """Calibration data as the frontend produces it: c = S d^-n (ppm), lognormal noise."""
    rng = np.random.default_rng(2)
    m = RssiModel(floor_ppm=1e-3)
    d = np.repeat(np.geomspace(0.05, 0.8, 8), 10)
    c = 4.0 * d ** (-1.7) * np.exp(rng.normal(0, 0.2, d.size))
    fit = fit_log_distance(d, m.rssi_from_concentration(c))
    assert fit.a_db == pytest.approx(10 * math.log10(4.0), abs=0.3)
    assert fit.n == pytest.approx(1.7, abs=0.1)
    model = fit.to_model(floor_ppm=1e-3, max_range_m=2.0)
    assert model.range_from_rssi(
        model.rssi_from_concentration(4.0 * 0.3**-1.7)
    ).range_m == pytest.approx(0.3, rel=0.1)


def test_fit_toml_round_trip_and_errors():
    rng = np.random.default_rng(0)
    fit = fit_log_distance(*_sweep(rng, 1.0, 2.0, 1.0))
    back = LogDistanceFit.from_toml(fit.to_toml())
    assert back.a_db == fit.a_db and back.n == fit.n and back.sigma_db == fit.sigma_db
    assert back.correlation_readings == fit.correlation_readings == 1.0
    np.testing.assert_array_equal(back.cov, fit.cov)
    with pytest.raises(ConfigError):
        LogDistanceFit.from_toml("[log_distance_fit]\na_db = 1.0\n")
    with pytest.raises(ConfigError):
        LogDistanceFit.from_toml("not toml ===")


def test_fit_rejects_bad_calibration_data():
    with pytest.raises(MeasurementError):
        fit_log_distance([0.1, 0.2], [1.0, 0.0])
    with pytest.raises(MeasurementError):
        fit_log_distance([0.1, 0.1, 0.1], [1.0, 0.0, 2.0])
    with pytest.raises(MeasurementError):
        fit_log_distance([0.1, 0.0, 0.3], [1.0, 0.0, 2.0])
    with pytest.raises(MeasurementError):
        fit_log_distance([0.1, 0.2, 0.3], [1.0, math.nan, 2.0])
    with pytest.raises(MeasurementError):
        fit_log_distance([0.1, 0.2, 0.3], [1.0, 2.0])


def test_model_config_validation():
    for kwargs in (
        {"n": 0.0},
        {"sigma_db": -1.0},
        {"a_db": math.inf},
        {"min_range_m": 2.0, "max_range_m": 1.0},
        {"floor_ppm": 0.0},
        {"correlation_readings": 0.5},
        {"correlation_readings": math.nan},
    ):
        with pytest.raises(ConfigError):
            RssiModel(**kwargs)


def test_rssi_sigma_recovered_from_range_sigma():
    m = RssiModel(a_db=5.0, n=2.2, sigma_db=1.5)
    r = m.range_from_rssi(m.predict(0.4), meas_sigma_db=2.0)
    assert abs(m.slope(r.range_m)) * r.sigma_m == pytest.approx(math.hypot(1.5, 2.0))


def _ar1(rng, phi, n, sigma=1.0):
    """Stationary AR(1) with marginal 1-sigma `sigma`."""
    e = rng.normal(0.0, sigma * math.sqrt(1 - phi * phi), n)
    x = np.empty(n)
    x[0] = rng.normal(0.0, sigma)
    for i in range(1, n):
        x[i] = phi * x[i - 1] + e[i]
    return x


@pytest.mark.parametrize("phi", [0.0, 0.5, 0.8])
def test_correlation_time_of_ar1_matches_theory(phi):
    rng = np.random.default_rng(3)
    runs = [_ar1(rng, phi, 400) for _ in range(20)]
    tau = residual_correlation_time(np.concatenate(runs), np.repeat(np.arange(20), 400))
    assert tau == pytest.approx((1 + phi) / (1 - phi), rel=0.15)
    assert tau >= 1.0


def test_correlation_time_ignores_per_run_offsets_and_short_runs():
    """An offset per run is the source strength's business, not reading-to-reading correlation."""
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.normal(10.0 * k, 1.0, 300) for k in range(6)] + [np.array([5.0])])
    labels = np.concatenate([np.full(300, k) for k in range(6)] + [np.array([99])])
    assert residual_correlation_time(x, labels) < 1.2
    assert residual_correlation_time(np.zeros(10), np.zeros(10)) == 1.0
    with pytest.raises(MeasurementError):
        residual_correlation_time(np.zeros(4), np.zeros(3))


def test_effective_sigma_gives_the_spread_of_a_mean_of_correlated_readings():
    """What the estimator relies on: N correlated readings with per-reading sigma_eff treated as
    independent give the right variance of their mean."""
    rng = np.random.default_rng(8)
    phi, n, sigma = 0.8, 200, 2.0
    tau = residual_correlation_time(
        np.concatenate([_ar1(rng, phi, n, sigma) for _ in range(30)]), np.repeat(np.arange(30), n)
    )
    m = RssiModel(sigma_db=sigma, correlation_readings=tau)
    means = [(_ar1(rng, phi, n, sigma)).mean() for _ in range(600)]
    assert np.var(means) == pytest.approx(m.factor_sigma_db**2 / n, rel=0.25)
    assert np.var(means) > 3 * sigma**2 / n  # the independent-readings sigma is far too small


def test_fit_with_run_labels_measures_and_keeps_the_correlation():
    rng = np.random.default_rng(6)
    d = np.tile(np.geomspace(0.05, 1.0, 300), 8)
    r = 2.0 - 15.0 * np.log10(d) + np.concatenate([_ar1(rng, 0.7, 300, 3.0) for _ in range(8)])
    fit = fit_log_distance(d, r, runs=np.repeat(np.arange(8), 300))
    assert fit.correlation_readings == pytest.approx(1.7 / 0.3, rel=0.2)
    back = LogDistanceFit.from_toml(fit.to_toml())
    assert back.correlation_readings == fit.correlation_readings
    assert (
        back.to_model().factor_sigma_db
        == back.to_model().effective_sigma_db
        == pytest.approx(fit.sigma_db * math.sqrt(fit.correlation_readings))
    )
    # calibration files written before the field existed read as independent readings
    old = "\n".join(line for line in fit.to_toml().splitlines() if "correlation" not in line)
    assert LogDistanceFit.from_toml(old).correlation_readings == 1.0
    with pytest.raises(MeasurementError):
        fit_log_distance(d, r, runs=np.zeros(5))


def _censored_sweep(rng, a, n, sigma, floor_ppm=0.01, detect_ppm=0.01, d0=0.0):
    d = np.repeat(np.geomspace(0.05, 1.2, 12), 60)
    y = a - 10 * n * np.log10(np.hypot(d, d0)) + rng.normal(0, sigma, d.size)
    level = 10 * math.log10(floor_ppm + detect_ppm)
    return d, np.where(y <= level, 10 * math.log10(floor_ppm), y), level


def test_tobit_fit_recovers_the_curve_that_least_squares_bends():
    """Non-detections read as the floor value: the censored fit recovers A, n and sigma from
    what was detected and how often nothing was (with the floor close to the censored values'
    mean, least squares happens to be only slightly off here: measured, ~1.5 sigma in n)."""
    rng = np.random.default_rng(21)
    d, y, level = _censored_sweep(rng, -17.0, 2.2, 4.0)
    assert 0.1 < np.mean(y <= level) < 0.5  # a real share of non-detections
    tobit = fit_log_distance(d, y, detect_ppm=0.01)
    se = np.sqrt(np.diag(tobit.cov))
    assert tobit.n_censored == int(np.sum(y <= level))
    assert abs(tobit.a_db + 17.0) < 4 * se[0] and abs(tobit.n - 2.2) < 4 * se[1]
    assert tobit.sigma_db == pytest.approx(4.0, rel=0.1)
    back = LogDistanceFit.from_toml(tobit.to_toml())
    assert back.n_censored == tobit.n_censored and back.detect_ppm == 0.01
    m = back.to_model()
    assert m.censor_db == pytest.approx(level)
    assert RssiModel().censor_db is None


def test_tobit_covariance_matches_the_spread_over_seeds():
    rng = np.random.default_rng(22)
    est, covs = [], []
    for _ in range(60):
        d, y, _ = _censored_sweep(rng, -17.0, 2.2, 4.0)
        f = fit_log_distance(d[::3], y[::3], detect_ppm=0.01)
        est.append((f.a_db, f.n))
        covs.append(f.cov)
    np.testing.assert_allclose(
        np.var(np.array(est), axis=0, ddof=1), np.diag(np.mean(covs, axis=0)), rtol=0.4
    )


def test_near_field_model_fit_and_inverse():
    rng = np.random.default_rng(23)
    d, y, _ = _censored_sweep(rng, -8.0, 1.6, 2.0, d0=0.05)
    fit = fit_log_distance(d, y, near_field_m=0.05, detect_ppm=0.01)
    assert fit.n == pytest.approx(1.6, abs=0.05) and fit.near_field_m == 0.05
    m = fit.to_model()
    for r in (0.01, 0.05, 0.3):
        assert m.range_from_rssi(m.predict(r)).range_m == pytest.approx(r, rel=1e-6)
        h = 1e-6
        num = (m.predict(r + h) - m.predict(r - h)) / (2 * h)
        assert m.slope(r) == pytest.approx(num, rel=1e-5)
        est = m.range_from_rssi(m.predict(r))
        # the range sigma is the rssi sigma through the slope
        assert abs(m.slope(est.range_m)) * est.sigma_m == pytest.approx(m.sigma_db, rel=1e-6)
    # inside the near field the model saturates: a reading stronger than A - 10 n log10(d0)
    # maps to the closest range, not to a range below it
    assert m.range_from_rssi(m.predict(0.0) + 5.0).range_m == m.min_range_m
    with pytest.raises(ConfigError):
        RssiModel(near_field_m=-0.1)
    with pytest.raises(MeasurementError):
        fit_log_distance(d, y, detect_ppm=math.nan)


def test_detected_residuals_remove_the_truncation_offset():
    """Far from the source only high readings are detected: their plain residuals sit above the
    curve, which a slow sweep turns into spurious correlation; about the truncated-normal mean
    they are centred at every distance."""
    rng = np.random.default_rng(24)
    d, y, level = _censored_sweep(rng, -17.0, 2.2, 4.0)
    m = RssiModel(a_db=-17.0, n=2.2, sigma_db=4.0, detect_ppm=0.01)
    mask, r = detected_residuals(m, d, y)
    assert np.array_equal(mask, y > level)
    far = d[mask] > 0.7
    plain = y[mask] - m.predict(d[mask])
    assert plain[far].mean() > 1.0  # the truncation offset
    assert abs(r[far].mean()) < 0.5 and abs(r[~far].mean()) < 0.5
    # without a detection level: plain residuals of every reading
    mask0, r0 = detected_residuals(RssiModel(a_db=-17.0, n=2.2, sigma_db=4.0), d, y)
    assert mask0.all() and np.allclose(r0, y - (-17.0 - 22.0 * np.log10(d)))


# -- the measurement function: one clamp, scalar and vector paths, the censor-aware residual --


def _censoring_model(c_db: float = -15.0) -> RssiModel:
    floor = 0.5 * 10.0 ** (c_db / 10.0)
    return RssiModel(a_db=-5.0, n=1.7, floor_ppm=floor, detect_ppm=10.0 ** (c_db / 10.0) - floor)


def test_residual_is_one_sided_for_non_detections():
    plain = RssiModel()
    assert plain.residual(-3.0, -5.0) == (2.0, 1.0)
    m = _censoring_model()
    c = m.censor_db
    assert c == pytest.approx(-15.0, abs=1e-12)
    assert m.residual(-20.0, -30.0) == (0.0, 0.0)  # censored, predicted below: explained
    assert m.residual(-10.0, -30.0) == (-10.0 - c, 1.0)  # censored, predicted above: pred - c
    assert m.residual(-10.0, -12.0) == (2.0, 1.0)  # detected: exact
    r, dr = m.residual(np.array([-20.0, -10.0, -10.0]), np.array([-30.0, -30.0, -12.0]))
    np.testing.assert_array_equal(r, [0.0, -10.0 - c, 2.0])
    np.testing.assert_array_equal(dr, [0.0, 1.0, 1.0])
    assert m.is_censored(c) and not m.is_censored(c + 1e-9) and not plain.is_censored(-1e9)
    np.testing.assert_array_equal(m.is_censored(np.array([c - 1.0, c + 1.0])), [True, False])


@settings(max_examples=50, deadline=None)
@given(d=st.floats(0.0, 2.0), d0=st.sampled_from([0.0, 0.05]), n=st.floats(0.8, 3.0))
def test_scalar_and_vector_paths_agree_and_clamp_once(d, d0, n):
    m = RssiModel(a_db=-7.0, n=n, near_field_m=d0, min_range_m=0.005)
    de = max(math.hypot(d, d0), 0.005)
    assert m.d_eff(d) == de
    assert m.predict(d) == pytest.approx(float(m.predict(np.array([d]))[0]), rel=1e-15, abs=1e-12)
    assert m.predict(d) == pytest.approx(-7.0 - 10.0 * n * math.log10(de), rel=1e-15, abs=1e-12)
    assert m.predict_sq(np.array([d * d]))[0] == pytest.approx(m.predict(d), rel=1e-12, abs=1e-12)
    g, dg = m.profile_terms(np.array([[d, 0.0, 0.0]]))
    assert g[0] + m.a_db == pytest.approx(m.predict(d), rel=1e-12, abs=1e-12)
    if math.hypot(d, d0) < 0.005:
        assert m.slope(d) == 0.0 and np.all(m.gradient(np.array([[d, 0.0, 0.0]])) == 0.0)
    else:
        assert m.slope(d) == pytest.approx(float(m.slope(np.array([d]))[0]), rel=1e-12)
        # the gradient in the source position is the slope along the line of sight
        np.testing.assert_allclose(
            m.gradient(np.array([[d, 0.0, 0.0]]))[0], [m.slope(d), 0.0, 0.0], rtol=1e-9, atol=1e-12
        )
        np.testing.assert_allclose(dg[0], [m.slope(d), 0.0, 0.0], rtol=1e-9, atol=1e-12)
        h = 1e-7 * max(d, 1e-3)
        if d > h + 0.005:
            num = (m.predict(d + h) - m.predict(d - h)) / (2 * h)
            assert m.slope(d) == pytest.approx(num, rel=1e-4, abs=1e-6)


def test_factor_sigma_and_from_toml():
    fit = LogDistanceFit(
        a_db=-17.0,
        n=2.0,
        sigma_db=4.0,
        cov=np.eye(2),
        n_samples=10,
        correlation_readings=4.0,
        near_field_m=0.05,
        detect_ppm=0.01,
    )
    m = RssiModel.from_toml(fit.to_toml(), min_range_m=0.002)
    assert m.factor_sigma_db == 8.0 and m.effective_sigma_db == 8.0
    assert (m.a_db, m.n, m.near_field_m, m.detect_ppm, m.min_range_m) == (
        -17.0,
        2.0,
        0.05,
        0.01,
        0.002,
    )
    assert m.censor_db == pytest.approx(10.0 * math.log10(0.02))
    with pytest.raises(ConfigError):
        RssiModel.from_toml("[other]\n")


def test_packaged_calibrations_load():
    from importlib import resources

    base = resources.files("oio_slam") / "data" / "calibration"
    for name in ("mox.toml", "ec.toml"):
        m = RssiModel.from_toml((base / name).read_text())
        assert m.near_field_m == 0.05 and m.censor_db is not None and m.correlation_readings > 1.0
