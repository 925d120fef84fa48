"""Reference EKF (the paper's estimator): one filter per landmark hypothesis.

State x = [world_t_source (3) [m], A [dB]], covariance P (4, 4). The fingertip pose is taken
from the step's forward kinematics (not estimated): the EKF is the landmark half of the
problem, as in the paper. Association, initialisation (multilateration + RSSI fit, with its
Fisher covariance as P0) and mirror pruning are the same LandmarkManager as the iSAM2
estimator's.

Non-detections (config.rssi.censor_db = c, a reading z <= c): the one-sided measurement
"predicted RSSI <= c". Where the filter predicts h(x) <= c it is explained: no update (counted
in n_censored_skipped, neither gated nor used); where h(x) > c it updates as a reading z = c
(residual h(x) - c, the factor graph's one-sided residual). Non-detections never enter the
initialisation pool, so the spawn's information matrix is that of detected readings only.

Correlated residuals (config.rssi.residual_model = "ar1"): the same AR(1) chains as the factor
graph (oio_slam.estimation.ar1), in measurement-differencing form. A detected reading z_n of
landmark j chained to its previous one z_m updates with the differenced measurement
z_n - c z_m = h_n(x) - c h_m(x) + w_n (c = phi^(n - m), Var w = sigma_db^2 (1 - c^2)),
whose noise is independent of every earlier update for a static source: the iSAM2 graph's
rssi_ar1_factor, linearised at the current x. The first reading of a chain updates with the
stationary sigma_db; non-detections keep the inflated one-sided update; a gated reading does
not advance its chain. The spawn's P0 is the inverse information of its readings chained the
same way (oio_slam.estimation.ar1.chained_jacobian).
A residual sigma that grows with distance (config.rssi.heteroscedastic): each update's R is
RssiModel.factor_sigma_at at the prior estimate (the distance from the sensor to the filter's
position, the trace of its 3x3 position covariance), as an EKF linearises there; the spawn's
P0 weighs its readings with the far sigma (there is no estimate before the fit: conservative).

Re-weighting (config.ekf.reweight_settled, off by default): a reading's R is fixed at arrival
from the filter's estimate of that moment, and a settled reading next to a landmark known to
10 cm takes the sigma of sqrt(d^2 + trace P) ~ 17 cm, about the far one. With the switch on,
each filter keeps the settled readings it took (still_s >= the model's settle_s; per-reading
updates only, not the AR(1) chain's); when its position or the root of its position variance
has moved by reweight_move_m since their sigmas were taken, each is weighed again at the
present estimate: where the new sigma s' is smaller than the one it carries s, the filter
takes the same reading again with R = 1 / (1 / s'^2 - 1 / s^2), linearised at the present x
(for a linear measurement, exactly the information of the reading at s' in place of s), and
the reading carries s' from then on. A sigma that grows is left as it is (an EKF cannot take
information back; counted in n_reweight_kept).
The two sensors' simultaneous pair (config.pair.mode = "pair", off by default): when an action
holds one detection of each paired sensor and both are associated with the same landmark
group, each live filter of the group takes them as one two-row update (the pair's mean and
difference, oio_slam.models.pair, R the rows' calibrated sigmas squared, the gate on the
innovation's Mahalanobis distance squared against the per-reading gate squared), iterated
(config.pair.iterations linearisations at most, Gauss-Newton on the update's cost with the
step halved where it does not lower it): the difference row is precise (sigma a dB or two
against the mean's 10-25 dB) and its Jacobian turns within centimetres of the source, so a
single linearisation at a prior a few centimetres off overshoots (100 filters with a 5 cm
prior, each taking 100 pairs drawn from the pair model 10-30 cm from the source: the mean
NEES of [source, A] was 107 with one linearisation, 6.1-7.0 with 3-10; the median 5.3 and
4.3-4.5; tests/estimation/test_ekf_pair.py draws the same). With a
difference offset (pair.noise.difference_offset_sigma_db > 0) every filter's state is
x = [source (3), A, B], B the difference's offset with that prior sigma (each filter holds its
own B: the trial's one offset, not shared between filters). An action with a non-detection of
a paired sensor, only one of the two readings, or the two associated with different groups
takes its readings one by one as before (counted in n_pair_unpaired). Association and
initialisation take single readings.
Textbook letters (x, P, F, Q, R, H, K, y, S) are used inside the filter only.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from oio_slam.estimation.ar1 import Ar1Chains, Ar1Link, ChainEnd, ReadingClock, chained_jacobian
from oio_slam.estimation.common import (
    InputCounters,
    check_step_time,
    paired_entries,
    paired_readings,
    reading_sigma_db,
    usable_observations,
)
from oio_slam.estimation.config import EstimatorConfig, PriorConfig
from oio_slam.estimation.landmarks import LandmarkManager, PoolEntry, Spawn, rank_landmarks
from oio_slam.estimation.proposal import proposal_state
from oio_slam.models.pair import PairModel
from oio_slam.models.rssi import RssiModel
from oio_slam.types import Landmark, LandmarkBank, LandmarkProposal, Step

logger = logging.getLogger(__name__)


@dataclass(slots=True)
class _SettledReading:
    """A settled reading a filter took: sensor position (3,) [m], rssi [dB], still time [s]
    and the sigma [dB] it carries now."""

    position_m: np.ndarray
    rssi: float
    still_s: float
    sigma_db: float


@dataclass(slots=True)
class _Reweighing:
    """A filter's settled readings and the estimate their sigmas were last taken at."""

    readings: list[_SettledReading]
    position_m: np.ndarray
    root_var_m: float


