"""AR(1) RSSI factors: the model's coefficients, the prewhitened residual against its
definition, Jacobians against numerical derivatives, the chunk form against the per-reading
form, degenerate and bad input."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, L, N, X
from gtsam.utils.numerical_derivative import (
    numericalDerivative41,
    numericalDerivative42,
    numericalDerivative43,
    numericalDerivative44,
)

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.factors import Ar1Rows, rssi_ar1_batch_factor, rssi_ar1_factor, rssi_factor
from oio_slam.models.rssi import AR1_MIN_COEFFICIENT, RssiModel

MOUNT = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.02, 0.10]))
UNIT = gtsam.noiseModel.Unit.Create(1)


def _model(**kw) -> RssiModel:
    base = {"a_db": -10.0, "n": 1.7, "sigma_db": 2.0, "near_field_m": 0.03, "min_range_m": 1e-3}
    return RssiModel(**(base | {"correlation_readings": 9.0, "residual_model": "ar1"} | kw))


def _pose(rng: np.random.Generator) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1.0, 3)), rng.normal(0, 0.3, 3))


def test_ar1_coefficients_from_the_integrated_correlation_time():
    m = _model(correlation_readings=9.0)
    assert m.ar1 and math.isclose(m.ar1_phi, 0.8)
    # an AR(1) sequence with this phi has the calibrated integrated time (1 + phi) / (1 - phi)
    assert math.isclose((1 + m.ar1_phi) / (1 - m.ar1_phi), m.correlation_readings)
    assert math.isclose(m.ar1_coefficient(3), 0.8**3)
    assert math.isclose(m.ar1_sigma_db(0.8), 2.0 * 0.6)
    assert m.ar1_sigma_db(0.0) == m.sigma_db
    gap = math.ceil(math.log(AR1_MIN_COEFFICIENT) / math.log(0.8)) + 1
    assert m.ar1_coefficient(gap) == 0.0  # a new chain
    assert _model(correlation_readings=1.0).ar1_phi == 0.0
    with pytest.raises(MeasurementError):
        m.ar1_coefficient(0)
    with pytest.raises(ConfigError, match="residual_model"):
        _model(residual_model="ar2")
    assert not RssiModel().ar1  # the inflated model unless asked


def _values(rng, n_key=None) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(0), _pose(rng))
    v.insert(L(0), rng.normal(0, 0.3, 3))
    v.insert(A(0), np.array([rng.normal(-10.0, 2.0)]))
    if n_key is not None:
        v.insert(n_key, np.array([1.7 + rng.normal(0, 0.1)]))
    return v


def test_residual_is_the_prewhitening_of_two_plain_residuals():
    rng = np.random.default_rng(0)
    m = _model()
    for _ in range(20):
        v = _values(rng)
        p_prev = rng.normal(0, 0.3, 3)
        z, zp, c = -14.0 + rng.normal(), -12.0 + rng.normal(), 0.8**2
        f = rssi_ar1_factor((X(0), L(0), A(0)), z, m, UNIT, MOUNT, (p_prev, zp, c))
        plain = rssi_factor((X(0), L(0), A(0)), z, m, UNIT, MOUNT)
        lm, a = v.atPoint3(L(0)), v.atVector(A(0))[0]
        r_prev = m.predict(float(np.linalg.norm(lm - p_prev)), a) - zp
        expect = plain.unwhitenedError(v)[0] - c * r_prev
        assert f.unwhitenedError(v)[0] == pytest.approx(expect, abs=1e-9)


@pytest.mark.parametrize("with_n", [False, True])
def test_jacobians_match_numerical_derivatives(with_n):
    rng = np.random.default_rng(1)
    m = _model()
    nk = N(0) if with_n else None
    keys = (X(0), L(0), A(0)) + ((nk,) if with_n else ())
    for _ in range(15):
        v = _values(rng, nk)
        f = rssi_ar1_factor(keys, -15.0, m, UNIT, MOUNT, (rng.normal(0, 0.3, 3), -13.0, 0.64))
        J = f.linearize(v).jacobian()[0]
        x, lm, a = v.atPose3(X(0)), v.atPoint3(L(0)), v.atVector(A(0))
        n = v.atVector(nk) if with_n else np.array([1.7])

        def err(x_, l_, a_, n_, f=f, nk=nk):
            vv = gtsam.Values()
            vv.insert(X(0), x_)
            vv.insert(L(0), l_)
            vv.insert(A(0), a_)
            if nk is not None:
                vv.insert(nk, n_)
            return f.unwhitenedError(vv)

        num = [
            numericalDerivative41(err, x, lm, a, n),
            numericalDerivative42(err, x, lm, a, n),
            numericalDerivative43(err, x, lm, a, n),
        ]
        if with_n:
            num.append(numericalDerivative44(err, x, lm, a, n))
        np.testing.assert_allclose(J, np.hstack(num), rtol=1e-5, atol=1e-6)


def test_coincident_source_gives_finite_residual_and_zero_geometric_jacobian():
    m = _model(near_field_m=0.0, min_range_m=0.005)
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3())
    p = MOUNT.translation()
    v.insert(L(0), p)  # the source on the sensor and on the previous position
    v.insert(A(0), np.array([-10.0]))
    f = rssi_ar1_factor((X(0), L(0), A(0)), -8.0, m, UNIT, MOUNT, (p, -9.0, 0.5))
    J = f.linearize(v).jacobian()[0]
    assert np.all(np.isfinite(J))
    np.testing.assert_array_equal(J[0, :9], 0.0)
    assert J[0, 9] == pytest.approx(0.5)  # d/dA = 1 - c


def test_bad_input_is_refused():
    m = _model(detect_ppm=0.01)
    ok = (np.zeros(3), -10.0, 0.5)
    keys = (X(0), L(0), A(0))
    with pytest.raises(MeasurementError, match="non-detection"):
        rssi_ar1_factor(keys, -40.0, m, UNIT, MOUNT, ok)  # below censor_db
    with pytest.raises(MeasurementError, match="coefficient"):
        rssi_ar1_factor(keys, -10.0, m, UNIT, MOUNT, (np.zeros(3), -10.0, 1.0))
    with pytest.raises(MeasurementError, match="finite"):
        rssi_ar1_factor(keys, math.nan, m, UNIT, MOUNT, ok)
    with pytest.raises(MeasurementError, match="keys"):
        rssi_ar1_factor((X(0), L(0)), -10.0, m, UNIT, MOUNT, ok)
    with pytest.raises(MeasurementError, match="coefficient"):
        _rows(np.random.default_rng(0), 3, coefficient=np.array([0.0, 1.2, 0.3]))


def _rows(rng, m, **kw) -> Ar1Rows:
    base = {
        "positions_m": rng.normal(0, 0.3, (m, 3)),
        "rssi_db": rng.normal(-14.0, 2.0, m),
        "prev_positions_m": rng.normal(0, 0.3, (m, 3)),
        "prev_rssi_db": rng.normal(-14.0, 2.0, m),
        "coefficient": np.where(np.arange(m) % 3 == 0, 0.0, 0.8 ** (1 + np.arange(m) % 3)),
        "sigma_db": rng.uniform(0.8, 2.0, m),
        "kernel_k": np.full(m, 1e6),  # a kernel that never acts: the plain whitened residual
    }
    return Ar1Rows(**(base | kw))


@pytest.mark.parametrize("with_n", [False, True])
def test_chunk_rows_equal_per_reading_factors_at_fixed_positions(with_n):
    """Each chunk row is the per-reading factor whitened by its own sigma, with the pose
    replaced by its sensor position; the chunk's Jacobians match numerical derivatives."""
    rng = np.random.default_rng(2)
    m = _model()
    rows = _rows(rng, 7)
    keys = (L(0), A(0)) + ((N(0),) if with_n else ())
    f = rssi_ar1_batch_factor(keys, rows, m)
    v = gtsam.Values()
    v.insert(L(0), np.array([0.1, 0.2, 0.05]))
    v.insert(A(0), np.array([-9.0]))
    if with_n:
        v.insert(N(0), np.array([1.6]))
    e = f.unwhitenedError(v)
    n_val = 1.6 if with_n else None
    lm, a = v.atPoint3(L(0)), -9.0
    for q in range(7):
        r = m.predict(float(np.linalg.norm(lm - rows.positions_m[q])), a, n=n_val)
        rp = m.predict(float(np.linalg.norm(lm - rows.prev_positions_m[q])), a, n=n_val)
        c = rows.coefficient[q]
        expect = ((r - rows.rssi_db[q]) - c * (rp - rows.prev_rssi_db[q])) / rows.sigma_db[q]
        assert e[q] == pytest.approx(expect, abs=1e-9)
    J = f.linearize(v).jacobian()[0]
    h = 1e-6
    cols = []
    for key, dim in [(L(0), 3), (A(0), 1)] + ([(N(0), 1)] if with_n else []):
        for d in range(dim):
            vp, vm = gtsam.Values(v), gtsam.Values(v)
            if key == L(0):
                step = np.eye(3)[d] * h
                vp.update(key, v.atPoint3(key) + step)
                vm.update(key, v.atPoint3(key) - step)
            else:
                vp.update(key, v.atVector(key) + h)
                vm.update(key, v.atVector(key) - h)
            cols.append((f.unwhitenedError(vp) - f.unwhitenedError(vm)) / (2 * h))
    np.testing.assert_allclose(J, np.column_stack(cols), rtol=1e-5, atol=1e-6)


def test_chunk_non_detection_rows_are_one_sided():
    m = _model(detect_ppm=0.01)
    c_db = m.censor_db
    assert c_db is not None
    rng = np.random.default_rng(3)
    rows = _rows(
        rng,
        2,
        rssi_db=np.array([c_db - 5.0, c_db - 5.0]),
        coefficient=np.zeros(2),
        positions_m=np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]),
    )
    f = rssi_ar1_batch_factor((L(0), A(0)), rows, m)
    v = gtsam.Values()
    v.insert(L(0), np.array([0.02, 0.0, 0.0]))  # near row 0 (predicts a detection), far from 1
    v.insert(A(0), np.array([-10.0]))
    e = f.unwhitenedError(v)
    J = f.linearize(v).jacobian()[0]
    pred0 = m.predict(0.02, -10.0)
    assert e[0] == pytest.approx((pred0 - c_db) / rows.sigma_db[0])
    assert e[1] == 0.0 and np.all(J[1] == 0.0)
