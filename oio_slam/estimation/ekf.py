"""Reference EKF (the paper's estimator): one filter per landmark hypothesis.

State x = [world_t_source (3) [m], A [dB]], covariance P (4, 4). The fingertip pose is taken
from the step's forward kinematics (not estimated): the EKF is the landmark half of the
problem, as in the paper. Association, initialisation (multilateration + RSSI fit, with its
Fisher covariance as P0) and mirror pruning are the same LandmarkManager as the iSAM2
estimator's.

Non-detections (config.rssi_censor_db = c, a reading z <= c): the one-sided measurement
"predicted RSSI <= c". Where the filter predicts h(x) <= c it is explained: no update (counted
in n_censored_skipped, neither gated nor used); where h(x) > c it updates as a reading z = c
(residual h(x) - c, the factor graph's one-sided residual). Non-detections never enter the
initialisation pool, so the spawn's information matrix is that of detected readings only.
Textbook letters (x, P, F, Q, R, H, K, y, S) are used inside the filter only.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from oio_slam.estimation.common import InputCounters, check_step_time, usable_observations
from oio_slam.estimation.config import EstimatorConfig
from oio_slam.estimation.landmarks import LandmarkManager, PoolEntry, Spawn, rank_landmarks
from oio_slam.types import Landmark, LandmarkBank, Step

logger = logging.getLogger(__name__)

_K_LOG = 10.0 / math.log(10.0)


class _LandmarkEkf:
    """x (4,), P (4, 4); measurement z = A - 10 n log10 d_eff + v, v ~ N(0, R), with
    d_eff = sqrt(|p - l|^2 + d0^2) (d0 = near_field_m, 0 = plain model)."""

    def __init__(self, x: np.ndarray, P: np.ndarray) -> None:
        self.x = x.astype(np.float64)
        self.P = P.astype(np.float64)

    def predict(self, q_m2: float) -> None:
        # static source: F = I; Q on the position only
        Q = np.diag([q_m2, q_m2, q_m2, 0.0])
        self.P = self.P + Q

    def h(self, p: np.ndarray, n: float, min_range_m: float, near_field_m: float = 0.0) -> tuple[float, np.ndarray]:
        diff = self.x[:3] - p
        d = max(math.hypot(float(np.linalg.norm(diff)), near_field_m), min_range_m)  # d_eff
        H = np.zeros((1, 4))
        H[0, :3] = -n * _K_LOG * diff / (d * d)
        H[0, 3] = 1.0
        return self.x[3] - 10.0 * n * math.log10(d), H

    def update(
        self, z: float, p: np.ndarray, n: float, R: float, min_range_m: float, gate: float,
        near_field_m: float = 0.0, censor_db: float | None = None,
    ) -> bool | None:
        """One scalar update; False (no update) when the innovation fails the gate.

        censor_db: detection level c; z <= c is a non-detection: None (no update) when the
        prediction h(x) <= c, else the update of a reading z = c (one-sided residual)."""
        hx, H = self.h(p, n, min_range_m, near_field_m)
        if censor_db is not None and z <= censor_db:
            if hx <= censor_db:
                return None
            z = censor_db
        y = z - hx
        S = float((H @ self.P @ H.T)[0, 0]) + R
        if y * y / S > gate * gate:
            return False
        K = self.P @ H.T / S
        self.x = self.x + (K * y).ravel()
        # Joseph form: P stays symmetric positive semi-definite under rounding and gating
        I_KH = np.eye(4) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + R * (K @ K.T)
        return True


class EkfEstimator:
    """The reference EKF on the Estimator protocol."""

    name = "ekf"

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config if config is not None else EstimatorConfig()
        self.manager = LandmarkManager(self.config)
        self.counters = InputCounters()
        self.filters: dict[int, _LandmarkEkf] = {}
        self.n_gated = 0
        self.n_censored_skipped = 0  # non-detections the filter already explained (no update)
        self._last_k: int | None = None
        self._last_t: float | None = None
        self._bank: LandmarkBank | None = None

    def _estimates(self) -> dict[int, tuple[np.ndarray, float]]:
        live = set(self.manager.live_landmarks())
        return {j: (f.x[:3].copy(), float(f.x[3])) for j, f in self.filters.items() if j in live}

    def add_step(self, step: Step) -> None:
        cfg = self.config
        check_step_time(step, self._last_k, self._last_t)
        n = cfg.path_loss_n
        R = cfg.rssi_factor_sigma_db**2
        for f in self.filters.values():
            f.predict(cfg.ekf_process_sigma_m**2)
        est = self._estimates()
        for obs in usable_observations(step, len(cfg.ee_T_sensor), self.counters):
            p = step.world_T_ee.compose(cfg.ee_T_sensor[obs.sensor_id]).translation()
            g = self.manager.associate(p, obs.rssi, est, n)
            if g is None:
                if self.manager.is_censored(obs.rssi):  # a non-detection gives no sphere
                    self.counters.n_censored_unassociated += 1
                    continue
                self.manager.pool_add(PoolEntry(step.k, step.t_s, obs.sensor_id, p, obs.rssi, obs.range_m, obs.range_sigma_m))
                continue
            for j in self.manager.record(g, p, obs.rssi):
                ok = self.filters[j].update(
                    obs.rssi, p, n, R, cfg.min_range_m, 3.0 * cfg.association_gate_sigma, cfg.near_field_m,
                    cfg.rssi_censor_db,
                )
                if ok is None:
                    self.n_censored_skipped += 1
                elif not ok:
                    self.n_gated += 1
        spawn = self.manager.try_spawn(n)
        if spawn is not None:
            self._spawn(spawn, n)
        for j in self.manager.prune(self._estimates(), n):
            self.filters.pop(j, None)
        self._last_k, self._last_t = step.k, step.t_s
        self.counters.n_steps += 1
        self._bank = None

    def _spawn(self, spawn: Spawn, n: float) -> None:
        """P0 = inverse Fisher information of the spawn's readings at the fit (the fit used
        them, so they are not replayed as updates). The pool holds detected readings only
        (non-detections are never pooled), so every row here is an exact reading."""
        cfg = self.config
        c = np.array([e.position_m for e in spawn.entries])
        for hyp in spawn.hypotheses:
            x = np.concatenate([hyp.position_m, [hyp.source_strength]])
            diff = hyp.position_m - c
            d2 = np.maximum(np.sum(diff**2, axis=1) + cfg.near_field_m**2, cfg.min_range_m**2)  # d_eff^2
            J = np.hstack([-n * _K_LOG * diff / d2[:, None], np.ones((len(c), 1))]) / cfg.rssi_factor_sigma_db
            info = J.T @ J + np.diag([1.0 / cfg.landmark_prior_sigma_m**2] * 3 + [1.0 / cfg.strength_prior_sigma_db**2])
            P = np.linalg.inv(info)
            self.filters[hyp.j] = _LandmarkEkf(x, 0.5 * (P + P.T))

    def bank(self) -> LandmarkBank:
        if self._bank is None:
            live = set(self.manager.live_landmarks())
            lms = [
                Landmark(
                    j=j, position_m=f.x[:3].copy(), covariance_m2=f.P[:3, :3].copy(),
                    source_strength=float(f.x[3]), n_observations=self.manager.n_observations(j),
                )
                for j, f in self.filters.items() if j in live
            ]
            self._bank = rank_landmarks(self._last_t or 0.0, lms, self.manager.leaders())
        return self._bank
