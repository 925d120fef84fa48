"""The active seeker's scoring written the plain way (whole-array numpy, no caches), as it was
before the vectorised and cached versions in GridBelief and ActiveSeeker: the tests run both
and require the same numbers, bit for bit, and the same actions.

install(monkeypatch) swaps these in for the fast versions.
"""

from __future__ import annotations

import math

import numpy as np

from oio_slam.control.active import ActiveSeeker
from oio_slam.estimation.belief import _LOG_SQRT_2PI, GridBelief


def _plain_entropy(q: np.ndarray, axis: int) -> np.ndarray:
    q = np.clip(q, 1e-300, 1.0)
    return -(q * np.log(q)).sum(axis=axis)


def joint(self: GridBelief) -> np.ndarray:
    if self._joint is None:
        m = float(self._log_post.max())
        w = np.exp(np.maximum(self._log_post - m, -700.0))
        total = float(w.sum())
        self._log_z = m + math.log(total)
        self._joint = w / total
        self._cell_w = self._joint.sum(axis=1)
    return self._joint


def weights(self: GridBelief) -> np.ndarray:
    joint(self)
    return self._cell_w


def peak(self: GridBelief) -> np.ndarray:
    return self.cells_m[int(np.argmax(weights(self)))].copy()


def mean(self: GridBelief) -> np.ndarray:
    return weights(self) @ self.cells_m


def covariance(self: GridBelief) -> np.ndarray:
    w = weights(self)
    dx = self.cells_m - w @ self.cells_m
    return (dx * w[:, None]).T @ dx


def strength_weights(self: GridBelief) -> np.ndarray:
    return joint(self).sum(axis=0)


def mass_within(self: GridBelief, point_m: np.ndarray, radius_m: float) -> float:
    d = np.linalg.norm(self.cells_m - np.asarray(point_m, dtype=np.float64), axis=1)
    return float(weights(self)[d <= radius_m].sum())


def density_ratio(self: GridBelief, point_m: np.ndarray) -> float:
    w = weights(self)
    j = int(np.argmin(np.linalg.norm(self.cells_m - np.asarray(point_m, float), axis=1)))
    return float(w[j] / w.max())


def entropy(self: GridBelief) -> float:
    w = weights(self)
    w = w[w > 0]
    return float(-(w * np.log(w)).sum())


def _outcome_table(self: GridBelief) -> tuple[np.ndarray, np.ndarray]:
    if self._outcome_tab is None:
        pa = joint(self).sum(axis=0)
        tab = np.einsum("dab,a->db", self._probs_tab, pa / pa.sum())
        self._outcome_tab = (tab, _plain_entropy(tab, 1))
    return self._outcome_tab


def sensing_value(self: GridBelief, points_m, radius_m, rng, samples=None):
    ci = self.sample(rng) if samples is None else np.asarray(samples)
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    d = np.linalg.norm(pts[:, None, :] - self.cells_m[ci][None, :, :], axis=2)
    tab, ent = _outcome_table(self)
    b = self._bins(d)
    info = np.maximum(_plain_entropy(tab[b].mean(axis=1), 1) - ent[b].mean(axis=1), 0.0)
    return info, (d <= radius_m).mean(axis=1)


def log_likelihood(self: GridBelief, rssi, sensor_positions_m, still_s=None) -> np.ndarray:
    z = np.asarray(rssi, dtype=np.float64).reshape(-1)
    p = np.asarray(sensor_positions_m, dtype=np.float64).reshape(-1, 3)
    settled = self._settled(z.size, still_s)
    out = np.zeros_like(self._log_post)
    lk = self.likelihood
    s = lk.sigma_db
    for zr, pr, ok in zip(z, p, settled, strict=True):
        i = self._bins(np.linalg.norm(self.cells_m - pr, axis=1))
        if self._cens_tab is not None and lk.censor_db is not None and zr <= lk.censor_db:
            far = self._cens_far_tab if self._cens_far_tab is not None else self._cens_tab
            out += (self._cens_tab if ok else far)[i]
        elif self.heteroscedastic and ok:
            r = (zr - self._mu_tab[i]) / self._sig_tab[i][:, None]
            r *= r
            r *= -0.5
            r -= (self._log_sig_tab[i] + _LOG_SQRT_2PI)[:, None]
            out += r
        else:
            r = (zr - self._mu_tab[i]) / s
            out += -0.5 * r * r - math.log(s) - _LOG_SQRT_2PI
    return out


def candidates(self: ActiveSeeker, nose, extra, shell_about=None):
    from oio_slam.control.active import _DIRECTIONS, _SHELL

    c = self.config
    parts = [np.asarray(nose, float)[None, :]]
    parts += [nose + m * c.step_m * _DIRECTIONS for m in c.lookahead_actions]
    parts += [np.asarray(e, float).reshape(1, 3) for e in extra]
    n_plain = sum(len(q) for q in parts)
    if shell_about is not None:
        centre = np.asarray(shell_about, float)
        parts += [centre + r * _SHELL for r in c.shell_radii_m]
    pts = self.workspace.clip_many(np.vstack(parts))
    shell = np.arange(len(pts)) >= n_plain
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    tol = np.where(shell, 5e-3, 0.25 * c.step_m)
    close = np.tril(d <= tol[:, None], k=-1)
    keep = ~close.any(axis=1)
    return pts[keep], shell[keep]


def decorrelation(self: ActiveSeeker, points, t_s):
    c = self.config
    if not self._readings:
        return np.ones(len(points))
    ts = np.array([r[0] for r in self._readings])
    ps = np.array([r[1] for r in self._readings])
    dt = (t_s + c.sensing_period_s) - ts
    dx = np.linalg.norm(points[:, None, :] - ps[None, :, :], axis=2)
    rho = np.exp(-dt / c.correlation_time_s)[None, :] * np.exp(-dx / c.correlation_length_m)
    return 1.0 - rho.max(axis=1)


def excluded(self: ActiveSeeker, points):
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    if not self._refused:
        return np.zeros(len(pts), dtype=bool)
    ref = np.array([p for _, p in self._refused])
    d = np.linalg.norm(pts[:, None, :] - ref[None, :, :], axis=2)
    return np.any(d <= self.config.refusal_radius_m, axis=1)


_BELIEF = (
    joint,
    weights,
    peak,
    mean,
    covariance,
    strength_weights,
    mass_within,
    density_ratio,
    entropy,
    _outcome_table,
    sensing_value,
    log_likelihood,
)
_SEEKER = {"candidates": candidates, "_decorrelation": decorrelation, "excluded": excluded}


def install(monkeypatch) -> None:
    """Swap the plain versions in for GridBelief's and ActiveSeeker's fast ones."""
    for fn in _BELIEF:
        monkeypatch.setattr(GridBelief, fn.__name__, fn)
    for name, fn in _SEEKER.items():
        monkeypatch.setattr(ActiveSeeker, name, fn)
