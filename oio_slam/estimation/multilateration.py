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
    cost is the number of numpy calls per iteration: every start is stepped each iteration
    (a stopped one is carried unchanged), none is gathered or scattered by index."""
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
    eye = np.eye(3)

    def resid(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # every start at once: x (S, 3) -> r (S, R), A (S,), J (S, R, 3)
        g, dg = model.profile_terms((x[:, None, :] - c[None, :, :]).reshape(-1, 3), n=n)
        # the model at A = 0 and its gradient
        g, dg = g.reshape(n_starts, n_readings), dg.reshape(n_starts, n_readings, 3)
        zg = z[None, :] - g
        A = (w_meas * zg.sum(axis=1) + w_prior * a0) / W
        r = (zg - A[:, None]) / sigma_db
        dA = -w_meas * dg.sum(axis=1) / W  # dA/dx (S, 3)
        J = (-dg - dA[:, None, :]) / sigma_db
        if w_prior > 0:
            r = np.concatenate([r, ((A - a0) * math.sqrt(w_prior))[:, None]], axis=1)
            J = np.concatenate([J, (dA * math.sqrt(w_prior))[:, None, :]], axis=1)
        return r, A, J

    def normal_equations(J: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, ...]:
        # J^T J (S, 3, 3), -J^T r (S, 3, 1) and Marquardt's scaling diag(J^T J) (S, 3, 3)
        Jt = J.transpose(0, 2, 1)
        H = Jt @ J
        D = (np.diagonal(H, axis1=1, axis2=2) + 1e-12)[:, :, None] * eye[None]
        return H, -(Jt @ r[:, :, None]), D

    r, A, J = resid(X)
    cost = (r[:, None, :] @ r[:, :, None])[:, 0, 0]
    H, b, D = normal_equations(J, r)
    lam = np.full(n_starts, 1e-3)
    running = np.ones(n_starts, dtype=bool)
    every_start_runs = True
    for _ in range(_LM_ITERATIONS):
        M = H + lam[:, None, None] * D
        if not every_start_runs:
            M[~running] = eye  # a stopped start's system is not solved again
        step = np.linalg.solve(M, b)[..., 0]
        xn = X + step
        rn, An, Jn = resid(xn)
        cn = (rn[:, None, :] @ rn[:, :, None])[:, 0, 0]
        better = cn < cost
        if not every_start_runs:
            better &= running
        rejected = running ^ better  # running and not better
        moved = bool(better.any())
        if moved and better.all():  # every start took its step: the trial arrays as they are
            X, r, A, J, cost = xn, rn, An, Jn, cn
        elif moved:
            X[better], r[better], A[better] = xn[better], rn[better], An[better]
            J[better], cost[better] = Jn[better], cn[better]
        if moved:
            H, b, D = normal_equations(J, r)
        lam = np.where(rejected, lam * 10.0, lam)
        stop = rejected & (lam > 1e8)
        if moved:
            lam = np.where(better, np.maximum(lam / 10.0, 1e-9), lam)
            stop |= better & (np.sqrt(np.add.reduce(step * step, axis=1)) < 1e-7)
        if stop.any():
            running = running & ~stop
            every_start_runs = False
            if not running.any():
                break
    fits = []
    for i in range(len(X)):
        try:
            cov = np.linalg.inv(J[i].T @ J[i])
        except np.linalg.LinAlgError:
            cov = np.full((3, 3), np.inf)
        fits.append(
            RssiFit(
                position_m=X[i].copy(),
                source_strength=float(A[i]),
                chi2=float(cost[i]),
                covariance_m2=cov,
            )
        )
    fits.sort(key=lambda f: f.chi2)
    return fits