class _LandmarkEkf:
    """x (4,), P (4, 4); measurement z = model.predict(|p - l|, A) + v, v ~ N(0, R) (the RSSI
    model's d_eff: near field and clamp). With the pair's difference offset: x (5,), P (5, 5),
    x[4] = B (module docstring)."""

    def __init__(self, x: np.ndarray, P: np.ndarray) -> None:
        self.x = x.astype(np.float64)
        self.P = P.astype(np.float64)

    def predict(self, q_m2: float) -> None:
        # static source: F = I; Q on the position only
        Q = np.diag([q_m2, q_m2, q_m2] + [0.0] * (len(self.x) - 3))
        self.P = self.P + Q

    def h(self, p: np.ndarray, model: RssiModel) -> tuple[float, np.ndarray]:
        diff = self.x[:3] - p
        d = float(np.linalg.norm(diff))
        H = np.zeros((1, len(self.x)))
        H[0, :3] = model.gradient_at(diff, d)
        H[0, 3] = 1.0
        return model.predict(d, self.x[3]), H

    def update(
        self, z: float, p: np.ndarray, model: RssiModel, R: float, gate: float
    ) -> bool | None:
        """One scalar update; False (no update) when the innovation fails the gate.

        A non-detection (z <= model.censor_db): None (no update) when the prediction h(x) is
        at most the level, else the update of a reading at the level (one-sided residual)."""
        hx, H = self.h(p, model)
        r, dr = model.residual(hx, z)
        if dr == 0.0:
            return None
        y = -r
        S = float((H @ self.P @ H.T)[0, 0]) + R
        if y * y / S > gate * gate:
            return False
        self._correct(y, H, S, R)
        return True

    def update_chained(
        self, z: float, p: np.ndarray, link: Ar1Link, model: RssiModel, gate: float
    ) -> bool:
        """One detected reading z [dB] at sensor position p (3,) [m] under the AR(1) model:
        the differenced update r(z) - c r(z_prev) against 0, R = link.sigma_db^2 (link.prev
        None: a chain's first reading, plain update). False (no update) when gated."""
        hx, H = self.h(p, model)
        y = z - hx
        if link.prev is not None:
            hp, Hp = self.h(link.prev.position_m, model)
            y -= link.coefficient * (link.prev.rssi - hp)
            H = H - link.coefficient * Hp
        R = link.sigma_db**2
        S = float((H @ self.P @ H.T)[0, 0]) + R
        if y * y / S > gate * gate:
            return False
        self._correct(y, H, S, R)
        return True

    def update_pair(
        self,
        z0: float,
        z1: float,
        sensors_m: np.ndarray,
        pair: PairModel,
        gate: float,
        iterations: int = 1,
    ) -> bool:
        """One two-row update with the pair of detections z0, z1 [dB] at sensor positions
        sensors_m (2, 3) [m] (module docstring); False (no update) when gated (on the
        innovation at the prior). iterations > 1: the iterated EKF, Gauss-Newton on the
        update's cost (prior plus the two rows), relinearised at each iterate at most that
        many times, a step that does not lower the cost halved (up to 5 times) or the
        iteration stopped; P from the last linearisation."""
        n = len(self.x)
        x0 = self.x
        zr = pair.observe(z0, z1)
        r_var = pair.noise.row_sigmas_db**2
        R = np.diag(r_var)
        P_inv = np.linalg.inv(self.P) if iterations > 1 else None

        def linearise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            pp = pair.predict(x[:3], sensors_m, float(x[3]), float(x[4]) if n > 4 else 0.0)
            H = np.zeros((2, n))
            H[:, :3] = pp.d_source
            H[:, 3] = pp.d_a
            if n > 4:
                H[:, 4] = pp.d_b
            return zr - pp.pred_db, H

        def cost(x: np.ndarray, y: np.ndarray) -> float:
            assert P_inv is not None
            dx = x - x0
            return float(dx @ P_inv @ dx + y @ (y / r_var))

        xi = x0
        y, H = linearise(xi)
        S = H @ self.P @ H.T + R
        if float(y @ np.linalg.solve(S, y)) > gate * gate:
            return False
        for it in range(iterations):
            K = np.linalg.solve(S, H @ self.P).T  # P H^T S^-1 (S, P symmetric)
            x_next = x0 + K @ (y - H @ (x0 - xi))
            if it == iterations - 1:
                xi = x_next
                break
            c_old = cost(xi, y)
            for _ in range(5):
                y_next, H_next = linearise(x_next)
                if cost(x_next, y_next) < c_old:
                    break
                x_next = 0.5 * (xi + x_next)
            else:
                break  # no lower cost along the step: keep xi and its linearisation
            done = float(np.linalg.norm(x_next - xi)) < 1e-9
            xi, y, H = x_next, y_next, H_next
            S = H @ self.P @ H.T + R
            if done:
                K = np.linalg.solve(S, H @ self.P).T
                break
        self.x = xi
        I_KH = np.eye(n) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T
        return True

    def _correct(self, y: float, H: np.ndarray, S: float, R: float) -> None:
        self.x, self.P = joseph_correct(self.x, self.P, y, H, S, R)


