"""The landmark initialisation's RSSI fit: local least-squares fits of the RSSI model to the
readings of the initialisation pool, with the source strength profiled out.

The sphere geometry (multilaterate, mirror_points) lives in :mod:`oio_slam.models.geometry`
and is re-exported here for one release.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oio_slam.models.geometry import Candidate, mirror_points, multilaterate  # noqa: F401
from oio_slam.models.rssi import RssiModel

_LM_ITERATIONS = 30  # per start, at most
_STEP_TOL_M = 1e-7  # a start stops once an accepted step is shorter [m]


def _below_sqrt_threshold(tol: float) -> float:
    """The smallest double t with sqrt(t) >= tol: s < t exactly when sqrt(s) < tol (sqrt is
    correctly rounded and monotonic), so a squared step norm is compared without the root."""
    t = tol * tol
    while math.sqrt(t) >= tol:
        t = math.nextafter(t, 0.0)
    while math.sqrt(t) < tol:
        t = math.nextafter(t, math.inf)
    return t


_STEP_TOL_SQ = _below_sqrt_threshold(_STEP_TOL_M)

# the gufunc behind np.linalg.solve (see _solve); None with another numpy layout
_gufunc_solve = getattr(getattr(np.linalg, "_umath_linalg", None), "solve", None)


@dataclass(frozen=True, slots=True)
class RssiFit:
    """A local optimum of the RSSI fit: position (3,) [m], strength A [dB], chi-square, and
    the Gauss-Newton position covariance (3, 3) [m^2] (A profiled out; inf if singular)."""

    position_m: np.ndarray
    source_strength: float
    chi2: float
    covariance_m2: np.ndarray

    @property
    def sigma_m(self) -> float:
        """sqrt of the largest eigenvalue of covariance_m2 [m]."""
        if not np.all(np.isfinite(self.covariance_m2)):
            return float("inf")
        return float(np.sqrt(max(np.linalg.eigvalsh(self.covariance_m2)[-1], 0.0)))


def _solve(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.linalg.solve of stacked systems M (S, 3, 3), b (S, 3, 1): the same LAPACK call per
    system, without the wrapper's per-call checks (about 70 % of its cost at this size). The
    fit's M (damped normal equations) is positive definite for finite readings; a singular one
    gives a NaN solution, with numpy's invalid-value warning, which the fit rejects as a step
    (np.linalg.solve would raise)."""
    if _gufunc_solve is None:
        return np.linalg.solve(M, b)
    return _gufunc_solve(M, b, signature="dd->d")


def _inverses(H: np.ndarray) -> np.ndarray:
    """np.linalg.inv of each (3, 3) matrix of H (S, 3, 3); a singular one: all inf."""
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        out = np.empty_like(H)
        for i, h in enumerate(H):
            try:
                out[i] = np.linalg.inv(h)
            except np.linalg.LinAlgError:
                out[i] = np.inf
        return out


