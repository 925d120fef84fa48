"""Landmark spawning (LandmarkManager.try_spawn, pool_fits) against the paths it replaced.

The RSSI fit (fit_rssi_source) must give the same fits, bit for bit, as the reference below:
the batched Levenberg-Marquardt it replaced, which gathered the running starts by index each
iteration, kept J itself and inverted each start's J^T J on its own; and an initialisation
attempt the same fits and spawn as the reference attempt (sphere intersections and shell,
then the best fit's mirrors) built on it. The pieces the fit and the sphere intersection
were made cheaper with (the LAPACK solve without its wrapper, the batched inverse, the
model's squared distances by column, the squared step-norm test, the sphere refinement's
norms) are held to the numpy calls they replaced, also bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.estimation import multilateration
from oio_slam.estimation.config import EstimatorConfig
from oio_slam.estimation.landmarks import LandmarkManager, PoolEntry, pool_fits
from oio_slam.estimation.multilateration import RssiFit, fit_rssi_source
from oio_slam.models.geometry import mirror_points, multilaterate, refine_spheres
from oio_slam.models.rssi import RssiModel


def _reference_fit(
    c: np.ndarray,
    z: np.ndarray,
    model: RssiModel,
    starts_m: list[np.ndarray],
    n: float | None = None,
    strength_prior: tuple[float, float] | None = None,
) -> list[RssiFit]:
    """The batched Levenberg-Marquardt fit_rssi_source replaced (running starts by index)."""
    sigma_db = model.factor_sigma_db
    w_prior = 0.0 if strength_prior is None else 1.0 / strength_prior[1] ** 2
    a0 = 0.0 if strength_prior is None else float(strength_prior[0])
    w_meas = 1.0 / sigma_db**2
    X = np.array([np.asarray(x0, dtype=np.float64).reshape(3) for x0 in starts_m]).reshape(-1, 3)

    def resid(x):
        s_, n_ = len(x), len(c)
        g, dg = model.profile_terms((x[:, None, :] - c[None, :, :]).reshape(-1, 3), n=n)
        g, dg = g.reshape(s_, n_), dg.reshape(s_, n_, 3)
        W = n_ * w_meas + w_prior
        A = (w_meas * np.sum(z[None, :] - g, axis=1) + w_prior * a0) / W
        r = (z[None, :] - g - A[:, None]) / sigma_db
        dA = -w_meas * dg.sum(axis=1) / W
        J = (-dg - dA[:, None, :]) / sigma_db
        if w_prior > 0:
            r = np.concatenate([r, ((A - a0) * math.sqrt(w_prior))[:, None]], axis=1)
            J = np.concatenate([J, (dA * math.sqrt(w_prior))[:, None, :]], axis=1)
        return r, A, J

    r, A, J = resid(X)
    cost = (r[:, None, :] @ r[:, :, None])[:, 0, 0]
    lam = np.full(len(X), 1e-3)
    running = np.ones(len(X), dtype=bool)
    for _ in range(30):
        idx = np.flatnonzero(running)
        if idx.size == 0:
            break
        Ji, ri = J[idx], r[idx]
        Jt = Ji.transpose(0, 2, 1)
        H = Jt @ Ji
        D = np.diagonal(H, axis1=1, axis2=2) + 1e-12
        M = H + lam[idx, None, None] * (D[:, :, None] * np.eye(3)[None])
        step = np.linalg.solve(M, -(Jt @ ri[:, :, None]))[..., 0]
        rn, An, Jn = resid(X[idx] + step)
        cn = (rn[:, None, :] @ rn[:, :, None])[:, 0, 0]
        better = cn < cost[idx]
        acc = idx[better]
        X[acc] += step[better]
        r[acc], A[acc], J[acc], cost[acc] = rn[better], An[better], Jn[better], cn[better]
        lam[acc] = np.maximum(lam[acc] / 10.0, 1e-9)
        running[acc[np.linalg.norm(step[better], axis=1) < 1e-7]] = False
        rej = idx[~better]
        lam[rej] *= 10.0
        running[rej[lam[rej] > 1e8]] = False
    fits = []
    for i in range(len(X)):
        try:
            cov = np.linalg.inv(J[i].T @ J[i])
        except np.linalg.LinAlgError:
            cov = np.full((3, 3), np.inf)
        fits.append(RssiFit(X[i].copy(), float(A[i]), float(cost[i]), cov))
    fits.sort(key=lambda f: f.chi2)
    return fits


def _pool(seed: int, n_readings: int = 30, arc: bool = True) -> tuple[list[PoolEntry], RssiModel]:
    """Readings of one source (A -10 dB, n 1.5, 1 dB noise) along an arc of the arm's sweep
    (radius and height varying) or along a straight line (collinear sensors)."""
    rng = np.random.default_rng(seed)
    model = EstimatorConfig().rssi
    src, a_true, n = np.array([0.33, 0.06, 0.12]), -10.0, model.n
    u = np.linspace(-0.6, 0.6, n_readings)
    if arc:
        rad = 0.3 + 0.08 * np.sin(3.1 * u)
        c = np.column_stack([rad * np.cos(u), rad * np.sin(u), 0.2 + 0.15 * np.sin(2.3 * u)])
    else:
        c = np.column_stack([0.3 + 0.0 * u, u * 0.4, np.full_like(u, 0.2)])
    d = np.linalg.norm(c - src, axis=1)
    z = a_true - 10 * n * np.log10(d) + rng.normal(0.0, 1.0, n_readings)
    rng_m = 10 ** ((model.a_db - z) / (10 * n))
    entries = [
        PoolEntry(k, float(k), 0, c[k], float(z[k]), float(rng_m[k]), 0.3 * float(rng_m[k]))
        for k in range(n_readings)
    ]
    return entries, model


def _reference_attempt(entries: list[PoolEntry], model: RssiModel, n: float) -> list[RssiFit]:
    """The fits of the replaced attempt: sphere intersections and shell, then the best's
    mirrors in a second batch."""
    c = np.array([e.position_m for e in entries])
    r = np.array([e.range_m for e in entries])
    s = np.array([e.range_sigma_m for e in entries])
    z = np.array([e.rssi for e in entries])
    starts = [cand.position_m for cand in multilaterate(c, r, s)]
    rm = float(np.median(r))
    starts += [c.mean(axis=0) + rm * axis for axis in np.vstack([np.eye(3), -np.eye(3)])]
    fits = _reference_fit(c, z, model, starts, n=n)
    fits += _reference_fit(c, z, model, mirror_points(c, fits[0].position_m), n=n)
    fits.sort(key=lambda f: f.chi2)
    return fits


@pytest.mark.parametrize("prior", [None, (-10.0, 3.0)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_matches_the_reference_bit_for_bit(seed, prior):
    entries, model = _pool(seed)
    c = np.array([e.position_m for e in entries])
    z = np.array([e.rssi for e in entries])
    rng = np.random.default_rng(10 + seed)
    # starts near and far (some converge early and stop, some run every iteration)
    starts = list(c.mean(axis=0) + rng.normal(0.0, 0.4, (9, 3)))
    got = fit_rssi_source(c, z, model, starts, n=1.4, strength_prior=prior)
    want = _reference_fit(c, z, model, starts, n=1.4, strength_prior=prior)
    assert len(got) == len(want) == 9
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g.position_m, w.position_m)
        np.testing.assert_array_equal(g.covariance_m2, w.covariance_m2)
        assert g.chi2 == w.chi2 and g.source_strength == w.source_strength


@pytest.mark.parametrize(("seed", "arc"), [(1, True), (2, True), (3, True), (0, False)])
def test_pool_fits_match_the_reference_attempt_bit_for_bit(seed, arc):
    # the arc spawns; the collinear line gives no sphere intersection (only the shell starts)
    entries, model = _pool(seed, arc=arc)
    c = np.array([e.position_m for e in entries])
    crossings = multilaterate(c, np.array([e.range_m for e in entries]))
    assert (len(crossings) > 0) == arc
    got = pool_fits(entries, model, model.n)
    want = _reference_attempt(entries, model, model.n)
    assert len(got) == len(want) == 6 + len(crossings) + 2
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g.position_m, w.position_m)
        np.testing.assert_array_equal(g.covariance_m2, w.covariance_m2)
        assert g.chi2 == w.chi2 and g.source_strength == w.source_strength


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_try_spawn_starts_the_reference_attempts_best_fit(seed):
    entries, model = _pool(seed)
    want = _reference_attempt(entries, model, model.n)
    assert want[0].sigma_m <= EstimatorConfig().init.max_sigma_m  # observable: it spawns
    m = LandmarkManager(EstimatorConfig())
    for e in entries:
        m.pool_add(e)
    spawn = m.try_spawn(model.n)
    assert spawn is not None and len(spawn.entries) == len(entries)
    np.testing.assert_array_equal(spawn.hypotheses[0].position_m, want[0].position_m)
    assert spawn.hypotheses[0].source_strength == want[0].source_strength


def test_solve_is_np_linalg_solve_bit_for_bit():
    rng = np.random.default_rng(4)
    J = rng.normal(size=(9, 30, 3))
    H = J.transpose(0, 2, 1) @ J
    M = (
        H
        + rng.uniform(1e-9, 1e3, (9, 1, 1))
        * np.eye(3)
        * np.diagonal(H, axis1=1, axis2=2)[:, :, None]
    )
    b = rng.normal(size=(9, 3, 1))
    np.testing.assert_array_equal(multilateration._solve(M, b), np.linalg.solve(M, b))


def test_inverses_match_one_by_one_and_a_singular_one_is_inf():
    rng = np.random.default_rng(5)
    J = rng.normal(size=(4, 12, 3))
    H = J.transpose(0, 2, 1) @ J
    H[2] = np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])  # rank one: singular
    got = multilateration._inverses(H)
    for i in (0, 1, 3):
        np.testing.assert_array_equal(got[i], np.linalg.inv(J[i].T @ J[i]))
    assert np.all(np.isinf(got[2]))


def test_squared_step_threshold_is_the_norm_test():
    t = multilateration._STEP_TOL_SQ
    tol = multilateration._STEP_TOL_M
    assert math.sqrt(t) >= tol > math.sqrt(math.nextafter(t, 0.0))
    rng = np.random.default_rng(6)
    steps = rng.normal(size=(20000, 3)) * 10.0 ** rng.uniform(-8.5, -6.5, (20000, 1))
    ss = np.add.reduce(steps * steps, axis=1)
    np.testing.assert_array_equal(ss < t, np.sqrt(ss) < tol)


def test_profile_terms_square_by_column_in_np_sum_order():
    model = EstimatorConfig().rssi
    rng = np.random.default_rng(7)
    diff = rng.normal(size=(5000, 3)) * 10.0 ** rng.uniform(-3, 1, (5000, 1))
    g, dg = model.profile_terms(diff, n=1.4)
    k = 10.0 * 1.4 / np.log(10.0)
    d2 = model.d_eff_sq(np.sum(diff**2, axis=1))
    np.testing.assert_array_equal(g, -0.5 * k * np.log(d2))
    np.testing.assert_array_equal(dg, -k * diff / d2[:, None])


def _reference_refine(x, c, r, w, damping=1e-9, tol_m=1e-9, iterations=10):
    """The sphere refinement before its norms lost np.linalg.norm's wrapper."""
    for _ in range(iterations):
        diff = x - c
        d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
        res = (d - r) * w
        J = diff / d[:, None] * w[:, None]
        step = np.linalg.solve(J.T @ J + damping * np.eye(3), -J.T @ res)
        x = x + step
        if np.linalg.norm(step) < tol_m:
            break
    return x


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_refine_spheres_matches_the_reference_bit_for_bit(seed):
    entries, _ = _pool(seed)
    c = np.array([e.position_m for e in entries])
    r = np.array([e.range_m for e in entries])
    w = 1.0 / np.array([e.range_sigma_m for e in entries])
    x0 = c.mean(axis=0) + 0.1
    for kw in ({}, {"damping": 1e-6, "tol_m": 1e-7}, {"iterations": 3}):
        np.testing.assert_array_equal(
            refine_spheres(x0, c, r, w, **kw), _reference_refine(x0, c, r, w, **kw)
        )
