"""rssi_pose_factor (one pose's readings in one factor, the online window's) against the
per-reading rssi_factor's it stands for, numerical Jacobians, repeated evaluations,
degenerate and bad input."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, L, N, X

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.factors import robust_noise, rssi_factor
from oio_slam.factors.rssi import PoseReadings, rssi_pose_factor
from oio_slam.models.rssi import RssiModel

MOUNTS = (
    gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.10])),
    gtsam.Pose3(gtsam.Rot3.Rx(0.3), np.array([0.0, 0.02, 0.10])),
)


def _model(censor_db=None) -> RssiModel:
    floor = 0.01 if censor_db is None else 0.5 * 10.0 ** (censor_db / 10.0)
    detect = 0.0 if censor_db is None else 10.0 ** (censor_db / 10.0) - floor
    return RssiModel(n=1.5, sigma_db=2.0, floor_ppm=floor, detect_ppm=detect, min_range_m=1e-3)


def _values(rng, with_n: bool) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.5, 3)), rng.normal(0, 0.2, 3)))
    for j in range(2):
        v.insert(L(j), rng.normal(0.3, 0.1, 3))
        v.insert(A(j), np.array([-10.0 - j]))
    if with_n:
        v.insert(N(0), np.array([1.4]))
    return v


def _readings(model, v, kernel, with_n, rng):
    """Five readings at X0 on landmarks 0 and 1 (one far off the prediction: beyond a huber
    kernel; under a detection level, one non-detection), each with its own sigma; returns
    the PoseReadings and the equal per-reading factors."""
    pr = PoseReadings(X(0), model, kernel, 1.5)
    single = []
    n_key = (N(0),) if with_n else ()
    pose = v.atPose3(X(0))
    for q, (j, i, off) in enumerate([(0, 0, 0.5), (1, 1, -1.0), (0, 1, 9.0), (1, 0, 0.0)]):
        p = pose.compose(MOUNTS[i]).translation()
        d = float(np.linalg.norm(v.atPoint3(L(j)) - p))
        z = model.predict(d, -10.0 - j) + off + 0.1 * q
        sigma = 1.5 + 0.5 * q
        pr.add(L(j), A(j), MOUNTS[i], z, sigma)
        noise = robust_noise(sigma, kernel, 1.5)
        single.append(rssi_factor((X(0), L(j), A(j)) + n_key, z, model, noise, MOUNTS[i]))
    if model.censor_db is not None:
        z = model.censor_db - 1.0
        pr.add(L(0), A(0), MOUNTS[0], z, 2.0)
        noise = robust_noise(2.0, kernel, 1.5)
        single.append(rssi_factor((X(0), L(0), A(0)) + n_key, z, model, noise, MOUNTS[0]))
    return pr, single


def _hessian(factors, v, keys) -> np.ndarray:
    g = gtsam.GaussianFactorGraph()
    for f in factors:
        g.push_back(f.linearize(v))
    ordering = gtsam.Ordering()
    for k in keys:
        ordering.push_back(k)
    return np.array(g.augmentedHessian(ordering))


@pytest.mark.parametrize("kernel", ["huber", "tukey", "gaussian"])
@pytest.mark.parametrize("with_n", [False, True])
@pytest.mark.parametrize("censor_db", [None, -4.0])
def test_pose_factor_is_its_readings_factors(kernel, with_n, censor_db):
    """Same error (the readings' robust losses) and the same Gaussian factor (the sum of
    their augmented information matrices) as one rssi_factor per reading."""
    rng = np.random.default_rng(3)
    model = _model(censor_db)
    v = _values(rng, with_n)
    pr, single = _readings(model, v, kernel, with_n, rng)
    f = rssi_pose_factor(pr, N(0) if with_n else None)
    keys = [X(0), L(0), A(0), L(1), A(1)] + ([N(0)] if with_n else [])
    assert list(f.keys()) == keys
    want = sum(s.error(v) for s in single)
    assert want > 0.0 and f.error(v) == pytest.approx(want, rel=1e-13)
    got, ref = _hessian([f], v, keys), _hessian(single, v, keys)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    # the landmarks' blocks are apart: no reading couples (L0, A0) with (L1, A1)
    assert np.all(got[6:10, 10:14] == 0.0) and np.all(ref[6:10, 10:14] == 0.0)


def test_pose_factor_jacobians_match_numerical_derivative():
    """Its whitened rows (least squares: no kernel weight) against central differences under
    GTSAM's retraction of each variable."""
    rng = np.random.default_rng(5)
    model = _model()
    v = _values(rng, True)
    pr, _ = _readings(model, v, "gaussian", True, rng)
    f = rssi_pose_factor(pr, N(0))
    lin = f.linearize(v)
    keys = list(f.keys())

    def rows(values: gtsam.Values) -> np.ndarray:
        return -np.array(f.linearize(values).jacobian()[1])  # the factor's rows r: b = -r

    jac = np.array(lin.jacobian()[0])
    h, col0 = 1e-6, 0
    for key in keys:
        c = chr(gtsam.Symbol(key).chr())
        dim = {"x": 6, "l": 3}.get(c, 1)
        num = np.zeros((len(pr.rows), dim))
        for col in range(dim):
            dx = np.zeros(dim)
            dx[col] = h
            moved = []
            for sgn in (1.0, -1.0):
                vals = gtsam.Values(v)
                if c == "x":
                    vals.update(key, v.atPose3(key).retract(sgn * dx))
                elif c == "l":
                    vals.update(key, v.atPoint3(key) + sgn * dx)
                else:
                    vals.update(key, v.atVector(key) + sgn * dx)
                moved.append(rows(vals))
            num[:, col] = (moved[0] - moved[1]) / (2 * h)
        np.testing.assert_allclose(jac[:, col0 : col0 + dim], num, atol=1e-6)
        assert np.any(num != 0.0)
        col0 += dim


