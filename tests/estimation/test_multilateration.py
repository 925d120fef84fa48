"""The landmark initialisation's RSSI fit (A profiled out) over the RSSI model."""

from __future__ import annotations

import numpy as np

from oio_slam.estimation.multilateration import fit_rssi_source
from oio_slam.models.geometry import mirror_points
from oio_slam.models.rssi import RssiModel


def _m(n: float, sigma_db: float, d0: float = 0.0) -> RssiModel:
    return RssiModel(n=n, sigma_db=sigma_db, near_field_m=d0, min_range_m=1e-3)


def test_rssi_fit_recovers_source_with_unknown_strength():
    rng = np.random.default_rng(2)
    c = rng.uniform(-0.4, 0.4, (40, 3))
    x = np.array([0.2, 0.1, -0.1])
    d = np.linalg.norm(c - x, axis=1)
    z = -7.0 - 15.0 * np.log10(d)
    fits = fit_rssi_source(c, z, _m(1.5, 1.0), [np.zeros(3)])
    np.testing.assert_allclose(fits[0].position_m, x, atol=1e-5)
    assert abs(fits[0].source_strength + 7.0) < 1e-5
    assert fits[0].chi2 < 1e-8


def test_strength_prior_breaks_the_sphere_inversion_ambiguity_of_an_arc():
    # sensors on an arc of radius 0.3 m about the base axis; the source inside the arc's sphere
    az = np.linspace(-1.0, 1.0, 25)
    c = np.column_stack([0.3 * np.cos(az), 0.3 * np.sin(az), np.full_like(az, 0.15)])
    src = np.array([0.18, 0.05, 0.15])
    a_true, n = -10.0, 1.5
    z = a_true - 10 * n * np.log10(np.linalg.norm(c - src, axis=1))
    inv = mirror_points(c, src)[1]  # the inversion of the source in the sensors' sphere
    free = fit_rssi_source(c, z, _m(n, 2.0), [src, inv])
    assert abs(free[0].chi2 - free[1].chi2) < 1e-6  # A free: the two fit equally well
    assert np.linalg.norm(free[0].position_m - free[1].position_m) > 0.05  # ...at two places
    prior = fit_rssi_source(c, z, _m(n, 2.0), [src, inv], strength_prior=(a_true, 1.0))
    for fit in prior:  # with the calibrated A, the descent from the mirror comes back too
        np.testing.assert_allclose(fit.position_m, src, atol=1e-3)
        assert abs(fit.source_strength - a_true) < 1e-2


def _profiled_residual(x, c, z, n, sigma, d0):
    g = -10 * n * np.log10(np.sqrt(np.sum((x - c) ** 2, axis=1) + d0**2))
    A = np.mean(z - g)
    return (z - g - A) / sigma


def test_rssi_fit_honours_the_near_field():
    rng = np.random.default_rng(3)
    x = np.array([0.2, 0.1, -0.1])
    # half the readings within 1-3 cm of the source (the nose dwelling on it), half farther
    u = rng.normal(0, 1, (40, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dist = np.concatenate([rng.uniform(0.01, 0.03, 20), rng.uniform(0.1, 0.4, 20)])
    c = x + dist[:, None] * u
    d0, n = 0.05, 1.5
    z = -7.0 - 10 * n * np.log10(np.sqrt(dist**2 + d0**2))
    fit = fit_rssi_source(c, z, _m(n, 1.0, d0), [x + [0.05, -0.03, 0.04]])[0]
    np.testing.assert_allclose(fit.position_m, x, atol=1e-5)
    assert abs(fit.source_strength + 7.0) < 1e-5
    assert fit.chi2 < 1e-8
    # its covariance is the inverse Gauss-Newton information of the near-field residuals
    eps = 1e-7
    J = np.column_stack(
        [
            (
                _profiled_residual(x + e, c, z, n, 1.0, d0)
                - _profiled_residual(x - e, c, z, n, 1.0, d0)
            )
            / (2 * eps)
            for e in np.eye(3) * eps
        ]
    )
    np.testing.assert_allclose(fit.covariance_m2, np.linalg.inv(J.T @ J), rtol=1e-5)
    # the plain model cannot explain the saturated core
    plain = fit_rssi_source(c, z, _m(n, 1.0), [x + [0.05, -0.03, 0.04]])[0]
    assert plain.chi2 > 1.0
    # and d0 = 0 is the default
    same = fit_rssi_source(c, z, _m(n, 1.0, 0.0), [x + [0.05, -0.03, 0.04]])[0]
    np.testing.assert_array_equal(same.position_m, plain.position_m)
    assert same.chi2 == plain.chi2
