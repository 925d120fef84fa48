"""Sphere geometry: points at given ranges from sensor positions, and their mirror images.

- :func:`multilaterate`: linearised least squares, refined by Gauss-Newton; with (nearly)
  coplanar centres the spheres meet in two mirror points either side of the plane and both are
  returned (the landmark initialisation's starts).
- :func:`trilaterate`: the belief-map policy's variant (weighted linearisation, a mirror pair
  or a single consistent point, normalised residuals).
- :func:`refine_spheres`: the damped Gauss-Newton both use on weighted |x - c_i| - r_i.
- :func:`mirror_points`: the plane reflection and sphere inversion of range-ratio sensing.

Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import ConfigError


@dataclass(frozen=True, slots=True)
class Candidate:
    """One multilateration solution: position_m (3,) [m] and its RMS range residual [m]."""

    position_m: np.ndarray
    rms_residual_m: float


def refine_spheres(
    x: np.ndarray,
    centres_m: np.ndarray,
    radii_m: np.ndarray,
    weights: np.ndarray,
    *,
    damping: float = 1e-9,
    tol_m: float = 1e-9,
    iterations: int = 10,
) -> np.ndarray:
    """Damped Gauss-Newton on weighted sphere residuals w_i (|x - c_i| - r_i) from x (3,) [m].

    centres_m (N, 3) [m], radii_m (N,) [m], weights (N,) [1/m] (1 / sigma_i, or ones).
    damping: added to J^T J's diagonal (keeps rank-deficient, coplanar problems sane); stops
    after iterations or once a step is shorter than tol_m [m]. Returns the refined x (3,).
    """
    damp = damping * np.eye(3)
    w_col = weights[:, None]
    for _ in range(iterations):
        diff = x - centres_m
        # np.linalg.norm(diff, axis=1) and np.linalg.norm(step), the same arithmetic without
        # their wrappers (this loop runs at every landmark initialisation attempt)
        sq = diff * diff
        d = np.maximum(np.sqrt(sq[:, 0] + sq[:, 1] + sq[:, 2]), 1e-9)  # epsilon at a centre
        r = (d - radii_m) * weights
        J = diff / d[:, None] * w_col
        JtJ = J.T @ J + damp
        step = np.linalg.solve(JtJ, -J.T @ r)
        x = x + step
        if math.sqrt(step.dot(step)) < tol_m:
            break
    return x


def _refine_normalised(
    x: np.ndarray, c: np.ndarray, r: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, float]:
    """:func:`refine_spheres` with trilaterate's settings; returns (x, normalised rms)."""
    x = refine_spheres(x, c, r, 1.0 / s, damping=1e-6, tol_m=1e-7)
    n = np.maximum(np.linalg.norm(x - c, axis=1), 1e-9)
    return x, float(np.sqrt(np.mean(((n - r) / s) ** 2)))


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
        x = refine_spheres(x, c, r, w) if not planar else x
        res = np.linalg.norm(x - c, axis=1) - r
        out.append(Candidate(position_m=x, rms_residual_m=float(np.sqrt(np.mean(res**2)))))
    if planar and np.linalg.norm(out[0].position_m - out[1].position_m) < 1e-9:
        out = out[:1]
    return out


@dataclass(frozen=True, slots=True)
class Fix:
    """Trilateration result.

    kind: "none" (not enough spheres or collinear centres), "pair" (mirror candidates),
    "single" (a consistent unique point). points_m: (0, 3), (2, 3) or (1, 3) [m].
    rms: per point, the RMS of the normalised range residuals [-].
    """

    kind: str
    points_m: np.ndarray
    rms: np.ndarray


NO_FIX = Fix("none", np.empty((0, 3)), np.empty(0))


def trilaterate(
    centres_m: np.ndarray,
    radii_m: np.ndarray,
    sigmas_m: np.ndarray,
    *,
    collinear_tol: float = 0.05,
    coplanar_tol: float = 0.15,
    max_rms: float = 2.0,
) -> Fix:
    """Sphere intersection by least squares: the mirror pair, or a single point.

    centres_m: (n, 3) [m]; radii_m, sigmas_m: (n,) [m]. Tolerances are ratios of singular
    values of the centred centre matrix (geometry), max_rms a normalised residual.
    """
    c = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii_m, dtype=np.float64).reshape(-1)
    s = np.asarray(sigmas_m, dtype=np.float64).reshape(-1)
    if c.shape[0] != r.shape[0] or r.shape != s.shape:
        raise ConfigError("trilaterate needs matching (n, 3) centres, (n,) radii and sigmas")
    if c.shape[0] < 3 or not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))):
        return NO_FIX
    w = 1.0 / s**2
    w = w / w.sum()
    c_mean = w @ c
    k = np.sum(c**2, axis=1) - r**2
    A = 2.0 * (c - c_mean)
    b = k - w @ k
    sw = np.sqrt(w)[:, None]
    U, sv, Vt = np.linalg.svd(sw * A, full_matrices=True)
    if sv[0] <= 1e-12 or sv[1] < collinear_tol * sv[0]:
        return NO_FIX
    bw = sw[:, 0] * b
    # Solution restricted to the two strong directions (min-norm along the weak one).
    coef = (U[:, :2].T @ bw) / sv[:2]
    x_p = Vt[:2].T @ coef
    n = Vt[2]
    # |x_p + t n - c_i|^2 = r_i^2, averaged with the weights: t^2 + 2 t beta + gamma = 0.
    dp = x_p - c
    beta = float(w @ (dp @ n))
    gamma = float(w @ (np.sum(dp**2, axis=1) - r**2))
    disc = beta**2 - gamma
    roots = [-beta] if disc <= 0 else [-beta + math.sqrt(disc), -beta - math.sqrt(disc)]
    pair = [_refine_normalised(x_p + t * n, c, r, s) for t in roots]
    if sv[2] >= coplanar_tol * sv[0]:
        x_full = x_p + n * float((U[:, 2] @ bw) / sv[2])
        x1, rms1 = _refine_normalised(x_full, c, r, s)
        if rms1 <= max_rms:
            return Fix("single", x1[None, :], np.array([rms1]))
    if len(pair) == 1:
        pair = pair * 2
    pts = np.array([p for p, _ in pair])
    return Fix("pair", pts, np.array([q for _, q in pair]))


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
