"""Pure viz helpers: covariance -> ellipsoid, chi-square scale, colours, grids."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from oio_slam.viz.geometry import (
    VizError,
    chi2_scale,
    concentration_colors,
    covariance_to_ellipsoid,
    plane_grid,
    rank_colors,
)


def _rebuild(h: np.ndarray, q_xyzw: np.ndarray, k: float) -> np.ndarray:
    R = Rotation.from_quat(q_xyzw).as_matrix()  # scipy: x y z w
    return R @ np.diag((h / k) ** 2) @ R.T


def test_chi2_scales_for_three_dof():
    assert chi2_scale(0.95) == pytest.approx(2.7955, abs=1e-4)
    assert chi2_scale(0.99) == pytest.approx(3.3682, abs=1e-4)
    assert chi2_scale(0.1987480430) == pytest.approx(1.0, abs=1e-6)
    assert chi2_scale(0.95, dof=1) == pytest.approx(1.95996, abs=1e-4)
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(VizError):
            chi2_scale(bad)


def test_z_rotated_covariance_gives_the_z_rotation():
    R = Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix()
    cov = R @ np.diag([0.04, 0.01, 0.0025]) @ R.T
    h, q = covariance_to_ellipsoid(cov, 2.0)
    assert np.allclose(np.sort(h), 2.0 * np.sqrt([0.0025, 0.01, 0.04]))
    assert np.allclose(_rebuild(h, q, 2.0), cov, atol=1e-15)
    # the ellipsoid's long axis is the z-rotated x axis
    axes = Rotation.from_quat(q).as_matrix()
    long_axis = axes[:, int(np.argmax(h))]
    assert abs(abs(long_axis @ np.array([np.cos(0.3), np.sin(0.3), 0.0])) - 1.0) < 1e-12
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[3] >= 0


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.floats(0.5, 4.0))
def test_ellipsoid_reproduces_any_covariance(seed, k):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3)) * 10 ** rng.uniform(-3, 0)
    cov = A @ A.T
    h, q = covariance_to_ellipsoid(cov, k)
    assert h.shape == (3,) and q.shape == (4,) and (h >= 0).all()
    assert np.allclose(_rebuild(h, q, k), cov, atol=1e-12 * max(1.0, np.abs(cov).max()))


def test_degenerate_covariances():
    h, q = covariance_to_ellipsoid(np.zeros((3, 3)), 2.8)
    assert np.array_equal(h, np.zeros(3)) and abs(np.linalg.norm(q) - 1) < 1e-12
    flat = np.diag([1e-4, 1e-4, 0.0]) - np.diag([0, 0, 1e-20])  # round-off below zero
    h, _ = covariance_to_ellipsoid(flat, 1.0)
    assert h.min() == 0.0


@pytest.mark.parametrize(
    "cov, msg",
    [
        (np.eye(2), r"\(3, 3\)"),
        (np.full((3, 3), np.nan), "NaN"),
        (np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]), "symmetric"),
        (np.diag([1.0, -0.5, 1.0]), "positive semi-definite"),
    ],
)
def test_bad_covariance(cov, msg):
    with pytest.raises(VizError, match=msg):
        covariance_to_ellipsoid(cov, 2.0)


def test_rank_and_concentration_colours():
    c = rank_colors(np.array([0, 1, 2, 3, 4, 9]))
    assert c.shape == (6, 4) and c.dtype == np.uint8
    assert tuple(c[0][:3]) == (230, 60, 50) and (c[4] == c[5]).all()
    vals = np.array([0.0, 0.01, 1.0, 10.0, 100.0, np.nan])
    col = concentration_colors(vals)
    assert col.shape == (6, 4) and col.dtype == np.uint8
    alpha = col[:5, 3].astype(int)
    assert (np.diff(alpha) > 0).all()  # denser plume -> more opaque
    assert col[5, 3] == col[0, 3]  # NaN drawn as empty
    assert (concentration_colors(np.zeros(4))[:, 3] == 40).all()


def test_plane_grid():
    g = plane_grid((0.0, 1.0), (-1.0, 1.0), 0.05, n=5)
    assert g.shape == (25, 3) and np.all(g[:, 2] == 0.05)
    assert g[:, 0].min() == 0.0 and g[:, 1].max() == 1.0
    with pytest.raises(VizError):
        plane_grid((0, 1), (0, 1), 0.0, n=1)


def test_batch_matches_single_and_survives_a_bad_one(rng):
    from oio_slam.types import Landmark
    from oio_slam.viz.geometry import ellipsoids_from_covariances

    covs = []
    for _ in range(4):
        A = rng.normal(size=(3, 3)) * 0.02
        covs.append(A @ A.T)
    covs.insert(2, np.full((3, 3), np.nan))
    h, q, sig = ellipsoids_from_covariances(np.array(covs), 2.5)
    assert h.shape == (5, 3) and q.shape == (5, 4) and sig.shape == (5,)
    assert np.isnan(sig[2]) and (h[2] == 0).all() and np.array_equal(q[2], [0, 0, 0, 1])
    for i in (0, 1, 3, 4):
        h1, q1 = covariance_to_ellipsoid(covs[i], 2.5)
        assert np.array_equal(h[i], h1) and np.array_equal(q[i], q1)
        lm = Landmark(0, np.zeros(3), covs[i], 1.0, 1)
        assert sig[i] == pytest.approx(lm.sigma_m, rel=1e-12)
