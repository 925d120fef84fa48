"""Pure helpers for the visualisation (no rerun import): covariance ellipsoids, colours, grids.

Quaternions are x, y, z, w (rerun's order), produced by oio_slam.kinematics.conversions.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.stats import chi2

from oio_slam.errors import OioSlamError
from oio_slam.kinematics.conversions import rotation_to_quat_xyzw

logger = logging.getLogger(__name__)


class VizError(OioSlamError, ValueError):
    """Bad input handed to the visualisation (a non-finite or non-symmetric covariance...)."""


#: Default probability mass inside a landmark ellipsoid (chi-square, 3 dof): k = 2.796.
DEFAULT_ELLIPSOID_PROB = 0.95


def chi2_scale(prob: float = DEFAULT_ELLIPSOID_PROB, dof: int = 3) -> float:
    """k such that the k-sigma ellipsoid of a dof-dimensional Gaussian holds `prob` of its mass:
    k = sqrt(chi2.ppf(prob, dof)). For dof 3: 0.199 -> 1.0, 0.95 -> 2.796, 0.99 -> 3.368."""
    if not (0.0 < prob < 1.0):
        raise VizError(f"ellipsoid probability must be in (0, 1), got {prob}")
    if dof < 1:
        raise VizError(f"dof must be >= 1, got {dof}")
    return float(math.sqrt(chi2.ppf(prob, dof)))


def covariance_to_ellipsoid(cov_m2: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """(3, 3) covariance [m^2] -> (half_sizes (3,) [m], quaternion (4,) x y z w).

    The ellipsoid {x : x^T cov^-1 x <= k^2} has semi-axes k * sqrt(eigenvalues) along the
    eigenvectors; the quaternion rotates the unit axes onto those eigenvectors (a proper
    rotation: one eigenvector is flipped if the eigenbasis is left-handed). Tiny negative
    eigenvalues from round-off are clipped to 0.
    """
    C = np.asarray(cov_m2, dtype=np.float64)
    if C.shape != (3, 3):
        raise VizError(f"covariance must be (3, 3), got {C.shape}")
    if not np.isfinite(C).all():
        raise VizError("covariance has NaN or infinite entries")
    scale = max(float(np.abs(C).max()), 1e-300)
    if np.abs(C - C.T).max() > 1e-9 * scale:
        raise VizError("covariance is not symmetric")
    if not (k > 0 and math.isfinite(k)):
        raise VizError(f"ellipsoid scale k must be > 0, got {k}")
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    if w.min() < -1e-9 * scale:
        raise VizError(f"covariance is not positive semi-definite (eigenvalue {w.min():.3g})")
    w = np.clip(w, 0.0, None)
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    return k * np.sqrt(w), rotation_to_quat_xyzw(V)


def ellipsoids_from_covariances(
    covs_m2: np.ndarray, k: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batch of (L, 3, 3) covariances -> half_sizes (L, 3) [m], quaternions (L, 4) x y z w,
    sigma (L,) [m] = sqrt(largest eigenvalue) (Landmark.sigma_m). Same result as
    covariance_to_ellipsoid on each, with one batched eigendecomposition.

    One that covariance_to_ellipsoid rejects is drawn as a point (zero half sizes, identity
    rotation, sigma NaN) and logged at warning level, so a bad estimate never stops a trial.
    """
    C = np.asarray(covs_m2, dtype=np.float64).reshape(-1, 3, 3)
    n = len(C)
    halves = np.zeros((n, 3))
    quats = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (n, 1))
    sigmas = np.full(n, math.nan)
    if n == 0:
        return halves, quats, sigmas
    if not (k > 0 and math.isfinite(k)):
        raise VizError(f"ellipsoid scale k must be > 0, got {k}")
    finite = np.asarray(np.isfinite(C).all(axis=(1, 2)))
    Cs = np.where(finite[:, None, None], C, 0.0)
    scale = np.maximum(np.abs(Cs).max(axis=(1, 2)), 1e-300)
    sym = np.abs(Cs - Cs.transpose(0, 2, 1)).max(axis=(1, 2)) <= 1e-9 * scale
    w, V = np.linalg.eigh(0.5 * (Cs + Cs.transpose(0, 2, 1)))
    psd = w[:, 0] >= -1e-9 * scale
    ok = finite & sym & psd
    flip = np.linalg.det(V) < 0
    V[flip, :, 0] *= -1.0
    w = np.clip(w, 0.0, None)
    for i in range(n):
        if not ok[i]:
            why = "non-finite" if not finite[i] else ("not symmetric" if not sym[i] else "not PSD")
            logger.warning("covariance %d not drawable (%s): drawn as a point", i, why)
            continue
        halves[i] = k * np.sqrt(w[i])
        quats[i] = rotation_to_quat_xyzw(V[i])
        sigmas[i] = math.sqrt(w[i, -1])
    return halves, quats, sigmas


