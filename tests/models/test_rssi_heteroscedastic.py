"""The residual sigma's growth with distance: RssiModel.sigma_at / factor_sigma_at and its fit."""

import math

import numpy as np
import pytest

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.models.rssi import LogDistanceFit, RssiModel, fit_log_distance, still_time_s


def test_constant_without_a_near_sigma():
    m = RssiModel(sigma_db=5.0, correlation_readings=4.0)
    assert not m.heteroscedastic
    assert m.sigma_at(0.0) == 5.0
    np.testing.assert_array_equal(m.sigma_at(np.array([0.0, 0.3])), [5.0, 5.0])
    assert m.factor_sigma_at(0.1) == pytest.approx(m.factor_sigma_db)


def test_sigma_grows_from_near_to_far():
    m = RssiModel(sigma_db=6.0, sigma_near_db=1.0, sigma_length_m=0.1, correlation_readings=9.0)
    assert m.sigma_at(0.0) == pytest.approx(1.0)
    assert m.sigma_at(10.0) == pytest.approx(6.0)
    # at d = ell the growth factor is 1 - 1/e
    g = 1.0 - math.exp(-1.0)
    assert m.sigma_at(0.1) == pytest.approx(math.sqrt(1.0 + 35.0 * g))
    d = np.linspace(0.0, 0.5, 11)
    s = m.sigma_at(d)
    assert np.all(np.diff(s) > 0)
    # float and array paths agree
    assert s[3] == pytest.approx(m.sigma_at(float(d[3])))
    # factor sigma: correlation counted, evaluated at the root of the expected squared distance
    assert m.factor_sigma_at(0.0, 0.01) == pytest.approx(3.0 * m.sigma_at(0.1))
    np.testing.assert_allclose(m.factor_sigma_at(d, 0.0), 3.0 * s)


@pytest.mark.parametrize(
    "kw",
    [
        {"sigma_near_db": -1.0},
        {"sigma_near_db": 7.0},  # above sigma_db
        {"sigma_near_db": 1.0, "sigma_length_m": 0.0},
        {"sigma_near_db": float("nan")},
    ],
)
def test_rejects_bad_parameters(kw):
    with pytest.raises(ConfigError):
        RssiModel(sigma_db=6.0, **kw)


def _synthetic(rng, n=3000):
    truth = RssiModel(
        a_db=-13.0,
        n=2.0,
        sigma_db=7.0,
        sigma_near_db=1.2,
        sigma_length_m=0.12,
        near_field_m=0.03,
        detect_ppm=0.01,
    )
    d = np.exp(rng.uniform(np.log(0.005), np.log(0.6), n))
    y = truth.predict(d) + rng.normal(size=n) * truth.sigma_at(d)
    c = truth.censor_db
    y = np.where(y <= c, c - 1.0, y)
    return truth, d, y


def test_fit_recovers_a_known_growth_and_near_field():
    truth, d, y = _synthetic(np.random.default_rng(0))
    fit = fit_log_distance(
        d, y, near_field_m=0.05, detect_ppm=0.01, heteroscedastic=True, fit_near_field=True
    )
    assert fit.a_db == pytest.approx(truth.a_db, abs=3 * math.sqrt(fit.cov[0, 0]))
    assert fit.n == pytest.approx(truth.n, abs=3 * math.sqrt(fit.cov[1, 1]))
    assert fit.sigma_db == pytest.approx(7.0, rel=0.05)
    assert fit.sigma_near_db == pytest.approx(1.2, rel=0.15)
    assert fit.sigma_length_m == pytest.approx(0.12, rel=0.15)
    assert fit.near_field_m == pytest.approx(0.03, rel=0.15)
    # the constant fit of the same readings averages near and far into one sigma
    flat = fit_log_distance(d, y, near_field_m=0.03, detect_ppm=0.01)
    assert flat.sigma_near_db == 0.0
    assert 1.2 < flat.sigma_db < 7.0


def test_fit_round_trips_through_toml_and_to_model():
    _, d, y = _synthetic(np.random.default_rng(1), n=800)
    fit = fit_log_distance(d, y, near_field_m=0.03, detect_ppm=0.01, heteroscedastic=True)
    back = LogDistanceFit.from_toml(fit.to_toml())
    assert back.sigma_near_db == pytest.approx(fit.sigma_near_db)
    assert back.sigma_length_m == pytest.approx(fit.sigma_length_m)
    m = back.to_model()
    assert m.heteroscedastic and m.sigma_at(0.0) == pytest.approx(fit.sigma_near_db)
    # a constant fit writes no growth keys, and reads back constant
    flat = fit_log_distance(d, y, near_field_m=0.03, detect_ppm=0.01)
    assert "sigma_near_db" not in flat.to_toml()
    assert not LogDistanceFit.from_toml(flat.to_toml()).to_model().heteroscedastic


def test_fit_near_field_needs_a_start():
    _, d, y = _synthetic(np.random.default_rng(2), n=200)
    with pytest.raises(MeasurementError, match="near_field_m"):
        fit_log_distance(d, y, detect_ppm=0.01, heteroscedastic=True, fit_near_field=True)


def test_moving_readings_keep_the_far_sigma():
    m = RssiModel(sigma_db=6.0, sigma_near_db=1.0, sigma_length_m=0.1, settle_s=4.0)
    assert m.sigma_at(0.0, 3.9) == 6.0
    assert m.sigma_at(0.0, 4.0) == pytest.approx(1.0)
    out = m.sigma_at(np.array([0.0, 0.0, 0.3]), np.array([0.0, 10.0, 10.0]))
    np.testing.assert_allclose(out, [6.0, 1.0, m.sigma_at(0.3)])
    assert m.factor_sigma_at(0.0, 0.0, 0.0) == pytest.approx(m.factor_sigma_db)


def test_still_time():
    t = np.arange(6.0)
    p = np.zeros((6, 3))
    p[:2, 0] = [0.10, 0.05]  # moving, then held from t = 2 on
    p[2:, 0] = 0.001 * np.arange(4)  # encoder jitter within the radius
    assert still_time_s(t, p, 0.005) == pytest.approx(3.0)
    assert still_time_s(t, np.zeros((6, 3)), 0.005) == pytest.approx(5.0)
    assert still_time_s(t[:1], p[:1], 0.005) == 0.0
    with pytest.raises(MeasurementError):
        still_time_s(t, p[:3], 0.005)


def test_fit_learns_the_near_sigma_from_settled_readings_only():
    rng = np.random.default_rng(3)
    truth, d, y = _synthetic(rng, n=3000)
    still = np.where(rng.random(d.size) < 0.5, 10.0, 0.0)
    # moving readings: the far sigma at every distance
    moving = still < 4.0
    y = np.where(moving, truth.predict(d) + rng.normal(size=d.size) * 7.0, y)
    y = np.maximum(y, truth.censor_db - 1.0)
    fit = fit_log_distance(
        d, y, near_field_m=0.03, detect_ppm=0.01, heteroscedastic=True, still_s=still
    )
    assert fit.sigma_near_db == pytest.approx(1.2, rel=0.25)
    assert fit.sigma_db == pytest.approx(7.0, rel=0.06)
    # taking every reading as settled mixes the moving ones in: a larger near sigma
    mixed = fit_log_distance(d, y, near_field_m=0.03, detect_ppm=0.01, heteroscedastic=True)
    assert mixed.sigma_near_db > 1.5 * fit.sigma_near_db
