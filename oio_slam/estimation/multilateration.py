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

    def resid(x: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        diff = x - c
        g, dg = model.profile_terms(diff, n=n)  # the model at A = 0, its gradient
        W = len(z) * w_meas + w_prior
        A = float((w_meas * np.sum(z - g) + w_prior * a0) / W)
        r = (z - g - A) / sigma_db
        dA = -w_meas * dg.sum(axis=0) / W  # dA/dx
        J = (-dg - dA) / sigma_db
        if w_prior > 0:
            r = np.append(r, (A - a0) * math.sqrt(w_prior))
            J = np.vstack([J, dA * math.sqrt(w_prior)])
        return r, A, J

    fits = []
    for x0 in starts_m:
        x = np.asarray(x0, dtype=np.float64).copy()
        r, A, J = resid(x)
        cost = float(r @ r)
        lam = 1e-3
        for _ in range(iterations):
            H = J.T @ J
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -J.T @ r)
            xn = x + step
            rn, An, Jn = resid(xn)
            cn = float(rn @ rn)
            if cn < cost:
                x, r, A, J, cost = xn, rn, An, Jn, cn
                lam = max(lam / 10.0, 1e-9)
                if np.linalg.norm(step) < 1e-7:
                    break
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        try:
            cov = np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            cov = np.full((3, 3), np.inf)
        fits.append(RssiFit(position_m=x, source_strength=A, chi2=cost, covariance_m2=cov))
    fits.sort(key=lambda f: f.chi2)
    return fits
