"""RSSI factors over one RssiModel: vs the built-in range factor, vs numerical derivatives,
degenerate cases, near field and non-detections."""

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
from hypothesis import given, settings
from hypothesis import strategies as st

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.factors import rssi_batch_factor, rssi_factor
from oio_slam.models.rssi import RssiModel

OFFSET = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.02, 0.10]))
UNIT = gtsam.noiseModel.Unit.Create(1)


def _model(n=1.5, near_field_m=0.0, censor_db=None, min_range_m=1e-3, sigma_db=1.0) -> RssiModel:
    """The model of a factor under test; censor_db = 10 log10(floor + detect) (floor: half)."""
    floor = 0.01 if censor_db is None else 0.5 * 10.0 ** (censor_db / 10.0)
    detect = 0.0 if censor_db is None else 10.0 ** (censor_db / 10.0) - floor
    return RssiModel(
        n=n,
        sigma_db=sigma_db,
        near_field_m=near_field_m,
        floor_ppm=floor,
        detect_ppm=detect,
        min_range_m=min_range_m,
    )


def _f(z, noise, mount, *, n=1.5, n_key=None, **model_kw) -> gtsam.CustomFactor:
    """rssi_factor on (X0, L0, A0[, n_key]) with _model(n, **model_kw)."""
    keys = (X(0), L(0), A(0)) + ((n_key,) if n_key is not None else ())
    return rssi_factor(keys, z, _model(n, **model_kw), noise, mount)


def _bf(
    p, z, sigma, *, n=1.5, n_key=None, kernel="huber", kernel_k=2.0, **model_kw
) -> gtsam.CustomFactor:
    """rssi_batch_factor on (L0, A0[, n_key]) with _model(n, sigma_db=sigma, **model_kw)."""
    keys = (L(0), A(0)) + ((n_key,) if n_key is not None else ())
    return rssi_batch_factor(keys, p, z, _model(n, sigma_db=sigma, **model_kw), kernel, kernel_k)


def _random_pose(rng: np.random.Generator) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1.0, 3)), rng.normal(0, 0.3, 3))


def _values(pose, lm, a, n=None) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(L(0), lm)
    v.insert(A(0), np.array([a]))
    if n is not None:
        v.insert(N(0), np.array([n]))
    return v


def _jacobians(f, v) -> list[np.ndarray]:
    jf = f.linearize(v)
    Ab = jf.jacobian()[0]
    dims = [6, 3, 1, 1][: len(f.keys())]
    out, c = [], 0
    for d in dims:
        out.append(Ab[:, c : c + d])
        c += d
    return out


def test_error_matches_log_distance_model():
    rng = np.random.default_rng(0)
    pose = _random_pose(rng)
    lm = np.array([0.3, 0.1, 0.2])
    f = _f(-20.0, UNIT, OFFSET, n=1.7)
    d = pose.compose(OFFSET).range(lm)
    e = f.unwhitenedError(_values(pose, lm, -5.0))
    model = RssiModel(a_db=-5.0, n=1.7, min_range_m=1e-3)
    assert e[0] == pytest.approx(model.predict(d) + 20.0, rel=1e-12)
    assert model.range_from_rssi(model.predict(d)).range_m == pytest.approx(d)


