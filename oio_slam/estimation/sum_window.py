"""The recent readings under the summed measurement and the scan for one more source, shared
by the online estimators that read the sum (the joint EKF, oio_slam.estimation.ekf_sum, and
the iSAM2 graph with isam2.measurement = "sum", oio_slam.estimation.isam2).

:class:`SumWindow` keeps the last ekf.sum_window_readings usable readings (sensor position,
reading, the factor sigma each was weighed with); chi-squares are in factor sigmas, one-sided
for non-detections, at the landmarks given; one source's penalty is sum_count_penalty *
4 ln(N_eff), N_eff = the window's readings / rssi.correlation_readings (the BIC of 4
parameters). The scan (:meth:`SumWindow.addition`): a grid over the window's sensor positions
(widened by SCAN_MARGIN_M, ekf.sum_scan_grid_m apart, init.min_separation_m from every live
landmark) times SCAN_STRENGTHS_DB about the calibrated a_db; the source that, added to the sum,
lowers the window's chi-square most, refined by Gauss-Newton on the window's readings with
the other landmarks held, is one more source when it pays the penalty and stays in the
scanned box.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from oio_slam.estimation.config import EstimatorConfig

#: the scan's grid covers the window's sensor positions widened by this on every side [m]
SCAN_MARGIN_M = 0.10
#: the strengths the scan tries at every grid point, about the model's calibrated a_db [dB]
SCAN_STRENGTHS_DB = np.arange(-24.0, 12.1, 6.0)
#: the scan evaluates at most this many (point, strength, reading) terms at once
SCAN_CHUNK = 2_000_000


class SumWindow:
    """The last config.ekf.sum_window_readings usable readings: (sensor position (3,) [m],
    rssi [dB], factor sigma [dB]) each (see the module docstring)."""

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.readings: deque[tuple[np.ndarray, float, float]] = deque(
            maxlen=config.ekf.sum_window_readings
        )

    def __len__(self) -> int:
        return len(self.readings)

    def append(self, reading: tuple[np.ndarray, float, float]) -> None:
        self.readings.append(reading)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The window's sensor positions (M, 3) [m], readings (M,) [dB], factor sigmas (M,)."""
        w = self.readings
        return (
            np.array([e[0] for e in w]).reshape(-1, 3),
            np.array([e[1] for e in w]),
            np.array([e[2] for e in w]),
        )

    def refine(
        self, x0: np.ndarray, X: np.ndarray, iterations: int = 10
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """Gauss-Newton on new landmarks x0 ((4,) or (K, 4)) [t m, A dB] over the window's
        readings under the sum with landmarks X (J, 4) held (J may be 0), the loose landmark
        and strength priors about x0 (steps halved until the cost falls). Returns (x, shaped
        as x0, the window's chi-square with it, the inverse information (4K, 4K) of the
        window's readings and the priors at x)."""
        cfg, model = self.config, self.config.rssi
        pos, z, sig = self.arrays()
        pri = cfg.priors
        k = x0.size // 4
        lam = np.tile([1.0 / pri.landmark_sigma_m**2] * 3 + [1.0 / pri.strength_sigma_db**2], k)
        flat0 = x0.ravel()

        def terms(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
            Xs = np.vstack([X.reshape(-1, 4), x.reshape(-1, 4)])
            r, d_src, d_a, _ = model.residual_sum(pos, Xs[:, :3], Xs[:, 3], z)
            e = r / sig
            Jr = np.concatenate([d_src[:, -k:, :], d_a[:, -k:, None]], axis=2)
            Jr = Jr.reshape(len(z), 4 * k) / sig[:, None]
            dx = x - flat0
            return float(e @ e + dx @ (lam * dx)), e, Jr

        x = flat0.copy()
        cost, e, Jr = terms(x)
        for _ in range(iterations):
            step = np.linalg.solve(Jr.T @ Jr + np.diag(lam), -(Jr.T @ e + lam * (x - flat0)))
            for _half in range(6):
                c_new, e_new, J_new = terms(x + step)
                if c_new < cost:
                    break
                step = 0.5 * step
            else:
                break
            x, cost, e, Jr = x + step, c_new, e_new, J_new
            if float(np.max(np.abs(step))) < 1e-6:
                break
        P = np.linalg.inv(Jr.T @ Jr + np.diag(lam))
        return x.reshape(x0.shape), float(e @ e), 0.5 * (P + P.T)

    def chi2(self, X: np.ndarray) -> float:
        """The window's chi-square under the sum of landmarks X (J, 4) (J = 0: the floor)."""
        model = self.config.rssi
        pos, z, sig = self.arrays()
        if len(X) == 0:
            floor = np.full(len(z), model.rssi_from_concentration(0.0))
            r = np.asarray(model.residual(floor, z)[0])
        else:
            r = model.residual_sum(pos, X[:, :3], X[:, 3], z)[0]
        return float(np.sum((r / sig) ** 2))

    def grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The scan's grid (G, 3) [m]: the window's sensors' box widened by SCAN_MARGIN_M,
        sum_scan_grid_m apart; each point's source at the calibrated a_db in concentration at
        every window reading (G, M); the box's corners (2, 3) [m]."""
        cfg, model = self.config, self.config.rssi
        pos, _, _ = self.arrays()
        lo, hi = pos.min(axis=0) - SCAN_MARGIN_M, pos.max(axis=0) + SCAN_MARGIN_M
        axes = [np.arange(lo[k], hi[k] + 1e-9, cfg.ekf.sum_scan_grid_m) for k in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        off = grid[:, None, :] - pos[None, :, :]
        lin = np.power(10.0, model.predict_sq(np.einsum("gmk,gmk->gm", off, off)) / 10.0)
        return grid, lin, np.array([lo, hi])

    def best_addition(
        self, X: np.ndarray, away_m: np.ndarray, grid: np.ndarray, lin: np.ndarray
    ) -> tuple[float, np.ndarray]:
        """The grid point and strength (x0 (4,)) whose source, added to the sum of landmarks
        X (J, 4), gives the window's lowest chi-square (returned with it), over the points of
        grid (G, 3) [m] (lin: :meth:`grid`'s) init.min_separation_m from every position in
        away_m (K, 3) [m]. (inf, nan) when no point is left."""
        cfg, model = self.config, self.config.rssi
        pos, z, sig = self.arrays()
        if len(X):  # the summed prediction in concentration: a point's source adds to it
            base = np.power(10.0, model.predict_sum(pos, X[:, :3], X[:, 3])[0] / 10.0)
        else:
            base = np.zeros(len(z))
        ok = np.ones(len(grid), bool)
        if len(away_m):
            gap = np.min(np.linalg.norm(grid[:, None, :] - away_m[None, :, :], axis=2), axis=1)
            ok = gap >= cfg.init.min_separation_m
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            return math.inf, np.full(4, math.nan)
        scale = np.power(10.0, SCAN_STRENGTHS_DB / 10.0)  # about the calibrated a_db
        best = (math.inf, 0, 0)
        chunk = max(1, SCAN_CHUNK // (len(scale) * len(z)))
        for s0 in range(0, len(idx), chunk):
            rows = idx[s0 : s0 + chunk]
            total = 10.0 * np.log10(base + lin[rows][:, None, :] * scale[None, :, None])
            r = np.asarray(model.residual(total, z)[0])
            c = np.sum((r / sig) ** 2, axis=2)  # (points, strengths)
            q = int(np.argmin(c))
            if c.flat[q] < best[0]:
                best = (float(c.flat[q]), int(rows[q // len(scale)]), q % len(scale))
        x0 = np.concatenate([grid[best[1]], [model.a_db + SCAN_STRENGTHS_DB[best[2]]]])
        return best[0], x0

    def penalty(self) -> float:
        """What one source must earn in the window's chi-square: sum_count_penalty times the
        BIC's 4 ln(N_eff) (position and strength), N_eff = window readings / tau."""
        n_eff = len(self.readings) / self.config.rssi.correlation_readings
        return self.config.ekf.sum_count_penalty * 4.0 * math.log(max(n_eff, math.e))

    def addition(
        self,
        X: np.ndarray,
        live_m: np.ndarray,
        now: float,
        scan: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """One more source beside landmarks X (J, 4) [t m, A dB] (now: the window's chi-square
        under them, :meth:`chi2`), init.min_separation_m from every live landmark position in
        live_m (K, 3) [m], over scan (:meth:`grid`'s grid, concentrations and box; see the
        module docstring): (x (4,), the inverse information (4, 4) of the window's readings
        and priors at x, the window's chi-square with it), or None when no source pays the
        penalty or the refined one leaves the box."""
        grid, lin, box = scan
        cost, x0 = self.best_addition(X, live_m, grid, lin)
        if now - cost < self.penalty():
            return None
        x, cost, P = self.refine(x0, X)
        if now - cost < self.penalty() or not inside(x, box):
            return None
        return x, P, cost


def inside(x: np.ndarray, box: np.ndarray) -> bool:
    """A refined source x (4,) left in the scanned box (2, 3) [m] (:meth:`SumWindow.grid`)."""
    return bool(np.all(np.isfinite(x)) and np.all((x[:3] >= box[0]) & (x[:3] <= box[1])))
