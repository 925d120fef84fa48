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
    A is then the prior-weighted mean and the prior adds one residual."""
    c = np.asarray(centers_m, dtype=np.float64)
    z = np.asarray(rssi_db, dtype=np.float64)
    sigma_db = model.factor_sigma_db
    iterations = 30
    w_prior = 0.0 if strength_prior is None else 1.0 / strength_prior[1] ** 2
    a0 = 0.0 if strength_prior is None else float(strength_prior[0])
    w_meas = 1.0 / sigma_db**2
    X = np.array([np.asarray(x0, dtype=np.float64).reshape(3) for x0 in starts_m]).reshape(-1, 3)
    if len(X) == 0:
        return []

    def resid(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # every start at once: x (S, 3) -> r (S, R), A (S,), J (S, R, 3)
        s_, n_ = len(x), len(c)
        g, dg = model.profile_terms((x[:, None, :] - c[None, :, :]).reshape(-1, 3), n=n)
        g, dg = g.reshape(s_, n_), dg.reshape(s_, n_, 3)  # the model at A = 0, its gradient
        W = n_ * w_meas + w_prior
        A = (w_meas * np.sum(z[None, :] - g, axis=1) + w_prior * a0) / W
        r = (z[None, :] - g - A[:, None]) / sigma_db
        dA = -w_meas * dg.sum(axis=1) / W  # dA/dx (S, 3)
        J = (-dg - dA[:, None, :]) / sigma_db
        if w_prior > 0:
            r = np.concatenate([r, ((A - a0) * math.sqrt(w_prior))[:, None]], axis=1)
            J = np.concatenate([J, (dA * math.sqrt(w_prior))[:, None, :]], axis=1)
        return r, A, J

    # Levenberg-Marquardt from every start, batched: each start keeps its own damping and
    # stops on its own (a step below 1e-7 m, or the damping above 1e8)
    r, A, J = resid(X)
    cost = (r[:, None, :] @ r[:, :, None])[:, 0, 0]
    lam = np.full(len(X), 1e-3)
    running = np.ones(len(X), dtype=bool)
    for _ in range(iterations):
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
