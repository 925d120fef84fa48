"""rssi_sum_factor and rssi_sum_batch_factor (the summed measurement in the iSAM2 graph):
errors and Jacobians against RssiModel.residual_sum and numeric derivatives, one landmark
against rssi_factor / rssi_batch_factor, censoring, the fixed background, bad input."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, L, X

from oio_slam.errors import MeasurementError
from oio_slam.factors import (
    robust_noise,
    rssi_batch_factor,
    rssi_factor,
    rssi_sum_batch_factor,
    rssi_sum_factor,
)
from oio_slam.models.rssi import RssiModel

MOUNT = gtsam.Pose3(gtsam.Rot3.Rx(0.3), np.array([0.01, 0.02, 0.10]))
UNIT = gtsam.noiseModel.Unit.Create(1)


def _model(censor_db=None, near_m=0.0) -> RssiModel:
    floor = 0.01 if censor_db is None else 0.5 * 10.0 ** (censor_db / 10.0)
    detect = 0.0 if censor_db is None else 10.0 ** (censor_db / 10.0) - floor
    return RssiModel(
        n=1.5,
        sigma_db=2.0,
        floor_ppm=floor,
        detect_ppm=detect,
        min_range_m=1e-3,
        near_field_m=near_m,
    )


def _values(rng, lms) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.4, 3)), rng.normal(0, 0.1, 3)))
    for j, (p, a) in enumerate(lms):
        v.insert(L(j), np.asarray(p, dtype=float))
        v.insert(A(j), np.array([a]))
    return v


def _keys(J: int) -> tuple[int, ...]:
    return (X(0),) + tuple(k for j in range(J) for k in (L(j), A(j)))


def _perturbed(v: gtsam.Values, key: int, q: int, eps: float) -> gtsam.Values:
    out = gtsam.Values(v)
    if key == X(0):
        d = np.zeros(6)
        d[q] = eps
        out.update(key, v.atPose3(key).compose(gtsam.Pose3.Expmap(d)))
    elif gtsam.Symbol(key).chr() == ord("l"):
        p = v.atPoint3(key).copy()
        p[q] += eps
        out.update(key, p)
    else:
        out.update(key, v.atVector(key) + eps)
    return out


def _numeric(f: gtsam.CustomFactor, v: gtsam.Values, eps=1e-6) -> np.ndarray:
    cols = []
    for key in f.keys():
        dim = 6 if key == X(0) else (3 if gtsam.Symbol(key).chr() == ord("l") else 1)
        for q in range(dim):
            hi = f.unwhitenedError(_perturbed(v, key, q, eps))
            lo = f.unwhitenedError(_perturbed(v, key, q, -eps))
            cols.append((hi - lo) / (2 * eps))
    return np.column_stack(cols)


def _jacobian(f: gtsam.CustomFactor, v: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    Jb = f.linearize(v).jacobian()
    return Jb[0], -Jb[1]


LMS = [([0.30, -0.10, 0.25], -10.0), ([0.35, 0.08, 0.30], -12.0), ([0.10, 0.40, 0.20], -40.0)]


@pytest.mark.parametrize("near_m", [0.0, 0.05])
@pytest.mark.parametrize("background", [None, -14.0])
def test_summed_factor_matches_residual_sum_and_numeric_derivatives(near_m, background):
    rng = np.random.default_rng(4)
    model = _model(near_m=near_m)
    for _ in range(5):
        v = _values(rng, LMS)
        pose = v.atPose3(X(0))
        p = pose.compose(MOUNT).translation()
        src = np.array([q for q, _ in LMS])
        a = np.array([s for _, s in LMS])
        z = float(rng.normal(-5.0, 3.0))
        f = rssi_sum_factor(_keys(3), z, model, UNIT, MOUNT, background)
        bg = None if background is None else [background]
        r, d_src, d_a, _ = model.residual_sum(p[None], src, a, [z], background_db=bg)
        assert f.unwhitenedError(v)[0] == pytest.approx(r[0], abs=1e-12)
        J, b = _jacobian(f, v)
        assert b[0] == pytest.approx(r[0], abs=1e-12)
        np.testing.assert_allclose(J, _numeric(f, v), rtol=1e-5, atol=1e-7)
        # the weak third landmark (30 dB below) barely moves the sum: its share
        assert d_a[0, 2] < 1e-2
        np.testing.assert_allclose(J[0, 6:9], d_src[0, 0], atol=1e-14)
        if background is not None:  # the background takes a share: the strengths' sum < 1
            assert d_a[0].sum() < 1.0 - 1e-6


@pytest.mark.parametrize("censor_db", [None, -3.0])
def test_one_landmark_equals_rssi_factor(censor_db):
    rng = np.random.default_rng(8)
    model = _model(censor_db)
    noise = robust_noise(2.5, "huber", 1.5)
    n_censored = 0
    for q in range(30):
        v = _values(rng, LMS[:1])
        p = v.atPose3(X(0)).compose(MOUNT).translation()
        pred = model.predict(float(np.linalg.norm(p - LMS[0][0])), LMS[0][1])
        z = pred + float(rng.normal(0.0, 4.0)) if q % 3 else -20.0  # some non-detections
        keys = (X(0), L(0), A(0))
        one = rssi_factor(keys, z, model, noise, MOUNT)
        summed = rssi_sum_factor(keys, z, model, noise, MOUNT)
        assert summed.error(v) == pytest.approx(one.error(v), rel=1e-12, abs=1e-15)
        J1, b1 = _jacobian(one, v)
        Js, bs = _jacobian(summed, v)
        np.testing.assert_allclose(Js, J1, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(bs, b1, rtol=1e-12, atol=1e-15)
        n_censored += int(censor_db is not None and z <= censor_db and one.error(v) == 0.0)
    assert (n_censored > 0) == (censor_db is not None)


def test_censored_reading_is_one_sided_under_the_sum():
    model = _model(-3.0)
    v = _values(np.random.default_rng(1), LMS)
    keys = _keys(2)
    p = v.atPose3(X(0)).compose(MOUNT).translation()
    src = np.array([q for q, _ in LMS[:2]])
    pred = model.predict_sum(p[None], src, np.array([-10.0, -12.0]))[0][0]
    z = -10.0  # a non-detection (below the level)
    f = rssi_sum_factor(keys, z, model, UNIT, MOUNT)
    J, b = _jacobian(f, v)
    if pred > model.censor_db:  # predicted above the level: the residual pred - level
        assert b[0] == pytest.approx(pred - model.censor_db)
        assert np.any(J != 0.0)
    # strengths far below: predicted under the level, no residual, no gradient
    v2 = gtsam.Values(v)
    for j in range(2):
        v2.update(A(j), np.array([-60.0]))
    J2, b2 = _jacobian(f, v2)
    assert b2[0] == 0.0 and np.all(J2 == 0.0)


def test_batch_factor_rows_equal_the_per_reading_factors_and_one_landmark_the_old_chunk():
    rng = np.random.default_rng(2)
    model = _model(-3.0)
    v = _values(rng, LMS[:2])
    pos = rng.normal([0.3, 0.0, 0.2], 0.1, (12, 3))
    z = rng.normal(-4.0, 3.0, 12)
    sig = rng.uniform(1.5, 3.0, 12)
    bg = np.where(np.arange(12) % 2, -15.0, -math.inf)
    keys = (L(0), A(0), L(1), A(1))
    f = rssi_sum_batch_factor(keys, pos, z, model, "gaussian", 2.0, sig, bg)
    src = np.array([v.atPoint3(L(j)) for j in range(2)])
    a = np.array([v.atVector(A(j))[0] for j in range(2)])
    r = model.residual_sum(pos, src, a, z, background_db=bg)[0]
    np.testing.assert_allclose(f.unwhitenedError(v), r / sig, atol=1e-12)
    J, _ = _jacobian(f, v)
    cols = []
    for key in keys:
        dim = 3 if gtsam.Symbol(key).chr() == ord("l") else 1
        for q in range(dim):
            cols.append(
                (
                    f.unwhitenedError(_perturbed(v, key, q, 1e-6))
                    - f.unwhitenedError(_perturbed(v, key, q, -1e-6))
                )
                / 2e-6
            )
    np.testing.assert_allclose(J, np.column_stack(cols), rtol=1e-5, atol=1e-7)
    # one landmark, no background: the rows of rssi_batch_factor (huber)
    one = rssi_batch_factor((L(0), A(0)), pos, z, model, "huber", 1.2, sig)
    summed = rssi_sum_batch_factor((L(0), A(0)), pos, z, model, "huber", 1.2, sig)
    np.testing.assert_allclose(summed.unwhitenedError(v), one.unwhitenedError(v), atol=1e-12)
    np.testing.assert_allclose(_jacobian(summed, v)[0], _jacobian(one, v)[0], atol=1e-12)


def test_bad_input_is_refused():
    model = _model()
    with pytest.raises(MeasurementError):
        rssi_sum_factor((X(0), L(0)), -3.0, model, UNIT, MOUNT)
    with pytest.raises(MeasurementError):
        rssi_sum_factor((X(0), L(0), A(0)), math.nan, model, UNIT, MOUNT)
    with pytest.raises(MeasurementError):
        rssi_sum_factor((X(0), L(0), A(0)), -3.0, model, UNIT, MOUNT, math.nan)
    with pytest.raises(MeasurementError):
        rssi_sum_batch_factor((L(0), A(0)), np.zeros((2, 3)), [1.0], model)
    with pytest.raises(MeasurementError):
        rssi_sum_batch_factor((L(0), A(0)), np.zeros((1, 3)), [1.0], model, background_db=[1, 2])


@pytest.mark.parametrize("kernel", ["huber", "tukey", "gaussian"])
def test_pose_factor_is_the_per_reading_factors_stacked(kernel):
    from oio_slam.factors.rssi import SumPoseReadings, rssi_sum_pose_factor

    rng = np.random.default_rng(6)
    model = _model(-3.0)
    v = _values(rng, LMS)
    mounts = (MOUNT, gtsam.Pose3(gtsam.Rot3(), np.array([0.0, -0.02, 0.1])))
    pr = SumPoseReadings(X(0), model, kernel, 1.5)
    single = []
    # (landmarks, sensor, offset from the prediction, background): one beyond the kernel,
    # one non-detection, two on the same set (one residual_sum call)
    spec = [
        ((0, 1), 0, 0.5, None),
        ((0, 1), 1, 9.0, None),
        ((2,), 0, -1.0, -8.0),
        ((1, 0, 2), 1, 0.0, None),
        ((0,), 1, math.nan, None),
    ]
    for q, (js, i, off, bg) in enumerate(spec):
        keys = (X(0),) + tuple(k for j in js for k in (L(j), A(j)))
        p = v.atPose3(X(0)).compose(mounts[i]).translation()
        src = np.array([LMS[j][0] for j in js])
        a = np.array([LMS[j][1] for j in js])
        pred = model.predict_sum(p[None], src, a, background_db=None if bg is None else [bg])[0]
        z = model.censor_db - 1.0 if math.isnan(off) else float(pred[0]) + off
        sigma = 1.5 + 0.3 * q
        pr.add([(L(j), A(j)) for j in js], mounts[i], z, sigma, bg)
        single.append(
            rssi_sum_factor(keys, z, model, robust_noise(sigma, kernel, 1.5), mounts[i], bg)
        )
    f = rssi_sum_pose_factor(pr)
    want = sum(s.error(v) for s in single)
    assert f.error(v) == pytest.approx(want, rel=1e-12)
    assert want > 0.0
    # the linearisations: the same normal equations (rows stacked, keys in f's order)
    order = list(f.keys())
    gf = f.linearize(v)
    Af, bf = gf.jacobian()
    cols = {
        key: (6 if key == X(0) else (3 if gtsam.Symbol(key).chr() == ord("l") else 1))
        for key in order
    }
    start = np.cumsum([0] + [cols[k] for k in order])
    rows = []
    for s in single:
        A_s, b_s = s.linearize(v).jacobian()
        full = np.zeros((1, start[-1]))
        c = 0
        for key in s.keys():
            q = order.index(key)
            full[:, start[q] : start[q + 1]] = A_s[:, c : c + cols[key]]
            c += cols[key]
        rows.append((full, b_s))
    As = np.vstack([r[0] for r in rows])
    bs = np.concatenate([r[1] for r in rows])
    np.testing.assert_allclose(Af.T @ Af, As.T @ As, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Af.T @ bf, As.T @ bs, rtol=1e-10, atol=1e-12)
