"""The pair factors (oio_slam.factors.pair): Jacobians against numerical derivatives, the
per-pose factor equal to the EKF's pair likelihood, the chunk equal to its pair factors."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import (
    numericalDerivative41,
    numericalDerivative42,
    numericalDerivative43,
    numericalDerivative44,
)

from oio_slam.errors import MeasurementError
from oio_slam.estimation.ekf import _LandmarkEkf
from oio_slam.factors.keys import A, B, L, X
from oio_slam.factors.pair import PairChunk, rssi_pair_factor
from oio_slam.models.pair import PairModel, PairNoise
from oio_slam.models.rssi import RssiModel

MODEL = RssiModel(a_db=-13.0, n=1.9, sigma_db=5.0, near_field_m=0.01, detect_ppm=10**-0.5 - 0.01)
NOISE = PairNoise(
    common_sigma_db=4.0,
    common_correlation_readings=2.0,
    difference_sigma_db=0.7,
    difference_offset_sigma_db=0.3,
)
PAIR = PairModel(MODEL, NOISE)
MOUNTS = (
    gtsam.Pose3(gtsam.Rot3(), np.array([0.0, -0.015, 0.10])),
    gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.015, 0.10])),
)
KEYS = (X(0), L(0), A(0), B(0))


def _pose(rng) -> gtsam.Pose3:
    return gtsam.Pose3(
        gtsam.Rot3.RzRyRx(*rng.uniform(-1.0, 1.0, 3)), rng.uniform(-0.2, 0.2, 3) + [0.2, 0, 0.1]
    )


def _values(pose, lm, a, b) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(L(0), lm)
    v.insert(A(0), np.array([a]))
    v.insert(B(0), np.array([b]))
    return v


def _jacobians(f, v) -> list[np.ndarray]:
    """The whitened Jacobians of f at v, unwhitened by f's sigmas (2 rows)."""
    lin = f.linearize(v)
    Ab = lin.augmentedJacobian()
    sig = NOISE.row_sigmas_db
    out, col = [], 0
    for dim in (6, 3, 1, 1):
        out.append(Ab[:, col : col + dim] * sig[:, None])
        col += dim
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pair_factor_jacobians_match_numerical_derivatives(seed):
    rng = np.random.default_rng(seed)
    pose = _pose(rng)
    sensor = pose.compose(MOUNTS[0]).translation()
    lm = sensor + rng.normal(0.0, 0.08, 3)
    f = rssi_pair_factor(KEYS, -3.0, -4.5, PAIR, MOUNTS)
    J = _jacobians(f, _values(pose, lm, -12.0, 0.2))

    def h(p, l_, a, b):
        return f.unwhitenedError(_values(p, l_, float(a[0]), float(b[0])))

    args = (pose, lm, np.array([-12.0]), np.array([0.2]))
    for i, nd in enumerate(
        (numericalDerivative41, numericalDerivative42, numericalDerivative43, numericalDerivative44)
    ):
        np.testing.assert_allclose(J[i], nd(h, *args, delta=1e-6), rtol=1e-5, atol=1e-7)


def test_pair_factor_equals_the_ekf_likelihood():
    """On a small case: the factor's error at a state is the EKF's two-row Gaussian negative
    log-likelihood there, and one Gauss-Newton step of the factor plus the prior is the EKF's
    (one-linearisation) update."""
    rng = np.random.default_rng(5)
    pose = _pose(rng)
    sensors = np.array([pose.compose(m).translation() for m in MOUNTS])
    x0 = np.concatenate([sensors.mean(axis=0) + [0.05, 0.02, -0.03], [-12.0, 0.0]])
    P0 = np.diag([0.02**2] * 3 + [2.0**2, NOISE.difference_offset_sigma_db**2])
    z0, z1 = -1.0, -3.0
    f = rssi_pair_factor(KEYS, z0, z1, PAIR, MOUNTS)
    v = _values(pose, x0[:3], x0[3], x0[4])
    pp = PAIR.predict(x0[:3], sensors, x0[3], x0[4])
    y = PAIR.observe(z0, z1) - pp.pred_db
    assert f.error(v) == pytest.approx(0.5 * float(np.sum((y / NOISE.row_sigmas_db) ** 2)))
    # the Gauss-Newton step on (L, A, B) with the pose held and the prior P0
    J = _jacobians(f, v)
    H = np.hstack(J[1:])
    info = np.linalg.inv(P0) + H.T @ np.diag(NOISE.row_sigmas_db**-2) @ H
    dx = np.linalg.solve(info, H.T @ (y / NOISE.row_sigmas_db**2))
    ekf = _LandmarkEkf(x0.copy(), P0.copy())
    assert ekf.update_pair(z0, z1, sensors, PAIR, gate=1e3)
    np.testing.assert_allclose(ekf.x, x0 + dx, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ekf.P, np.linalg.inv(info), rtol=1e-8, atol=1e-14)


def test_chunk_is_the_exact_square_root_of_its_pair_factors():
    rng = np.random.default_rng(3)
    lm, a, b = np.array([0.25, 0.02, 0.12]), -12.5, 0.1
    chunk = PairChunk((L(0), A(0), B(0)), PAIR)
    graph = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    v.insert(L(0), lm)
    v.insert(A(0), np.array([a]))
    v.insert(B(0), np.array([b]))
    for k in range(12):
        pose = _pose(rng)
        sensors = np.array([pose.compose(m).translation() for m in MOUNTS])
        h = [MODEL.predict(float(np.linalg.norm(lm - s)), -3.0) for s in sensors]
        z = np.array(h) + rng.normal(0.0, 1.0)
        chunk.extend(sensors[None], z[None])
        graph.add(rssi_pair_factor((X(k), L(0), A(0), B(0)), z[0], z[1], PAIR, MOUNTS))
        v.insert(X(k), pose)
    f = chunk.factor()
    lm2 = lm + [0.01, -0.02, 0.005]
    v2 = gtsam.Values(v)
    v2.update(L(0), lm2)
    for vals in (v, v2):
        pair_error = sum(graph.at(i).error(vals) for i in range(graph.size()))
        assert f.error(vals) == pytest.approx(pair_error, rel=1e-10)
    # the same Gaussian factor: Gram matrices of the linearisations on (L, A, B) agree
    lin_c = f.linearize(v2).augmentedInformation()
    lin_p = sum(
        graph.at(i).linearize(v2).augmentedInformation()[6:, 6:] for i in range(graph.size())
    )
    np.testing.assert_allclose(lin_c, lin_p, rtol=1e-9, atol=1e-9)


def test_bad_pairs_are_refused():
    c = MODEL.censor_db
    assert c is not None
    with pytest.raises(MeasurementError, match="non-detection"):
        rssi_pair_factor(KEYS, c - 1.0, -10.0, PAIR, MOUNTS)
    with pytest.raises(MeasurementError, match="finite"):
        rssi_pair_factor(KEYS, float("nan"), -10.0, PAIR, MOUNTS)
    with pytest.raises(MeasurementError, match="keys"):
        rssi_pair_factor(KEYS[:2], -10.0, -10.0, PAIR, MOUNTS)
    chunk = PairChunk((L(0), A(0)), PAIR)
    with pytest.raises(MeasurementError, match="extend the chunk"):
        chunk.factor()
    with pytest.raises(MeasurementError, match="two detections"):
        chunk.extend(np.zeros((1, 2, 3)), np.array([[c, -10.0]]))
