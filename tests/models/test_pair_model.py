"""The pair model (oio_slam.models.pair): its rows as linear combinations of the two sensors'
log-distance predictions, their exact Jacobians against numerical derivatives, the
difference's invariance to the source strength, and the noise's validation."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.models.pair import PAIR_ROWS, SINGLE_ROW, PairModel, PairNoise, pair_rows
from oio_slam.models.rssi import RssiModel

MODEL = RssiModel(a_db=-13.4, n=1.9, sigma_db=6.0, near_field_m=0.02, detect_ppm=10**-0.5 - 0.01)
NOISE = PairNoise(
    common_sigma_db=5.0,
    common_correlation_readings=4.0,
    difference_sigma_db=0.8,
    difference_correlation_readings=9.0,
    difference_offset_sigma_db=0.3,
)
PAIR = PairModel(MODEL, NOISE)
SOURCE = np.array([0.10, -0.28, 0.15])
SENSORS = np.array([[0.14, -0.22, 0.18], [0.14, -0.19, 0.18]])  # 3 cm apart


def _stacked(source, sensors, a, b):
    return PAIR.predict(source, sensors, a, b).pred_db


def _numerical(f, x, eps=1e-6):
    x = np.asarray(x, dtype=np.float64)
    out = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx.flat[i] = eps
        out.append((f(x + dx) - f(x - dx)) / (2 * eps))
    return np.array(out).T


def test_rows_are_the_stated_linear_combinations():
    h = np.array([MODEL.predict(float(np.linalg.norm(SOURCE - s)), 0.0) for s in SENSORS])
    a, b = -11.0, 0.4
    pp = PAIR.predict(SOURCE, SENSORS, a, b)
    np.testing.assert_allclose(pp.pred_db, PAIR_ROWS @ np.array([h[0], h[1], a, b]), rtol=1e-14)
    # one reading is (1, 0, 1, 0): the range model's own prediction
    np.testing.assert_allclose(
        SINGLE_ROW @ np.array([h[0], h[1], a, b]),
        MODEL.predict(float(np.linalg.norm(SOURCE - SENSORS[0])), a),
        rtol=1e-14,
    )
    np.testing.assert_allclose(PAIR.observe(-20.0, -23.0), [-21.5, 3.0])
    mean, diff = pair_rows(np.array([1.0, 2.0]), np.array([3.0, 5.0]), 10.0, 1.0)
    np.testing.assert_allclose(mean, [12.0, 13.5])
    np.testing.assert_allclose(diff, [-1.0, -2.0])


def test_jacobians_match_numerical_derivatives():
    a, b = -12.0, 0.25
    pp = PAIR.predict(SOURCE, SENSORS, a, b)
    np.testing.assert_allclose(
        pp.d_source, _numerical(lambda s: _stacked(s, SENSORS, a, b), SOURCE), rtol=1e-6
    )
    for i in range(2):

        def moved(p, i=i):
            s = SENSORS.copy()
            s[i] = p
            return _stacked(SOURCE, s, a, b)

        np.testing.assert_allclose(
            pp.d_sensors[:, i, :], _numerical(moved, SENSORS[i]), rtol=1e-6, atol=1e-9
        )
    np.testing.assert_allclose(
        pp.d_a, _numerical(lambda v: _stacked(SOURCE, SENSORS, v[0], b), [a]).ravel(), atol=1e-8
    )
    np.testing.assert_allclose(
        pp.d_b, _numerical(lambda v: _stacked(SOURCE, SENSORS, a, v[0]), [b]).ravel(), atol=1e-8
    )
    # the mean row's gradient is the average of the two readings', the difference's their
    # difference
    g = np.array(
        [MODEL.gradient_at(SOURCE - s, float(np.linalg.norm(SOURCE - s))) for s in SENSORS]
    )
    np.testing.assert_allclose(pp.d_source, [0.5 * (g[0] + g[1]), g[0] - g[1]], rtol=1e-14)


def test_difference_is_invariant_to_the_strength():
    rng = np.random.default_rng(0)
    for _ in range(20):
        src = SOURCE + rng.normal(0, 0.1, 3)
        lo = PAIR.predict(src, SENSORS, -30.0, 0.2)
        hi = PAIR.predict(src, SENSORS, 5.0, 0.2)
        assert lo.pred_db[1] == hi.pred_db[1]
        assert hi.pred_db[0] - lo.pred_db[0] == pytest.approx(35.0)
        assert lo.d_a[1] == 0.0 and lo.d_b[0] == 0.0


def test_near_the_source_the_difference_carries_range():
    # across 3 cm at 3-6 cm from the source the two predictions differ by several dB
    sensors = np.array([[0.0, 0.03, 0.0], [0.0, 0.06, 0.0]])
    diff = PairModel(RssiModel(n=1.9), NOISE).predict(np.zeros(3), sensors, 0.0).pred_db[1]
    assert 5.0 < diff < 6.5


def test_sigmas_and_the_implied_reading_covariance():
    np.testing.assert_allclose(NOISE.row_sigmas_db, [5.0 * 2.0, 0.8 * 3.0])
    var, rho = NOISE.reading_covariance
    sc, sd = 10.0, 2.4
    # r0 = m + e / 2, r1 = m - e / 2 with m, e independent
    assert var == pytest.approx(sc**2 + sd**2 / 4)
    assert rho * var == pytest.approx(sc**2 - sd**2 / 4)


def test_both_detected_and_bad_input():
    c = MODEL.censor_db
    assert c is not None
    assert PAIR.both_detected(c + 1.0, c + 0.5)
    assert not PAIR.both_detected(c, c + 3.0)
    assert not PAIR.both_detected(c + 3.0, c - 1.0)
    with pytest.raises(MeasurementError):
        PAIR.predict(SOURCE, np.array([[np.nan, 0, 0], [0, 0, 0]]), 0.0)
    with pytest.raises(ConfigError, match="isotropic"):
        PairModel(RssiModel(drift_per_m=(1.0, 0.0, 0.0)), NOISE)


@pytest.mark.parametrize(
    "kw",
    [
        {"common_sigma_db": 0.0, "difference_sigma_db": 1.0},
        {"common_sigma_db": 1.0, "difference_sigma_db": float("nan")},
        {"common_sigma_db": 1.0, "difference_sigma_db": 1.0, "common_correlation_readings": 0.5},
        {"common_sigma_db": 1.0, "difference_sigma_db": 1.0, "difference_offset_sigma_db": -1.0},
        {"common_sigma_db": "1", "difference_sigma_db": 1.0},
    ],
)
def test_noise_validation(kw):
    with pytest.raises(ConfigError):
        PairNoise(**kw)
    with pytest.raises(ConfigError, match="not a PairNoise"):
        PairNoise.from_dict({"common_sigma_db": 1.0, "difference_sigma_db": 1.0, "x": 1})