def fit_rssi_source(
    centers_m: np.ndarray,
    rssi_db: np.ndarray,
    model: RssiModel,
    starts_m: list[np.ndarray],
    *,
    n: float | None = None,
    strength_prior: tuple[float, float] | None = None,
) -> list[RssiFit]:
    """Local least-squares fits of the RSSI model (readings rssi_db (N,) [dB] at sensor
    positions centers_m (N, 3) [m]) from each start, with A profiled out in closed form;
    returns one fit per start, best (lowest chi2) first. Residuals are in
    model.factor_sigma_db; n: the path-loss exponent when it is estimated (None: model.n).

    strength_prior: optional (A0, sigma_A) [dB], a Gaussian prior on A (a calibrated source
    strength). Without it, sensors on one arc or sphere cannot tell a source from its
    inversion in that sphere (the scale of all ranges trades against A); with it, they can.
    A is then the prior-weighted mean and the prior adds one residual.

    Levenberg-Marquardt from every start at once (Marquardt's diagonal scaling, damping from
    1e-3, divided by 10 on an accepted step, multiplied by 10 on a rejected one): each start
    stops on its own, once an accepted step is below 1e-7 m or its damping exceeds 1e8, and
    after _LM_ITERATIONS iterations at most. The arrays are tiny (starts x readings), so the
    cost is the number of numpy calls per iteration: the running starts are stepped together,
    and a start that stops leaves the arrays (the only gather, once per stop). Every operation
    acts on each start alone (elementwise, per-row reductions, one BLAS or LAPACK call per
    3x3 system), so a start's fit does not depend on which others share its batch. The
    covariance is the inverse of the J^T J of the start's last accepted step."""
    c = np.asarray(centers_m, dtype=np.float64)
    z = np.asarray(rssi_db, dtype=np.float64)
    X = np.array([np.asarray(x0, dtype=np.float64).reshape(3) for x0 in starts_m]).reshape(-1, 3)
    if len(X) == 0:
        return []
    sigma_db = model.factor_sigma_db
    w_prior = 0.0 if strength_prior is None else 1.0 / strength_prior[1] ** 2
    a0 = 0.0 if strength_prior is None else float(strength_prior[0])
    w_meas = 1.0 / sigma_db**2
    n_starts, n_readings = len(X), len(c)
    W = n_readings * w_meas + w_prior
    c_tiled = np.tile(c, (n_starts, 1))  # the sensors once per start (S * R, 3)

    def resid(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # the running starts at once: x (S, 3) -> r (S, R), A (S,), -J (S, R, 3). The
        # Jacobian is kept negated, -J = (dg + dA) / sigma: J^T J and -J^T r, all the fit
        # needs of it, then come without a negation (a sign flip is exact in floating point)
        s = len(x)
        # offsets source - sensor (S * R, 3): start-major, as x[:, None, :] - c flattened
        g, dg = model.profile_terms(x.repeat(n_readings, axis=0) - c_tiled[: s * n_readings], n=n)
        # the model at A = 0 and its gradient
        g, dg = g.reshape(s, n_readings), dg.reshape(s, n_readings, 3)
        zg = z - g
        A = (w_meas * np.add.reduce(zg, axis=1) + w_prior * a0) / W
        r = (zg - A[:, None]) / sigma_db
        minus_dA = w_meas * np.add.reduce(dg, axis=1) / W  # -dA/dx (S, 3)
        minus_J = (dg - minus_dA[:, None, :]) / sigma_db
        if w_prior > 0:
            r = np.concatenate([r, ((A - a0) * math.sqrt(w_prior))[:, None]], axis=1)
            minus_J = np.concatenate([minus_J, (minus_dA * math.sqrt(w_prior))[:, None, :]], axis=1)
        return r, A, minus_J

    def normal_equations(minus_J: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, ...]:
        # J^T J (S, 3, 3), -J^T r (S, 3, 1) and Marquardt's scaling diag(J^T J) (S, 3, 3)
        Jt = minus_J.transpose(0, 2, 1)
        H = Jt @ minus_J
        D = np.zeros_like(H)
        D.reshape(-1, 9)[:, ::4] = H.reshape(-1, 9)[:, ::4] + 1e-12  # the diagonals
        return H, Jt @ r[:, :, None], D

    # the fit of every start, written when it stops (and for the rest after the last step)
    fit_X = np.empty((n_starts, 3))
    fit_A = np.empty(n_starts)
    fit_cost = np.empty(n_starts)
    fit_H = np.empty((n_starts, 3, 3))
    rows = np.arange(n_starts)  # the start of each running row

    r, A, mJ = resid(X)
    cost = (r[:, None, :] @ r[:, :, None])[:, 0, 0]
    H, b, D = normal_equations(mJ, r)
    lam = np.full(n_starts, 1e-3)
    for _ in range(_LM_ITERATIONS):
        step = _solve(H + lam[:, None, None] * D, b)[..., 0]
        xn = X + step
        rn, An, mJn = resid(xn)
        cn = (rn[:, None, :] @ rn[:, :, None])[:, 0, 0]
        better = cn < cost
        n_better = np.count_nonzero(better)
        if n_better == len(X):  # every start took its step: the trial arrays as they are
            X, r, A, mJ, cost = xn, rn, An, mJn, cn
            H, b, D = normal_equations(mJ, r)
            lam = np.maximum(lam / 10.0, 1e-9)
            stop = np.add.reduce(step * step, axis=1) < _STEP_TOL_SQ
        elif n_better:
            np.copyto(X, xn, where=better[:, None])
            np.copyto(r, rn, where=better[:, None])
            np.copyto(A, An, where=better)
            np.copyto(mJ, mJn, where=better[:, None, None])
            np.copyto(cost, cn, where=better)
            H, b, D = normal_equations(mJ, r)
            lam = np.where(better, np.maximum(lam / 10.0, 1e-9), lam * 10.0)
            # a running start's damping is at most 1e8, so only a rejected one passes it
            small = np.add.reduce(step * step, axis=1) < _STEP_TOL_SQ
            stop = (lam > 1e8) | (better & small)
        else:
            lam = lam * 10.0
            stop = lam > 1e8
        if not np.count_nonzero(stop):
            continue
        done = rows[stop]
        fit_X[done], fit_A[done] = X[stop], A[stop]
        fit_cost[done], fit_H[done] = cost[stop], H[stop]
        keep = ~stop
        rows, X, r, A, mJ, cost = rows[keep], X[keep], r[keep], A[keep], mJ[keep], cost[keep]
        H, b, D, lam = H[keep], b[keep], D[keep], lam[keep]
        if len(rows) == 0:
            break
    fit_X[rows], fit_A[rows], fit_cost[rows], fit_H[rows] = X, A, cost, H
    cov = _inverses(fit_H)
    fits = [
        RssiFit(
            position_m=fit_X[i].copy(),
            source_strength=float(fit_A[i]),
            chi2=float(fit_cost[i]),
            covariance_m2=cov[i].copy(),
        )
        for i in range(n_starts)
    ]
    fits.sort(key=lambda f: f.chi2)
    return fits