def test_jacobian_matches_builtin_range_factor_chain():
    """de/dX and de/dL equal (-10 n / (d ln10)) times RangeFactorWithTransform3D's Jacobians."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        pose = _random_pose(rng)
        lm = rng.normal(0, 0.5, 3)
        n = 1.3
        v = _values(pose, lm, 0.0)
        f = _f(-10.0, UNIT, OFFSET, n=n)
        ref = gtsam.RangeFactorWithTransform3D(X(0), L(0), 1.0, UNIT, OFFSET)
        d = pose.compose(OFFSET).range(lm)
        scale = -10.0 * n / (d * math.log(10.0))
        Ab_ref = ref.linearize(v).jacobian()[0]
        Hx, Hl, Ha = _jacobians(f, v)
        np.testing.assert_allclose(Hx, scale * Ab_ref[:, :6], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(Hl, scale * Ab_ref[:, 6:9], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(Ha, [[1.0]])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.floats(0.8, 2.5), a=st.floats(-30, 10))
def test_jacobians_match_numerical_derivative(seed, n, a):
    rng = np.random.default_rng(seed)
    pose = _random_pose(rng)
    lm = rng.normal(0, 0.5, 3)
    if pose.compose(OFFSET).range(lm) < 0.05:
        lm = lm + 0.2
    v = _values(pose, lm, a, n)
    f = _f(-12.0, UNIT, OFFSET, n_key=N(0))

    def h(p, lm, av, nv):
        return f.unwhitenedError(_values(p, lm, float(av[0]), float(nv[0])))

    args = (pose, lm, np.array([a]), np.array([n]))
    Hx, Hl, Ha, Hn = _jacobians(f, v)
    np.testing.assert_allclose(Hx, numericalDerivative41(h, *args), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(Hl, numericalDerivative42(h, *args), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(Ha, numericalDerivative43(h, *args), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(Hn, numericalDerivative44(h, *args), rtol=1e-5, atol=1e-6)


def test_planar_pose2_jacobians():
    rng = np.random.default_rng(3)
    pose = gtsam.Pose2(0.3, -0.2, 0.7)
    lm = np.array([1.0, 2.0])
    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(L(0), lm)
    v.insert(A(0), np.array([-3.0]))
    f = _f(-8.0, UNIT, None, n=1.0)
    Ab = f.linearize(v).jacobian()[0]
    ref = gtsam.RangeFactor2D(X(0), L(0), 1.0, UNIT).linearize(v).jacobian()[0]
    d = pose.range(lm)
    np.testing.assert_allclose(Ab[:, :5], -10.0 / (d * math.log(10.0)) * ref, rtol=1e-9)
    assert rng is not None


def test_degenerate_coincident_source_is_finite():
    pose = gtsam.Pose3()
    lm = np.array([0.0, 0.02, 0.10])  # exactly at the sensor
    f = _f(0.0, UNIT, OFFSET, n=1.5, min_range_m=1e-3)
    v = _values(pose, lm, 0.0)
    e = f.unwhitenedError(v)
    assert np.isfinite(e).all()
    assert e[0] == pytest.approx(-15.0 * math.log10(1e-3))
    Hx, Hl, Ha = _jacobians(f, v)
    assert np.all(Hx == 0.0) and np.all(Hl == 0.0) and Ha[0, 0] == 1.0


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_bad_rssi_rejected(bad):
    with pytest.raises(MeasurementError):
        _f(bad, UNIT, OFFSET)


def test_bad_exponent_or_keys_rejected():
    with pytest.raises(ConfigError):
        _f(1.0, UNIT, OFFSET, n=0.0)
    with pytest.raises(MeasurementError):
        rssi_factor((X(0), L(0)), 1.0, _model(), UNIT, OFFSET)
    with pytest.raises(MeasurementError):
        rssi_batch_factor((L(0),), np.zeros((1, 3)), np.zeros(1), _model())


def _batch_setup(rng, m=7):
    p = rng.normal(0, 0.3, (m, 3))
    z = rng.normal(-20, 3, m)
    lm = rng.normal(0, 0.3, 3) + 0.5
    return p, z, lm


def test_batch_factor_matches_per_row_factors():
    """Gaussian kernel: the stacked rows equal single rssi_factors at poses on the sensors."""
    rng = np.random.default_rng(5)
    p, z, lm = _batch_setup(rng)
    sigma = 2.0
    f = _bf(p, z, sigma, n=1.4, kernel="gaussian")
    v = gtsam.Values()
    v.insert(L(0), lm)
    v.insert(A(0), np.array([-7.0]))
    Ab = f.linearize(v).jacobian()
    noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
    total = 0.0
    for r in range(len(z)):
        vr = _values(gtsam.Pose3(gtsam.Rot3(), p[r]), lm, -7.0)
        g = _f(z[r], noise, gtsam.Pose3(), n=1.4)
        Jr, br = g.linearize(vr).jacobian()
        np.testing.assert_allclose(Ab[0][r, :4], Jr[0, 6:10], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(Ab[1][r], br[0], rtol=1e-9, atol=1e-12)
        total += g.error(vr)
    assert f.error(v) == pytest.approx(total, rel=1e-12)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), kernel=st.sampled_from(["gaussian", "huber"]))
def test_batch_factor_numerical_jacobian(seed, kernel):
    rng = np.random.default_rng(seed)
    p, z, lm = _batch_setup(rng)
    # Huber weights are held constant in the Jacobian (IRLS); compare where all rows are inliers
    f = _bf(p, z, 200.0, n_key=N(0), kernel=kernel, kernel_k=2.0)
    v = gtsam.Values()
    v.insert(L(0), lm)
    v.insert(A(0), np.array([-15.0]))
    v.insert(N(0), np.array([1.5]))

    from gtsam.utils.numerical_derivative import (
        numericalDerivative31,
        numericalDerivative32,
        numericalDerivative33,
    )

    def h(lm, a, nn):
        w = gtsam.Values()
        w.insert(L(0), lm)
        w.insert(A(0), a)
        w.insert(N(0), nn)
        return f.unwhitenedError(w)

    J = f.linearize(v).jacobian()[0]
    args = (lm, np.array([-15.0]), np.array([1.5]))
    np.testing.assert_allclose(J[:, :3], numericalDerivative31(h, *args), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(J[:, 3:4], numericalDerivative32(h, *args), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(J[:, 4:5], numericalDerivative33(h, *args), rtol=1e-5, atol=1e-8)


def test_batch_factor_degenerate_and_bad_input():
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    f = _bf(p, np.array([0.0, 0.0]), 1.0, n=1.0, kernel="gaussian")
    v = gtsam.Values()
    v.insert(L(0), np.zeros(3))
    v.insert(A(0), np.array([0.0]))
    J, b = f.linearize(v).jacobian()
    assert np.all(np.isfinite(J)) and np.all(J[0, :3] == 0.0)
    with pytest.raises(MeasurementError):
        _bf(p, np.array([0.0, math.nan]), 1.0)
    with pytest.raises(MeasurementError):
        _bf(p, np.array([0.0]), 1.0)


# -- near field: d -> d_eff = sqrt(d^2 + d0^2) ----------------------------------------------

D0 = 0.05
K_LN = 10.0 / math.log(10.0)


def _lm_at_range(pose: gtsam.Pose3, d: float, rng: np.random.Generator) -> np.ndarray:
    u = rng.normal(0, 1, 3)
    return pose.compose(OFFSET).translation() + d * u / np.linalg.norm(u)


def _check_numerical(f, pose, lm, a, n):
    v = _values(pose, lm, a, n)

    def h(p, lm, av, nv):
        return f.unwhitenedError(_values(p, lm, float(av[0]), float(nv[0])))

    args = (pose, lm, np.array([a]), np.array([n]))
    Hs = _jacobians(f, v)
    for H, num in zip(
        Hs,
        (
            numericalDerivative41,
            numericalDerivative42,
            numericalDerivative43,
            numericalDerivative44,
        ),
        strict=True,
    ):
        assert np.all(np.isfinite(H))
        np.testing.assert_allclose(H, num(h, *args), rtol=1e-5, atol=1e-6)
    return Hs


@pytest.mark.parametrize("d", [0.5, 0.05, 0.01, 1e-4])
def test_near_field_jacobians_match_numerical_derivative(d):
    rng = np.random.default_rng(int(d * 1e4))
    for _ in range(5):
        pose = _random_pose(rng)
        lm = _lm_at_range(pose, d, rng)
        f = _f(-12.0, UNIT, OFFSET, n_key=N(0), near_field_m=D0)
        e = f.unwhitenedError(_values(pose, lm, -3.0, 1.6))
        d_true = pose.compose(OFFSET).range(lm)
        assert e[0] == pytest.approx(
            -3.0 - 16.0 * math.log10(math.sqrt(d_true**2 + D0**2)) + 12.0, rel=1e-12
        )
        _check_numerical(f, pose, lm, -3.0, 1.6)


def test_near_field_coincident_source_is_finite_with_zero_geometric_jacobian():
    f = _f(-12.0, UNIT, OFFSET, n_key=N(0), near_field_m=D0)
    for pose in (gtsam.Pose3(), _random_pose(np.random.default_rng(11))):
        lm = pose.compose(OFFSET).translation()  # d = 0 (exactly for the identity pose)
        v = _values(pose, lm, -3.0, 1.6)
        e = f.unwhitenedError(v)
        assert e[0] == pytest.approx(-3.0 - 16.0 * math.log10(D0) + 12.0, rel=1e-12)
        Hx, Hl, _, _ = _check_numerical(f, pose, lm, -3.0, 1.6)
        assert np.max(np.abs(Hl)) < 1e-9 and np.max(np.abs(Hx)) < 1e-9
    # planar graphs too
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(0.3, -0.2, 0.7))
    v.insert(L(0), np.array([0.3, -0.2]))
    v.insert(A(0), np.array([0.0]))
    g = _f(0.0, UNIT, None, n=1.0, near_field_m=D0)
    J, b = g.linearize(v).jacobian()
    assert np.all(np.isfinite(J)) and np.all(np.isfinite(b)) and np.all(J[0, :5] == 0.0)


def test_near_field_planar_matches_builtin_range_chain():
    pose = gtsam.Pose2(0.3, -0.2, 0.7)
    lm = np.array([0.31, -0.18])
    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(L(0), lm)
    v.insert(A(0), np.array([-3.0]))
    f = _f(-8.0, UNIT, None, n=1.0, near_field_m=D0)
    Ab = f.linearize(v).jacobian()[0]
    ref = gtsam.RangeFactor2D(X(0), L(0), 1.0, UNIT).linearize(v).jacobian()[0]
    d = pose.range(lm)
    np.testing.assert_allclose(Ab[:, :5], -K_LN * d / (d * d + D0 * D0) * ref, rtol=1e-9)


def test_near_field_zero_is_bit_identical_to_the_plain_model():
    rng = np.random.default_rng(12)
    for _ in range(20):
        pose = _random_pose(rng)
        lm = rng.normal(0, 0.5, 3)
        n = 1.3
        v = _values(pose, lm, -4.0)
        d = pose.compose(OFFSET).range(lm)
        for f in (
            _f(-10.0, UNIT, OFFSET, n=n),
            _f(-10.0, UNIT, OFFSET, n=n, near_field_m=0.0),
        ):
            assert f.unwhitenedError(v)[0] == -4.0 - 10.0 * n * math.log10(d) - -10.0
            Hl = _jacobians(f, v)[1]
            ref = (
                gtsam.RangeFactorWithTransform3D(X(0), L(0), 1.0, UNIT, OFFSET)
                .linearize(v)
                .jacobian()[0]
            )
            np.testing.assert_allclose(Hl, -n * K_LN / d * ref[:, 6:9], rtol=1e-12)


def test_near_field_bounds_the_information_of_a_reading_on_the_source():
    n = 1.5
    bound = 10.0 * n / math.log(10.0) / (2.0 * D0)
    pose = gtsam.Pose3()
    rng = np.random.default_rng(13)
    worst = 0.0
    for d in np.concatenate([np.geomspace(1e-4, 1.0, 60), [0.01, D0]]):
        lm = _lm_at_range(pose, d, rng)
        v = _values(pose, lm, 0.0)
        Hl = _jacobians(_f(0.0, UNIT, OFFSET, n=n, near_field_m=D0), v)[1]
        worst = max(worst, float(np.linalg.norm(Hl)))
        assert np.linalg.norm(Hl) <= bound * (1 + 1e-12)
        if d == 0.01:
            plain = _jacobians(_f(0.0, UNIT, OFFSET, n=n), v)[1]
            assert np.linalg.norm(plain) == pytest.approx(
                10.0 * n / math.log(10.0) / 0.01, rel=1e-9
            )
            assert np.linalg.norm(plain) > 5.0 * bound
    assert worst == pytest.approx(bound, rel=1e-9)  # attained at d = d0


@pytest.mark.parametrize("bad", [-0.1, math.nan, math.inf])
def test_bad_near_field_rejected(bad):
    with pytest.raises(ConfigError):
        _f(1.0, UNIT, OFFSET, near_field_m=bad)
    with pytest.raises(ConfigError):
        _bf(np.zeros((1, 3)), np.zeros(1), 1.0, near_field_m=bad)


def _batch_near_field_setup():
    rng = np.random.default_rng(14)
    lm = np.array([0.4, 0.1, 0.3])
    u = rng.normal(0, 1, (6, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dist = np.array([0.0, 1e-4, 0.01, 0.03, 0.2, 0.6])
    p = lm - dist[:, None] * u
    p[0] = lm  # exactly on the source
    z = rng.normal(-20, 3, len(p))
    return p, z, lm


def _batch_values(lm, a, n=None):
    v = gtsam.Values()
    v.insert(L(0), lm)
    v.insert(A(0), np.array([a]))
    if n is not None:
        v.insert(N(0), np.array([n]))
    return v


@pytest.mark.parametrize("kernel", ["gaussian", "huber"])
def test_batch_near_field_numerical_jacobian_including_d_zero(kernel):
    from gtsam.utils.numerical_derivative import (
        numericalDerivative31,
        numericalDerivative32,
        numericalDerivative33,
    )

    p, z, lm = _batch_near_field_setup()
    f = _bf(p, z, 200.0, n_key=N(0), kernel=kernel, near_field_m=D0)
    v = _batch_values(lm, -15.0, 1.5)
    e = f.unwhitenedError(v)
    d2 = np.sum((lm - p) ** 2, axis=1)
    np.testing.assert_allclose(
        e, (-15.0 - 15.0 * np.log10(np.sqrt(d2 + D0**2)) - z) / 200.0, rtol=1e-12
    )

    def h(lm, a, nn):
        return f.unwhitenedError(_batch_values(lm, float(a[0]), float(nn[0])))

    J = f.linearize(v).jacobian()[0]
    assert np.all(np.isfinite(J))
    args = (lm, np.array([-15.0]), np.array([1.5]))
    np.testing.assert_allclose(J[:, :3], numericalDerivative31(h, *args), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(J[:, 3:4], numericalDerivative32(h, *args), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(J[:, 4:5], numericalDerivative33(h, *args), rtol=1e-5, atol=1e-8)
    assert np.all(J[0, :3] == 0.0)  # d = 0: zero gradient (the exact limit)


def test_batch_near_field_matches_per_row_factors_and_is_bounded():
    p, z, lm = _batch_near_field_setup()
    sigma, n = 2.0, 1.4
    f = _bf(p, z, sigma, n=n, kernel="gaussian", near_field_m=D0)
    v = _batch_values(lm, -7.0)
    Jb, bb = f.linearize(v).jacobian()
    noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
    for r in range(len(z)):
        g = _f(z[r], noise, gtsam.Pose3(), n=n, near_field_m=D0)
        Jr, br = g.linearize(_values(gtsam.Pose3(gtsam.Rot3(), p[r]), lm, -7.0)).jacobian()
        np.testing.assert_allclose(Jb[r, :4], Jr[0, 6:10], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(bb[r], br[0], rtol=1e-9, atol=1e-12)
    bound = 10.0 * n / math.log(10.0) / (2.0 * D0) / sigma
    assert np.all(np.linalg.norm(Jb[:, :3], axis=1) <= bound * (1 + 1e-12))
    plain = _bf(p, z, sigma, n=n, kernel="gaussian").linearize(v).jacobian()[0]
    assert np.linalg.norm(plain[2, :3]) > 5.0 * bound  # d = 1 cm without the floor


def test_batch_near_field_zero_is_bit_identical_to_the_plain_model():
    rng = np.random.default_rng(15)
    p, z, lm = _batch_setup(rng)
    v = _batch_values(lm, -7.0)
    d2 = np.sum((lm - p) * (lm - p), axis=1)
    expected = (-7.0 - 10.0 * 1.4 * (0.5 * np.log10(d2)) - z) / 2.0
    for f in (
        _bf(p, z, 2.0, n=1.4, kernel="gaussian"),
        _bf(p, z, 2.0, n=1.4, kernel="gaussian", near_field_m=0.0),
    ):
        np.testing.assert_array_equal(f.unwhitenedError(v), expected)


# -- non-detections: censor_db, one-sided residual max(0, pred - c) -------------------------

C = _model(censor_db=-15.0).censor_db  # detection level [dB], -15 dB up to rounding


def _pred(pose, lm, a, n, d0=0.0):
    return a - 10.0 * n * math.log10(math.hypot(pose.compose(OFFSET).range(lm), d0))


@pytest.mark.parametrize("d0", [0.0, D0])
def test_censored_reading_predicted_below_the_level_is_explained(d0):
    """A non-detection where the landmark predicts none: zero error and zero Jacobians, also
    through a robust noise model."""
    from oio_slam.factors import robust_noise

    rng = np.random.default_rng(21)
    for _ in range(10):
        pose = _random_pose(rng)
        lm = _lm_at_range(pose, rng.uniform(0.5, 2.0), rng)
        a, n = -22.0, 1.6
        assert _pred(pose, lm, a, n, d0) < C
        for z in (C, C - 0.01, -40.0):
            f = _f(z, UNIT, OFFSET, n_key=N(0), near_field_m=d0, censor_db=C)
            v = _values(pose, lm, a, n)
            assert np.all(f.unwhitenedError(v) == 0.0)
            for H in _jacobians(f, v):
                assert np.all(H == 0.0)
            fr = _f(z, robust_noise(2.0, "huber", 2.0), OFFSET, n=n, censor_db=C)
            assert fr.error(_values(pose, lm, a)) == 0.0
    # planar graphs too
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(0.3, -0.2, 0.7))
    v.insert(L(0), np.array([3.0, 2.0]))
    v.insert(A(0), np.array([-12.0]))
    g = _f(-30.0, UNIT, None, n=1.0, censor_db=C)
    J, b = g.linearize(v).jacobian()
    assert np.all(J == 0.0) and np.all(b == 0.0)


@pytest.mark.parametrize("d0", [0.0, D0])
def test_censored_reading_predicted_above_the_level_pulls_like_a_reading_at_the_level(d0):
    rng = np.random.default_rng(22)
    for _ in range(10):
        pose = _random_pose(rng)
        lm = _lm_at_range(pose, rng.uniform(0.02, 0.3), rng)
        a, n = -3.0, 1.6
        pred = _pred(pose, lm, a, n, d0)
        assert pred > C + 1.0
        f = _f(-30.0, UNIT, OFFSET, n_key=N(0), near_field_m=d0, censor_db=C)
        v = _values(pose, lm, a, n)
        assert f.unwhitenedError(v)[0] == pytest.approx(pred - C, rel=1e-12)
        Hs = _check_numerical(f, pose, lm, a, n)  # analytic == numerical
        # the same as an exact reading at the level
        ref = _f(C, UNIT, OFFSET, n_key=N(0), near_field_m=d0)
        assert f.unwhitenedError(v)[0] == ref.unwhitenedError(v)[0]
        for H, Hr in zip(Hs, _jacobians(ref, v), strict=True):
            np.testing.assert_array_equal(H, Hr)


def test_detected_readings_and_censor_none_are_bit_identical_to_the_exact_model():
    rng = np.random.default_rng(23)
    for _ in range(20):
        pose = _random_pose(rng)
        lm = rng.normal(0, 0.5, 3)
        v = _values(pose, lm, -4.0, 1.3)
        for z in (-40.0, C, -10.0):  # censor_db=None: even readings below C are exact
            plain = _f(z, UNIT, OFFSET, n_key=N(0))
            off = _f(z, UNIT, OFFSET, n_key=N(0), censor_db=None)
            np.testing.assert_array_equal(off.unwhitenedError(v), plain.unwhitenedError(v))
            for H, Hr in zip(_jacobians(off, v), _jacobians(plain, v), strict=True):
                np.testing.assert_array_equal(H, Hr)
        # a detection (z > C) with censoring on is the exact reading
        for z in (C + 1e-9, -10.0, 5.0):
            plain = _f(z, UNIT, OFFSET, n_key=N(0))
            on = _f(z, UNIT, OFFSET, n_key=N(0), censor_db=C)
            np.testing.assert_array_equal(on.unwhitenedError(v), plain.unwhitenedError(v))
            for H, Hr in zip(_jacobians(on, v), _jacobians(plain, v), strict=True):
                np.testing.assert_array_equal(H, Hr)


def _batch_censor_setup():
    """Rows: 0-2 detected, 3-4 censored and predicted below C, 5-6 censored and predicted
    above C (the landmark predicts a detectable signal there)."""
    rng = np.random.default_rng(24)
    lm = np.array([0.4, 0.1, 0.3])
    u = rng.normal(0, 1, (7, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dist = np.array([0.1, 0.3, 0.4, 1.5, 2.5, 0.05, 0.2])
    p = lm - dist[:, None] * u
    a, n = -20.0, 1.5
    pred = a - 10.0 * n * np.log10(dist)
    z = np.array([pred[0] + 0.7, pred[1] - 1.2, pred[2] + 0.3, -30.0, C, -25.0, C])
    return p, z, lm, a, n, pred


@pytest.mark.parametrize("kernel", ["gaussian", "huber"])
def test_batch_censored_rows_match_per_row_factors(kernel):
    from oio_slam.factors import robust_noise

    p, z, lm, a, n, pred = _batch_censor_setup()
    assert np.all(pred[3:5] < C) and np.all(pred[5:] > C + 3.0)
    sigma, k = 2.0, 2.0
    f = _bf(p, z, sigma, n=n, kernel=kernel, kernel_k=k, censor_db=C)
    v = _batch_values(lm, a)
    e = f.unwhitenedError(v)
    Jb, bb = f.linearize(v).jacobian()
    assert np.all(e[3:5] == 0.0) and np.all(Jb[3:5] == 0.0)
    # the one-sided rows are weighted by the kernel as exact readings at the level
    z_lvl = np.where(z <= C, C, z)
    ref = _bf(p, z_lvl, sigma, n=n, kernel=kernel, kernel_k=k)
    np.testing.assert_array_equal(e[[0, 1, 2, 5, 6]], ref.unwhitenedError(v)[[0, 1, 2, 5, 6]])
    Jr = ref.linearize(v).jacobian()[0]
    np.testing.assert_array_equal(Jb[[0, 1, 2, 5, 6]], Jr[[0, 1, 2, 5, 6]])
    if kernel == "huber":
        assert abs(e[5]) < abs(pred[5] - C) / sigma  # row 5 is a Huber outlier, down-weighted
    noise = (
        robust_noise(sigma, kernel, k)
        if kernel != "gaussian"
        else gtsam.noiseModel.Isotropic.Sigma(1, sigma)
    )
    total = 0.0
    for r in range(len(z)):
        g = _f(z[r], noise, gtsam.Pose3(), n=n, censor_db=C)
        vr = _values(gtsam.Pose3(gtsam.Rot3(), p[r]), lm, a)
        if kernel == "gaussian":
            Jr1, br1 = g.linearize(vr).jacobian()
            np.testing.assert_allclose(Jb[r, :4], Jr1[0, 6:10], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(bb[r], br1[0], rtol=1e-9, atol=1e-12)
        total += g.error(vr)
    if kernel == "gaussian":
        assert f.error(v) == pytest.approx(total, rel=1e-12)


def test_batch_censored_numerical_jacobian():
    from gtsam.utils.numerical_derivative import (
        numericalDerivative31,
        numericalDerivative32,
        numericalDerivative33,
    )

    p, z, lm, a, n, _ = _batch_censor_setup()
    f = _bf(p, z, 200.0, n_key=N(0), kernel="huber", censor_db=C)
    v = _batch_values(lm, a, n)
    e = f.unwhitenedError(v)
    pred = a - 10.0 * n * 0.5 * np.log10(np.sum((lm - p) ** 2, axis=1))
    np.testing.assert_allclose(e[5:], (pred[5:] - C) / 200.0, rtol=1e-12)

    def h(lm, av, nv):
        return f.unwhitenedError(_batch_values(lm, float(av[0]), float(nv[0])))

    J = f.linearize(v).jacobian()[0]
    args = (lm, np.array([a]), np.array([n]))
    np.testing.assert_allclose(J[:, :3], numericalDerivative31(h, *args), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(J[:, 3:4], numericalDerivative32(h, *args), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(J[:, 4:5], numericalDerivative33(h, *args), rtol=1e-5, atol=1e-8)
    assert np.all(J[3:5] == 0.0)


def test_batch_censor_none_or_nothing_censored_is_bit_identical():
    rng = np.random.default_rng(25)
    p, z, lm = _batch_setup(rng)
    z = z.copy()
    z[0] = -60.0
    v = _batch_values(lm, -7.0)

    def same(f, g):
        np.testing.assert_array_equal(f.unwhitenedError(v), g.unwhitenedError(v))
        for Hf, Hg in zip(f.linearize(v).jacobian(), g.linearize(v).jacobian(), strict=True):
            np.testing.assert_array_equal(Hf, Hg)

    # censor_db None: every row exact, even z = -60 dB
    same(_bf(p, z, 2.0, n=1.4, censor_db=None), _bf(p, z, 2.0, n=1.4))
    # a level below every reading: nothing censored
    same(_bf(p, z, 2.0, n=1.4, censor_db=-61.0), _bf(p, z, 2.0, n=1.4))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_bad_censor_level_rejected(bad):
    with pytest.raises(ConfigError):
        _f(1.0, UNIT, OFFSET, censor_db=bad)
    with pytest.raises(ConfigError):
        _bf(np.zeros((1, 3)), np.zeros(1), 1.0, censor_db=bad)


def _linear(f: gtsam.CustomFactor, v: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    g = f.linearize(v)
    return np.array(g.getA()), np.array(g.getb())  # copies: views die with g


@pytest.mark.parametrize("kind", ["reading", "chunk"])
def test_repeated_evaluations_equal_fresh_ones(kind):
    """A factor keeps its last evaluations (GTSAM's dogleg re-evaluates at the linearisation
    point): any sequence of error and linearize calls over several values gives what a fresh
    factor gives at each, and an error-only evaluation never stands in for Jacobians."""
    rng = np.random.default_rng(7)
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 2.0)
    p = rng.normal(0.0, 0.2, (6, 3))
    z = rng.normal(-5.0, 2.0, 6)

    def make() -> gtsam.CustomFactor:
        if kind == "reading":
            return _f(-4.0, noise, OFFSET)
        return _bf(p, z, 2.0)

    vs = [
        _values(_random_pose(rng), rng.normal(0.3, 0.1, 3), float(rng.normal(-10.0, 2.0)))
        for _ in range(3)
    ]
    f = make()
    calls = [(0, "e"), (0, "l"), (1, "e"), (0, "e"), (2, "l"), (1, "l"), (0, "l"), (2, "e")]
    for i, what in calls:
        fresh = make()
        if what == "e":
            assert f.error(vs[i]) == fresh.error(vs[i])
        else:
            got, want = _linear(f, vs[i]), _linear(fresh, vs[i])
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
    # the values differ: so do the errors (the store is keyed by them)
    assert len({f.error(v) for v in vs}) == 3


def _chunk_values(lm, a, n=None) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(L(0), lm)
    v.insert(A(0), np.array([a]))
    if n is not None:
        v.insert(N(0), np.array([n]))
    return v


@pytest.mark.parametrize("with_n", [False, True])
@pytest.mark.parametrize("censor_db", [None, -8.0])
def test_compressed_chunk_is_the_batch_factor_in_information_form(with_n, censor_db):
    """RssiChunk's factor of D + 1 rows has the error and the augmented information matrix
    [J r]^T [J r] of rssi_batch_factor over the same rows (per-row sigmas, huber kernel,
    non-detections), whether its rows came in one extension or in several."""
    from oio_slam.factors import RssiChunk

    rng = np.random.default_rng(7)
    model = _model(censor_db=censor_db, sigma_db=2.0)
    keys = (L(0), A(0)) + ((N(0),) if with_n else ())
    m = 40
    p = rng.normal(0.0, 0.3, (m, 3))
    lm = np.array([0.3, 0.1, 0.1])
    z = model.predict(np.linalg.norm(p - lm, axis=1), -10.0) + rng.normal(0.0, 4.0, m)
    sig = rng.uniform(1.0, 3.0, m)
    ref = rssi_batch_factor(keys, p, z, model, "huber", 1.5, sig)
    v = _chunk_values(lm + 0.02, -9.0, 1.4 if with_n else None)
    whole = RssiChunk(keys, model, "huber", 1.5)
    whole.extend(p, z, sig)
    parts = RssiChunk(keys, model, "huber", 1.5)
    parts.extend(p[:15], z[:15], sig[:15])
    parts.factor().linearize(v)  # the longer factor below adds only its new rows to this
    parts.extend(p[15:], z[15:], sig[15:])
    info = ref.linearize(v).augmentedInformation()
    assert np.any(ref.linearize(v).jacobian()[1] != 0.0)
    for f in (whole.factor(), parts.factor()):
        assert f.dim() == len(keys) + 3
        assert f.error(v) == pytest.approx(ref.error(v), rel=1e-12)
        got = f.linearize(v).augmentedInformation()
        np.testing.assert_allclose(got, info, rtol=1e-10, atol=1e-10 * np.abs(info).max())


def test_compressed_chunk_with_fewer_rows_than_columns_and_bad_input():
    """One reading (a rank-one Gram matrix) still gives its exact information; an empty
    chunk, a bad kernel and non-finite rows are refused."""
    from oio_slam.factors import RssiChunk

    model = _model(sigma_db=2.0)
    p, z = np.array([[0.1, 0.0, 0.2]]), np.array([-6.0])
    ch = RssiChunk((L(0), A(0)), model, "gaussian", 2.0)
    with pytest.raises(MeasurementError):
        ch.factor()
    ch.extend(p, z)
    v = _chunk_values(np.array([0.3, 0.1, 0.1]), -10.0)
    ref = rssi_batch_factor((L(0), A(0)), p, z, model, "gaussian", 2.0)
    np.testing.assert_allclose(
        ch.factor().linearize(v).augmentedInformation(),
        ref.linearize(v).augmentedInformation(),
        atol=1e-12,
    )
    assert ch.factor().error(v) == pytest.approx(ref.error(v), rel=1e-12)
    with pytest.raises(ConfigError):
        RssiChunk((L(0), A(0)), model, "cauchy", 2.0)
    with pytest.raises(MeasurementError):
        ch.extend(np.array([[np.nan, 0.0, 0.0]]), np.array([-6.0]))
    with pytest.raises(MeasurementError):
        ch.extend(p, z, np.array([0.0]))