def test_repeated_evaluations_equal_fresh_ones():
    """Any sequence of error and linearize calls at several values gives what a fresh factor
    gives at each (the kept evaluations are keyed by the values)."""
    rng = np.random.default_rng(2)
    model = _model()
    vs = [_values(rng, False) for _ in range(3)]

    def make() -> gtsam.CustomFactor:
        return rssi_pose_factor(_readings(model, vs[0], "huber", False, rng)[0])

    f = make()
    for i, what in [(0, "e"), (0, "l"), (1, "e"), (0, "e"), (2, "l"), (1, "l"), (0, "l"), (2, "e")]:
        fresh = make()
        if what == "e":
            assert f.error(vs[i]) == fresh.error(vs[i])
        else:
            got, want = f.linearize(vs[i]).jacobian(), fresh.linearize(vs[i]).jacobian()
            np.testing.assert_array_equal(np.array(got[0]), np.array(want[0]))
            np.testing.assert_array_equal(np.array(got[1]), np.array(want[1]))
    assert len({f.error(v) for v in vs}) == 3


def test_coincident_source_is_finite_with_zero_geometric_jacobians():
    """A sensor on the landmark: a finite error, and no direction to it in the Jacobians."""
    model = _model()
    pose = gtsam.Pose3()
    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(L(0), pose.compose(MOUNTS[0]).translation())
    v.insert(A(0), np.array([-10.0]))
    pr = PoseReadings(X(0), model, "huber", 1.5)
    pr.add(L(0), A(0), MOUNTS[0], -3.0, 2.0)
    f = rssi_pose_factor(pr)
    assert np.isfinite(f.error(v))
    J = np.array(f.linearize(v).jacobian()[0])
    assert np.all(np.isfinite(J)) and np.all(J[:, :9] == 0.0) and J[0, 9] != 0.0


def test_bad_input_is_refused():
    model = _model()
    pr = PoseReadings(X(0), model, "huber", 1.5)
    with pytest.raises(MeasurementError):
        rssi_pose_factor(pr)  # no readings
    with pytest.raises(MeasurementError):
        pr.add(L(0), A(0), MOUNTS[0], float("nan"), 2.0)
    with pytest.raises(MeasurementError):
        pr.add(L(0), A(0), MOUNTS[0], -5.0, 0.0)
    with pytest.raises(ConfigError):
        PoseReadings(X(0), model, "cauchy", 1.5)
    with pytest.raises(ConfigError):
        PoseReadings(X(0), model, "huber", 0.0)