def joseph_correct(
    x: np.ndarray, P: np.ndarray, y: float, H: np.ndarray, S: float, R: float
) -> tuple[np.ndarray, np.ndarray]:
    """One scalar EKF correction of state x (N,) with covariance P (N, N): innovation y,
    measurement Jacobian H (1, N), innovation variance S = H P H^T + R, noise variance R.
    Returns the new (x, P)."""
    K = P @ H.T / S
    x = x + (K * y).ravel()
    # Joseph form: P stays symmetric positive semi-definite under rounding and gating
    I_KH = np.eye(len(x)) - K @ H
    return x, I_KH @ P @ I_KH.T + R * (K @ K.T)


def independent_jacobian(model: RssiModel, position_m: np.ndarray, sensors_m: np.ndarray):
    """The whitened Jacobian (M, 4) of M independent readings at sensors_m (M, 3) [m] in
    [source position, A] at position_m (3,) [m]: one row per reading, in factor sigmas (the
    clamped d_eff, never zeroed)."""
    g = model.gradient(position_m - sensors_m, zero_clamped=False)
    return np.hstack([g, np.ones((len(sensors_m), 1))]) / model.factor_sigma_db


def pair_jacobian(
    pair: PairModel,
    position_m: np.ndarray,
    pairs: list,
    with_b: bool,
    rows: tuple[int, ...] = (0, 1),
) -> np.ndarray:
    """The whitened Jacobian (len(rows) P, 4 or 5) of P pairs (PoolEntry-like tuples in
    pair.sensors order) in [source position, A(, B)] at position_m (3,) [m]: the rows of
    :data:`oio_slam.models.pair.PAIR_ROWS` chosen (0: the mean, 1: the difference) over their
    sigmas."""
    sig = pair.noise.row_sigmas_db
    out = []
    for e0, e1 in pairs:
        pp = pair.predict(position_m, np.array([e0.position_m, e1.position_m]), 0.0)
        cols = [pp.d_source, pp.d_a[:, None]] + ([pp.d_b[:, None]] if with_b else [])
        out.append((np.hstack(cols) / sig[:, None])[list(rows)])
    return np.vstack(out) if out else np.zeros((0, 4 + int(with_b)))