_RANK_COLORS = np.array(
    [
        [230, 60, 50, 255],  # rank 0: red, the best candidate
        [245, 160, 40, 255],
        [240, 220, 60, 255],
        [80, 170, 240, 255],
    ],
    dtype=np.uint8,
)
_OTHER = np.array([150, 150, 150, 200], dtype=np.uint8)


def rank_colors(ranks: np.ndarray) -> np.ndarray:
    """(N,) landmark ranks -> (N, 4) RGBA uint8: best red, then orange, yellow, blue, grey."""
    r = np.asarray(ranks, dtype=np.int64).ravel()
    out = np.tile(_OTHER, (len(r), 1))
    ok = (r >= 0) & (r < len(_RANK_COLORS))
    out[ok] = _RANK_COLORS[r[ok]]
    return out


# one colour per sensor, the same in every signal plot (rerun's own pick hashes the entity
# path, so one sensor would change colour from plot to plot and two could share one)
_SENSOR_COLORS = np.array(
    [[220, 70, 70], [60, 130, 230], [60, 180, 90], [230, 150, 30], [150, 90, 210]],
    dtype=np.uint8,
)


def sensor_color(sensor_id: int) -> tuple[int, int, int]:
    """RGB of sensor `sensor_id` (>= 0) in the signal plots; the palette repeats past 5."""
    if sensor_id < 0:
        raise ValueError(f"sensor id must be >= 0, got {sensor_id}")
    r, g, b = (int(v) for v in _SENSOR_COLORS[sensor_id % len(_SENSOR_COLORS)])
    return r, g, b


def concentration_colors(values: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """(N,) concentrations [ppm] >= 0 -> (N, 4) RGBA uint8 on a log scale (viridis), with
    alpha rising with concentration so an empty background stays see-through."""
    from matplotlib import colormaps  # lazy: only plume slices need it

    c = np.nan_to_num(np.asarray(values, dtype=np.float64).ravel(), nan=0.0, posinf=0.0)
    c = np.clip(c, 0.0, None)
    top = float(c.max()) if vmax is None else float(vmax)
    if top <= 0:
        x = np.zeros_like(c)
    else:
        x = np.clip(np.log1p(c / top * 1e3) / np.log1p(1e3), 0.0, 1.0)
    rgba = (colormaps["viridis"](x) * 255).astype(np.uint8)
    rgba[:, 3] = (40 + 215 * x).astype(np.uint8)
    return rgba


def plane_grid(
    x_range_m: tuple[float, float], y_range_m: tuple[float, float], z_m: float, n: int = 40
) -> np.ndarray:
    """An n x n grid of points (n*n, 3) [m] on the horizontal plane z = z_m."""
    if n < 2:
        raise VizError(f"grid needs n >= 2, got {n}")
    xs = np.linspace(*x_range_m, n)
    ys = np.linspace(*y_range_m, n)
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, float(z_m))])


#: Colour of a candidate that cannot be chosen (a score of -inf or NaN), RGBA.
EXCLUDED_COLOR = np.array([110, 110, 110, 160], dtype=np.uint8)


def score_colors(scores: np.ndarray) -> np.ndarray:
    """(P,) candidate scores -> (P, 4) RGBA uint8 (plasma, lowest finite score dark, highest
    bright yellow); a score that is not finite (-inf: excluded) grey."""
    from matplotlib import colormaps  # lazy: only decisions need it

    s = np.asarray(scores, dtype=np.float64).ravel()
    ok = np.isfinite(s)
    out = np.tile(EXCLUDED_COLOR, (len(s), 1))
    if np.any(ok):
        lo, hi = float(s[ok].min()), float(s[ok].max())
        x = (s[ok] - lo) / (hi - lo) if hi > lo else np.ones(int(ok.sum()))
        out[ok] = (colormaps["plasma"](x) * 255).astype(np.uint8)
    return out


def mass_colors(mass: np.ndarray) -> np.ndarray:
    """(C,) posterior masses >= 0 -> (C, 4) RGBA uint8 (inferno, as a fraction of the largest
    mass), alpha rising with the mass so a spread belief stays see-through."""
    from matplotlib import colormaps  # lazy: only decisions need it

    w = np.clip(np.nan_to_num(np.asarray(mass, dtype=np.float64).ravel(), nan=0.0), 0.0, None)
    top = float(w.max()) if w.size else 0.0
    x = w / top if top > 0 else np.zeros_like(w)
    rgba = (colormaps["inferno"](0.25 + 0.75 * x) * 255).astype(np.uint8)
    rgba[:, 3] = (60 + 195 * x).astype(np.uint8)
    return rgba
