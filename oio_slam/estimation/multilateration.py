"""Sphere intersection (the paper's belief map): points at given ranges from sensor positions.

With sensor positions spanning 3-D there is one solution; with (nearly) coplanar positions
the spheres meet in two mirror points either side of the plane and both are returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np


@dataclass(frozen=True, slots=True)
class Candidate:
    """One multilateration solution: position_m (3,) [m] and its RMS range residual [m]."""

    position_m: np.ndarray
    rms_residual_m: float


def _refine(x: np.ndarray, centers: np.ndarray, radii: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A few damped Gauss-Newton steps on weighted sphere residuals |x - c_i| - r_i."""
    for _ in range(10):
        diff = x - centers
        d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
        r = (d - radii) * w
        J = diff / d[:, None] * w[:, None]
        JtJ = J.T @ J + 1e-9 * np.eye(3)
        step = np.linalg.solve(JtJ, -J.T @ r)
        x = x + step
        if np.linalg.norm(step) < 1e-9:
            break
    return x


def multilaterate(
    centers_m: np.ndarray,
    radii_m: np.ndarray,
    sigmas_m: np.ndarray | None = None,
    planar_ratio: float = 0.05,
) -> list[Candidate]:
    """Intersect spheres (N, 3) centres [m], (N,) radii [m] (N >= 4).

    Returns one candidate, or two mirror candidates when the centres are (nearly) coplanar:
    the smallest singular value of the centred positions below planar_ratio times the largest.
    Empty list when the geometry is degenerate (centres collinear or coincident).
    """
    c = np.asarray(centers_m, dtype=np.float64)
    r = np.asarray(radii_m, dtype=np.float64)
    w = np.ones_like(r) if sigmas_m is None else 1.0 / np.asarray(sigmas_m, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) != len(r) or len(c) < 4:
        return []
    mean = c.mean(axis=0)
    _, s, vt = np.linalg.svd(c - mean, full_matrices=False)
    if s[0] < 1e-9 or s[1] < planar_ratio * s[0]:
        return []  # coincident or collinear: a circle of solutions
    # Linearised: 2 (c_i - c_mean) . x = |c_i|^2 - mean|c|^2 - r_i^2 + mean r^2
    M = 2.0 * (c - mean)
    b = (np.sum(c**2, axis=1) - np.mean(np.sum(c**2, axis=1))) - (r**2 - np.mean(r**2))
    planar = s[2] < planar_ratio * s[0]
    if not planar:
        x0, *_ = np.linalg.lstsq(M, b, rcond=None)
        starts = [x0]
    else:
        basis = vt[:2]  # in-plane directions
        normal = vt[2]
        # x = mean + basis^T y + t normal; the in-plane part from M x = b (M normal ~ 0)
        y, *_ = np.linalg.lstsq(M @ basis.T, b - M @ mean, rcond=None)
        x0 = mean + basis.T @ y
        # |x0 + t n - c_i|^2 = r_i^2, averaged over i: t^2 + 2 beta t + gamma = 0
        diff = x0 - c
        beta = float(np.mean(diff @ normal))
        gamma = float(np.mean(np.sum(diff**2, axis=1) - r**2))
        disc = beta * beta - gamma
        t = np.sqrt(max(disc, 0.0))
        starts = [x0 + (-beta + t) * normal, x0 + (-beta - t) * normal]
    out: list[Candidate] = []
    for x in starts:
        x = _refine(x, c, r, w) if not planar else x
        res = np.linalg.norm(x - c, axis=1) - r
        out.append(Candidate(position_m=x, rms_residual_m=float(np.sqrt(np.mean(res**2)))))
    if planar and np.linalg.norm(out[0].position_m - out[1].position_m) < 1e-9:
        out = out[:1]
    return out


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
    n: float,
    sigma_db: float,
    starts_m: list[np.ndarray],
    min_range_m: float = 1e-3,
    iterations: int = 30,
    strength_prior: tuple[float, float] | None = None,
    near_field_m: float = 0.0,
) -> list[RssiFit]:
    """Local least-squares fits of rssi = A - 10 n log10|x - c_i| from each start, with A
    profiled out in closed form; returns one fit per start, best (lowest chi2) first.

    strength_prior: optional (A0, sigma_A) [dB], a Gaussian prior on A (a calibrated source
    strength). Without it, sensors on one arc or sphere cannot tell a source from its
    inversion in that sphere (the scale of all ranges trades against A); with it, they can.
    A is then the prior-weighted mean and the prior adds one residual.

    near_field_m: near-field radius d0 [m]: |x - c_i|^2 -> |x - c_i|^2 + d0^2 (see
    oio_slam.factors.rssi); 0 = plain model."""
    c = np.asarray(centers_m, dtype=np.float64)
    z = np.asarray(rssi_db, dtype=np.float64)
    k = 10.0 * n / np.log(10.0)
    w_prior = 0.0 if strength_prior is None else 1.0 / strength_prior[1] ** 2
    a0 = 0.0 if strength_prior is None else float(strength_prior[0])
    w_meas = 1.0 / sigma_db**2
    d0_sq = float(near_field_m) ** 2

    def resid(x: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        diff = x - c
        d2 = np.maximum(np.sum(diff**2, axis=1) + d0_sq, min_range_m**2)  # d_eff^2
        g = -0.5 * k * np.log(d2)  # -10 n log10 d_eff
        W = len(z) * w_meas + w_prior
        A = float((w_meas * np.sum(z - g) + w_prior * a0) / W)
        r = (z - g - A) / sigma_db
        dg = -k * diff / d2[:, None]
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


def mirror_points(centers_m: np.ndarray, x_m: np.ndarray) -> list[np.ndarray]:
    """The two classic ambiguities of range-ratio sensing (unknown source strength) for a
    candidate x (3,) [m] seen from sensor positions (N, 3) [m]:

    - reflection across the best-fit plane of the sensor positions (coplanar sensors);
    - inversion in the best-fit sphere of the sensor positions: for sensors on a sphere of
      centre o and radius R, x' = o + R^2 (x - o) / |x - o|^2 has every distance scaled by the
      same factor, which an unknown A absorbs exactly (sensors on an arc of a circle).
    """
    c = np.asarray(centers_m, dtype=np.float64)
    x = np.asarray(x_m, dtype=np.float64)
    out = []
    mean = c.mean(axis=0)
    _, _, vt = np.linalg.svd(c - mean, full_matrices=False)
    normal = vt[-1]
    out.append(x - 2.0 * ((x - mean) @ normal) * normal)
    # sphere fit |c - o|^2 = R^2  ->  2 c.o + (R^2 - |o|^2) = |c|^2, linear in (o, R^2 - |o|^2)
    M = np.hstack([2.0 * c, np.ones((len(c), 1))])
    sol, *_ = np.linalg.lstsq(M, np.sum(c**2, axis=1), rcond=None)
    o = sol[:3]
    R2 = sol[3] + o @ o
    v = x - o
    if R2 > 0 and v @ v > 1e-12 and np.all(np.isfinite(o)):
        out.append(o + R2 * v / (v @ v))
    return out