def spawn_covariance(priors: PriorConfig, J: np.ndarray) -> np.ndarray:
    """P0 (4, 4) of a landmark started by a fit: the inverse of the information J^T J of its
    readings (J: the whitened Jacobian (M, 4)) plus the loose landmark and strength priors."""
    info = J.T @ J + np.diag(
        [1.0 / priors.landmark_sigma_m**2] * 3 + [1.0 / priors.strength_sigma_db**2]
    )
    P = np.linalg.inv(info)
    return 0.5 * (P + P.T)


def pair_spawn_covariance(priors: PriorConfig, J: np.ndarray, offset_sigma_db: float) -> np.ndarray:
    """P0 (5, 5) of :func:`spawn_covariance` with the pair's difference offset B: J (M, 5),
    B's prior of sigma offset_sigma_db [dB]."""
    info = J.T @ J + np.diag(
        [1.0 / priors.landmark_sigma_m**2] * 3
        + [1.0 / priors.strength_sigma_db**2, 1.0 / offset_sigma_db**2]
    )
    P = np.linalg.inv(info)
    return 0.5 * (P + P.T)


class EkfEstimator:
    """The reference EKF on the Estimator protocol."""

    name = "ekf"

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config if config is not None else EstimatorConfig()
        self.manager = LandmarkManager(self.config)
        self.counters = InputCounters()
        self.filters: dict[int, _LandmarkEkf] = {}
        # the AR(1) residual model's reading index and each filter's chain
        self.clock = ReadingClock()
        self.chains = Ar1Chains(self.config.rssi)
        self.n_gated = 0
        self.n_censored_skipped = 0  # non-detections the filter already explained (no update)
        # re-weighting (config.ekf.reweight_settled): each filter's settled readings
        self._settled: dict[int, _Reweighing] = {}
        self.n_reweighted = 0  # settled readings taken again at a smaller sigma
        self.n_reweight_kept = 0  # ... whose sigma would have grown (kept as it was)
        # the pair observation (config.pair): its model, and the actions it took as a pair,
        # the pair updates gated, and the actions taken one reading at a time instead
        self.pair = (
            PairModel(self.config.rssi, self.config.pair.noise)
            if self.config.pair.on and self.config.pair.noise is not None
            else None
        )
        self.n_pair_updates = 0
        self.n_pair_gated = 0
        self.n_pair_unpaired = 0
        self._last_k: int | None = None
        self._last_t: float | None = None
        self._bank: LandmarkBank | None = None

    def _new_filter(self, x: np.ndarray, P: np.ndarray) -> _LandmarkEkf:
        """A landmark filter of state x (4,), P (4, 4); with the pair's difference offset, B
        appended at 0 with its prior variance, independent of the rest."""
        noise = self.config.pair.noise
        if self.pair is None or noise is None or noise.difference_offset_sigma_db == 0.0:
            return _LandmarkEkf(x, P)
        P5 = np.zeros((5, 5))
        P5[:4, :4] = P
        P5[4, 4] = noise.difference_offset_sigma_db**2
        return _LandmarkEkf(np.concatenate([x, [0.0]]), P5)

    def _estimates(self) -> dict[int, tuple[np.ndarray, float]]:
        live = set(self.manager.live_landmarks())
        return {j: (f.x[:3].copy(), float(f.x[3])) for j, f in self.filters.items() if j in live}

    def add_step(self, step: Step) -> None:
        cfg = self.config
        check_step_time(step, self._last_k, self._last_t)
        model = cfg.rssi
        n = model.n
        for f in self.filters.values():
            f.predict(cfg.ekf.process_sigma_m**2)
        est = self._estimates()
        het = model.heteroscedastic
        # a heteroscedastic model: each filter's position variance after the prediction, the
        # prior each reading's R is taken at
        var = {j: float(np.trace(self.filters[j].P[:3, :3])) for j in est} if het else {}
        usable = usable_observations(step, len(cfg.mounts), self.counters)
        n0 = self.clock.n_readings  # reading index of usable[0]
        self.clock.add_step(step.k, tuple(obs.sensor_id for obs in usable))
        gate = 3.0 * cfg.robust.association_gate_sigma
        paired = None
        if self.pair is not None:
            paired, read = paired_readings(usable, cfg.pair.sensors, self.pair)
            self.n_pair_unpaired += int(paired is None and read)
        held: dict[int, tuple[int, np.ndarray, list[int], dict[int, float]]] = {}
        for q, obs in enumerate(usable):
            p = step.world_T_ee.compose(cfg.mounts[obs.sensor_id]).translation()
            g = self.manager.associate(p, obs.rssi, est, n, var)
            if g is None:
                if self.manager.is_censored(obs.rssi):  # a non-detection gives no sphere
                    self.counters.n_censored_unassociated += 1
                    continue
                self.manager.pool_add(
                    PoolEntry(
                        step.k, step.t_s, obs.sensor_id, p, obs.rssi, obs.range_m, obs.range_sigma_m
                    )
                )
                continue
            chained = model.ar1 and not model.is_censored(obs.rssi)
            sigmas: dict[int, float] = {}
            if het:  # R at each filter's prior estimate (position and its variance)
                for j in self.manager.live_in_group(g):
                    f = self.filters[j]
                    var_j = float(np.trace(f.P[:3, :3]))
                    sigmas[j] = reading_sigma_db(model, p, f.x[:3], var_j, obs.still_s)
            common = min(sigmas.values()) if sigmas else None
            js = self.manager.record(g, p, obs.rssi, common)
            if paired is not None and q in paired:  # the pair's update waits for both
                held[q] = (g, p, js, sigmas)
                continue
            for j in js:
                self._update_one(j, obs, p, n0 + q, step.k, sigmas, gate, chained)
        if held:
            assert paired is not None  # readings are held only of a pair
            self._update_held(usable, paired, held, n0, step.k, gate)
        if self._settled:
            self._reweigh(gate)
        spawn = self.manager.try_spawn(n)
        if spawn is not None:
            self._spawn(spawn)
        for j in self.manager.prune(self._estimates(), n):
            self.filters.pop(j, None)
            self.chains.forget(j)
            self._settled.pop(j, None)
        self._last_k, self._last_t = step.k, step.t_s
        self.counters.n_steps += 1
        self._bank = None

    def _update_one(
        self,
        j: int,
        obs,
        p: np.ndarray,
        r_n: int,
        k: int,
        sigmas: dict[int, float],
        gate: float,
        chained: bool,
    ) -> None:
        """Filter j takes one reading obs at sensor position p (3,) [m] (reading index r_n of
        step k; sigmas: each filter's R at arrival with a heteroscedastic model)."""
        cfg, model = self.config, self.config.rssi
        het = model.heteroscedastic
        ok: bool | None
        if chained:
            link = self.chains.link(j, r_n)
            ok = self.filters[j].update_chained(obs.rssi, p, link, model, gate)
            if ok:
                self.chains.advance(j, ChainEnd(r_n, k, obs.sensor_id, p, obs.rssi))
        else:
            R_j = sigmas[j] ** 2 if het else model.factor_sigma_db**2
            ok = self.filters[j].update(obs.rssi, p, model, R_j, gate)
            if ok and het and cfg.ekf.reweight_settled and obs.still_s >= model.settle_s:
                self._keep_settled(j, _SettledReading(p, obs.rssi, obs.still_s, sigmas[j]))
        if ok is None:
            self.n_censored_skipped += 1
        elif not ok:
            self.n_gated += 1

    def _update_held(
        self,
        usable: list,
        paired: tuple[int, int],
        held: dict[int, tuple[int, np.ndarray, list[int], dict[int, float]]],
        n0: int,
        k: int,
        gate: float,
    ) -> None:
        """The pair's associated detections held back in add_step (q -> group, sensor
        position, filters, sigmas): one pair update per live filter of their group, or,
        associated with different groups (or only one of them associated), each on its
        own."""
        assert self.pair is not None
        q0, q1 = paired
        if q0 in held and q1 in held and held[q0][0] == held[q1][0]:
            sensors = np.array([held[q0][1], held[q1][1]])
            for j in held[q1][2]:
                if self.filters[j].update_pair(
                    usable[q0].rssi,
                    usable[q1].rssi,
                    sensors,
                    self.pair,
                    gate,
                    self.config.pair.iterations,
                ):
                    self.n_pair_updates += 1
                else:
                    self.n_pair_gated += 1
            return
        self.n_pair_unpaired += 1
        for q, (_, p, js, sigmas) in held.items():
            for j in js:
                self._update_one(j, usable[q], p, n0 + q, k, sigmas, gate, False)

    def _keep_settled(self, j: int, reading: _SettledReading) -> None:
        """Remember a settled reading filter j took (for re-weighting)."""
        f = self.filters[j]
        if j not in self._settled:
            root = math.sqrt(max(float(np.trace(f.P[:3, :3])), 0.0))
            self._settled[j] = _Reweighing([], f.x[:3].copy(), root)
        self._settled[j].readings.append(reading)

    def _reweigh(self, gate: float) -> None:
        """Re-weighting (module docstring): the settled readings of every filter whose
        estimate or root position variance moved by reweight_move_m since they were last
        weighed, at its present estimate."""
        model, move = self.config.rssi, self.config.ekf.reweight_move_m
        for j, rw in self._settled.items():
            f = self.filters.get(j)
            if f is None:
                continue
            var = max(float(np.trace(f.P[:3, :3])), 0.0)
            root = math.sqrt(var)
            moved = float(np.linalg.norm(f.x[:3] - rw.position_m))
            if moved < move and abs(root - rw.root_var_m) < move:
                continue
            for r in rw.readings:
                s_new = reading_sigma_db(model, r.position_m, f.x[:3], var, r.still_s)
                w = 1.0 / (s_new * s_new) - 1.0 / (r.sigma_db * r.sigma_db)
                if w <= 0.0:
                    self.n_reweight_kept += int(s_new > r.sigma_db)
                    continue
                if f.update(r.rssi, r.position_m, model, 1.0 / w, gate):
                    r.sigma_db = s_new
                    self.n_reweighted += 1
            rw.position_m = f.x[:3].copy()
            rw.root_var_m = math.sqrt(max(float(np.trace(f.P[:3, :3])), 0.0))

    def _spawn(self, spawn: Spawn) -> None:
        """P0 = inverse Fisher information of the spawn's readings at the fit (the fit used
        them, so they are not replayed as updates). The pool holds detected readings only
        (non-detections are never pooled), so every row here is an exact reading. With the
        pair on, the readings' information as the pair takes them (:meth:`_spawn_pairs`)."""
        cfg, model = self.config, self.config.rssi
        entries = spawn.entries
        if model.ar1:  # chained in reading order, as the factor graph chains them
            entries = tuple(sorted(entries, key=lambda e: self.clock.n(e.k, e.i)))
        c = np.array([e.position_m for e in entries])
        if self.pair is not None:
            self._spawn_pairs(spawn)
            return
        for hyp in spawn.hypotheses:
            x = np.concatenate([hyp.position_m, [hyp.source_strength]])
            if model.ar1:
                links = []
                for e in entries:
                    r_n = self.clock.n(e.k, e.i)
                    links.append(self.chains.link(hyp.j, r_n))
                    self.chains.advance(hyp.j, ChainEnd(r_n, e.k, e.i, e.position_m, e.rssi))
                J = chained_jacobian(model, hyp.position_m, c, links)
            else:
                J = independent_jacobian(model, hyp.position_m, c)
            self.filters[hyp.j] = self._new_filter(x, spawn_covariance(cfg.priors, J))

    def _spawn_pairs(self, spawn: Spawn) -> None:
        """_spawn with the pair on: P0 = the inverse information of the spawn's readings with
        an action's two detections as one reading's worth, their mean row (the fit placed the
        landmark from the readings' levels, not from their differences: the difference rows'
        information is not claimed for its position), the other readings one by one, plus
        the priors."""
        cfg = self.config
        assert self.pair is not None and cfg.pair.noise is not None
        pairs, rest = paired_entries(spawn.entries, cfg.pair.sensors, self.pair)
        offset = cfg.pair.noise.difference_offset_sigma_db
        with_b = offset > 0.0
        for hyp in spawn.hypotheses:
            J1 = independent_jacobian(
                cfg.rssi, hyp.position_m, np.array([e.position_m for e in rest]).reshape(-1, 3)
            )
            if with_b:
                J1 = np.hstack([J1, np.zeros((len(J1), 1))])
            J = np.vstack([J1, pair_jacobian(self.pair, hyp.position_m, pairs, with_b, (0,))])
            x = np.concatenate([hyp.position_m, [hyp.source_strength]])
            if with_b:
                P0 = pair_spawn_covariance(cfg.priors, J, offset)
                self.filters[hyp.j] = _LandmarkEkf(np.concatenate([x, [0.0]]), P0)
            else:
                self.filters[hyp.j] = _LandmarkEkf(x, spawn_covariance(cfg.priors, J))

    def propose(self, proposal: LandmarkProposal) -> int | None:
        """Seed a landmark from a proposal (see LandmarkManager.propose): its j, or None."""
        h = self.manager.propose(proposal, self._estimates())
        if h is not None:
            self.filters[h.j] = self._new_filter(*proposal_state(h, proposal))
            self._bank = None
        return None if h is None else h.j

    def bank(self) -> LandmarkBank:
        if self._bank is None:
            live = set(self.manager.live_landmarks())
            lms = [
                Landmark(
                    j=j,
                    position_m=f.x[:3].copy(),
                    covariance_m2=f.P[:3, :3].copy(),
                    source_strength=float(f.x[3]),
                    n_observations=self.manager.n_observations(j),
                    strength_sigma_db=math.sqrt(max(float(f.P[3, 3]), 0.0)),
                )
                for j, f in self.filters.items()
                if j in live
            ]
            self._bank = rank_landmarks(self._last_t or 0.0, lms, self.manager.leaders())
        return self._bank
