"""Joint EKF under the summed measurement (EkfConfig.measurement = "sum").

A sensor reads the sum, in concentration, of every source around it
(:meth:`oio_slam.models.rssi.RssiModel.residual_sum`). This filter keeps one joint state over
the hypothesis each landmark group ranks first (its lowest chi-square; the set that
LandmarkManager.leaders() returns),

    x = [t_0 (3) [m], A_0 [dB], t_1, A_1, ...],   P (4J, 4J),

with the full covariance: a summed update couples every landmark it touches, so the
cross-covariances are real. The fingertip pose comes from the step's forward kinematics, as in
the per-landmark EKF (oio_slam.estimation.ekf), whose Joseph-form correction, spawn covariance
and proposal prior this filter reuses. The path-loss exponent is the model's (not estimated).

A reading z at sensor position p:

* **Prediction**: pred = 10 log10(sum_j 10^(p_j / 10)) over the joint landmarks; landmark j
  *contributes* when its share of the summed concentration is at least
  10^(-sum_contribute_db / 10) (its own prediction within sum_contribute_db of pred). The
  update's Jacobian H (1, 4J) keeps the exact derivatives of the contributing landmarks and
  zeros the others' (a landmark 20 dB below the sum moves the prediction by under 1 %); the
  others still move through their cross-covariances, as a joint filter should.
* **Censoring**, exactly as the per-landmark EKF: a non-detection the state predicts at or
  below the level is explained (no update, n_censored_skipped); one predicted above it
  updates as a reading at the level.
* **Unexplained**: a detection above pred by more than sum_unexplained_sigma per-reading
  sigmas (and above every mirror alternative's prediction, below) goes to the spawn pool of
  the LandmarkManager (n_unexplained), with its *excess*, the concentration the landmarks
  leave unexplained, 10 log10(10^(z / 10) - 10^(pred / 10)), as its rssi: a new source is
  fitted to what the known ones do not explain. With no landmark yet every detection goes to
  the pool as it is (as in the per-landmark EKF); non-detections never do.
* Otherwise the joint state updates (innovation gate 3 * robust.association_gate_sigma, as the
  per-landmark EKF's; n_gated), R = rssi.factor_sigma_db^2 (a heteroscedastic model: the
  smallest reading_sigma_db over the contributing landmarks, at their prior estimates).

Mirror hypotheses stay as today: a spawn's best hypothesis enters the joint state, a second
one (its mirror) is kept as its own 4x4 filter, updated by each reading under the sum of the
*other* groups' joint landmarks plus itself (the background held at its estimate). Readings
are recorded in the manager's groups as the per-landmark EKF records them, so mirror pruning
(LandmarkManager.prune) compares siblings on the same chi-square as today; when it makes a
sibling the group's first, the two swap places (the one leaving keeps its marginal block, the one
entering starts with zero cross-covariance).

How many sources, online, over a window of the last sum_window_readings usable readings
(detections and non-detections, with the factor sigma each was weighed with); chi-squares in
factor sigmas, one-sided for non-detections, at the present estimate; the penalty of one
source is sum_count_penalty * 4 ln(N_eff), N_eff = the window's readings /
rssi.correlation_readings (the BIC of 4 parameters):

* **Spawn** (the manager's, from the pool): with no landmark yet exactly the per-landmark
  EKF's first spawn. Beside landmarks already there, the pool saw only readings that exceed
  the prediction, so the spawned hypothesis is first refined by Gauss-Newton on the window's
  readings under the sum, the joint landmarks held; the group is retired unless the refined
  best one lowers the window's chi-square by the penalty (n_spawns_refused).
* **Scan**, every sum_scan_every steps (oio_slam.estimation.sum_window): a grid over the
  window's sensor positions (widened by SCAN_MARGIN_M, sum_scan_grid_m apart,
  init.min_separation_m from every live landmark) times SCAN_STRENGTHS_DB about the calibrated
  a_db: the source that, added to the sum, lowers the window's chi-square most, refined as a
  spawn; proposed to the manager
  (LandmarkManager.propose: sigma, separation and count checks) when it pays the penalty
  (n_scan_spawns). Else each joint landmark is replaced, in turn, by the best one source
  (relocate) or two (split, one penalty more) given the others, and the best move is taken
  when it lowers the chi-square by init.prune_delta_chi2 (n_relocated): a one-source fit of
  several sources stays at a far-and-strong compromise otherwise. A moved or scanned
  landmark starts with the inverse information of the window's readings (which the joint
  state has already taken for the others: an approximation) and no cross-covariance.
* **Prune**: each joint landmark that contributes to init.min_observations readings of the
  window is weighed by its removal's cost, the rise of the window's chi-square when it is
  left out of the sum; when the smallest cost is below the penalty that landmark's group is
  retired (n_count_pruned). A lone landmark is not weighed against none (its spawn passed the
  manager's gate): under a plume's inflated sigma no single landmark would pay.
* **Merge**: two joint landmarks within init.merge_distance_m become the stronger one, at
  their concentration-weighted mean position with their summed strength (n_merged).

Not combined with the AR(1) residual model or ekf.reweight_settled (ConfigError).
Textbook letters (x, P, H, R, S, K, y) inside the filter only.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from oio_slam.estimation.common import (
    InputCounters,
    check_step_time,
    reading_sigma_db,
    usable_observations,
)
from oio_slam.estimation.config import EstimatorConfig
from oio_slam.estimation.ekf import (
    _LandmarkEkf,
    independent_jacobian,
    joseph_correct,
    spawn_covariance,
)
from oio_slam.estimation.landmarks import LandmarkManager, PoolEntry, Spawn, rank_landmarks
from oio_slam.estimation.proposal import proposal_state
from oio_slam.estimation.sum_window import SumWindow, inside
from oio_slam.estimation.summed import (
    SummedReading,
    excess_entry,
    is_unexplained,
    summed_reading,
)
from oio_slam.types import Landmark, LandmarkBank, LandmarkProposal, Observation, Step

logger = logging.getLogger(__name__)


class JointEkf:
    """The stacked state x (4J,) and its joint covariance P (4J, 4J) of the landmarks in
    order (landmark j of order[i] holds x[4i : 4i + 4] = [t (3) [m], A [dB]])."""

    def __init__(self) -> None:
        self.x = np.zeros(0)
        self.P = np.zeros((0, 0))
        self.order: list[int] = []

    def __len__(self) -> int:
        return len(self.order)

    def __contains__(self, j: object) -> bool:
        return j in self.order

    def landmarks(self) -> np.ndarray:
        """(J, 4) [t (3) m, A dB], one row per landmark in order."""
        return self.x.reshape(-1, 4)

    def block(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Landmark j's state (4,) and marginal covariance (4, 4) (copies)."""
        i = 4 * self.order.index(j)
        return self.x[i : i + 4].copy(), self.P[i : i + 4, i : i + 4].copy()

    def add(self, j: int, x: np.ndarray, P: np.ndarray) -> None:
        """Append landmark j with state x (4,) and covariance P (4, 4), uncorrelated with the
        rest."""
        n = len(self.x)
        Pn = np.zeros((n + 4, n + 4))
        Pn[:n, :n] = self.P
        Pn[n:, n:] = P
        self.x = np.concatenate([self.x, np.asarray(x, dtype=np.float64)])
        self.P = Pn
        self.order.append(j)

    def remove(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Take landmark j out (marginalise it); returns its state and marginal block."""
        out = self.block(j)
        i = self.order.index(j)
        keep = np.ones(len(self.x), bool)
        keep[4 * i : 4 * i + 4] = False
        self.x = self.x[keep]
        self.P = self.P[np.ix_(keep, keep)]
        del self.order[i]
        return out

    def predict(self, q_m2: float) -> None:
        """Static sources: F = I, Q = q_m2 on every position coordinate."""
        d = np.arange(len(self.x))
        pos = d[d % 4 != 3]
        self.P[pos, pos] += q_m2

    def correct(self, reading: SummedReading, R: float, gate: float) -> bool:
        """The update by one informative reading with noise variance R [dB^2]; False (no
        update) when the innovation fails the gate [innovation sigmas]."""
        y = -reading.r
        H = reading.H
        S = float((H @ self.P @ H.T)[0, 0]) + R
        if y * y / S > gate * gate:
            return False
        self.x, self.P = joseph_correct(self.x, self.P, y, H, S, R)
        return True


class SumEkfEstimator:
    """The joint EKF under the summed measurement, on the Estimator protocol (see the module
    docstring)."""

    name = "ekf"

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config if config is not None else EstimatorConfig()
        self.manager = LandmarkManager(self.config)
        self.counters = InputCounters()
        self.joint = JointEkf()
        self.siblings: dict[int, _LandmarkEkf] = {}  # mirror hypotheses outside the joint state
        self.n_gated = 0
        self.n_censored_skipped = 0  # non-detections the state already explained (no update)
        self.n_unexplained = 0  # detections the landmarks left unexplained (pooled)
        self.n_count_pruned = 0  # groups retired by the count test
        self.n_merged = 0
        self.n_spawns_refused = 0  # spawns whose refined landmark did not pay
        self.n_scan_spawns = 0  # landmarks the scan started
        self.n_relocated = 0  # joint landmarks the scan moved
        # the count test's window: (sensor position (3,) [m], rssi [dB], factor sigma [dB])
        self._window = SumWindow(self.config)
        self._last_k: int | None = None
        self._last_t: float | None = None
        self._bank: LandmarkBank | None = None

    # -- the state ---------------------------------------------------------------------------
    def estimates(self) -> dict[int, tuple[np.ndarray, float]]:
        """Every live hypothesis (joint and mirror): j -> (position (3,) [m], A [dB])."""
        out = {
            j: (row[:3].copy(), float(row[3]))
            for j, row in zip(self.joint.order, self.joint.landmarks(), strict=True)
        }
        out.update({j: (f.x[:3].copy(), float(f.x[3])) for j, f in self.siblings.items()})
        return out

    def _drop(self, j: int) -> None:
        if j in self.joint:
            self.joint.remove(j)
        else:
            self.siblings.pop(j, None)

    # -- one step ----------------------------------------------------------------------------
    def add_step(self, step: Step) -> None:
        cfg = self.config
        check_step_time(step, self._last_k, self._last_t)
        q = cfg.ekf.process_sigma_m**2
        self.joint.predict(q)
        for f in self.siblings.values():
            f.predict(q)
        for obs in usable_observations(step, len(cfg.mounts), self.counters):
            p = step.world_T_ee.compose(cfg.mounts[obs.sensor_id]).translation()
            self._take(step, obs, p)
        n = cfg.rssi.n
        self.manager.note_estimates(self.estimates())
        spawn = self.manager.try_spawn(n)
        if spawn is not None:
            self._spawn(spawn)
        for j in self.manager.prune(self.estimates(), n):
            self._drop(j)
        self._sync_leaders()
        every = cfg.ekf.sum_scan_every
        if every > 0 and spawn is None and (step.k + 1) % every == 0:
            self._scan()
        self._count_test()
        self._merge()
        self._sync_leaders()
        self._last_k, self._last_t = step.k, step.t_s
        self.counters.n_steps += 1
        self._bank = None

    def _sigma(self, p: np.ndarray, js: list[int], still_s: float) -> float:
        """The reading's factor sigma [dB]: the smallest over landmarks js at their prior
        estimates (a heteroscedastic model; none: the far sigma)."""
        model = self.config.rssi
        if not model.heteroscedastic:
            return model.factor_sigma_db
        if not js:
            return reading_sigma_db(model, p, None, 0.0)
        out = math.inf
        for j in js:
            x, P = (
                self.joint.block(j) if j in self.joint else (self.siblings[j].x, self.siblings[j].P)
            )
            out = min(out, reading_sigma_db(model, p, x[:3], float(np.trace(P[:3, :3])), still_s))
        return out

    def _take(self, step: Step, obs: Observation, p: np.ndarray) -> None:
        """One usable observation at sensor position p (3,) [m]."""
        cfg, model = self.config, self.config.rssi
        ekf = cfg.ekf
        z = obs.rssi
        if not self.joint.order:
            self._window.append((p, z, self._sigma(p, [], obs.still_s)))
            if model.is_censored(z):  # a non-detection gives no sphere
                self.counters.n_censored_unassociated += 1
                return
            self.manager.pool_add(
                PoolEntry(step.k, step.t_s, obs.sensor_id, p, z, obs.range_m, obs.range_sigma_m)
            )
            return
        X = self.joint.landmarks()
        rd = summed_reading(model, p, X, z, ekf.sum_contribute_db)
        touched = [j for j, c in zip(self.joint.order, rd.contributes, strict=True) if c]
        # each mirror sibling: the sum of the other groups' joint landmarks and itself
        alts: list[tuple[int, SummedReading]] = []
        for s, f in self.siblings.items():
            g = self.manager.group_of(s)
            rows = [i for i, j in enumerate(self.joint.order) if self.manager.group_of(j) != g]
            Xs = np.vstack([X[rows], f.x[None, :]])
            alts.append((s, summed_reading(model, p, Xs, z, ekf.sum_contribute_db)))
        sigma = self._sigma(p, touched + [s for s, a in alts if a.contributes[-1]], obs.still_s)
        self._window.append((p, z, sigma))
        n_sig = ekf.sum_unexplained_sigma
        if is_unexplained(model, z, rd.r, sigma, n_sig) and all(
            is_unexplained(model, z, a.r, sigma, n_sig) for _, a in alts
        ):
            self._pool(step, obs, p, z + rd.r)
            return
        groups = {self.manager.group_of(j) for j in touched}
        groups |= {self.manager.group_of(s) for s, a in alts if a.contributes[-1]}
        for g in sorted(groups):
            self.manager.record(g, p, z, sigma)
        gate = 3.0 * cfg.robust.association_gate_sigma
        R = sigma * sigma
        if not rd.informative:
            self.n_censored_skipped += 1
        elif not self.joint.correct(rd, R, gate):
            self.n_gated += 1
        for s, a in alts:
            if not (a.informative and a.contributes[-1]):
                continue
            f = self.siblings[s]
            H = a.H[:, -4:]
            y = -a.r
            S = float((H @ f.P @ H.T)[0, 0]) + R
            if y * y / S > gate * gate:
                self.n_gated += 1
                continue
            f.x, f.P = joseph_correct(f.x, f.P, y, H, S, R)

    def _pool(self, step: Step, obs: Observation, p: np.ndarray, pred_db: float) -> None:
        """Pool an unexplained detection with its excess over the prediction pred_db [dB]."""
        entry = excess_entry(self.config.rssi, step.k, step.t_s, obs, p, pred_db)
        self.manager.pool_add(entry)
        self.n_unexplained += 1

    # -- how many sources ------------------------------------------------------------------
    def _spawn(self, spawn: Spawn) -> None:
        """The group's best hypothesis joins the joint state, a mirror stays its own filter;
        P0 as the per-landmark EKF's (inverse Fisher information of the pool's readings).
        Beside landmarks already there, each hypothesis is first refined on the window's
        readings under the sum, the others held (the pool saw only the readings that exceed
        the prediction), and the group is retired unless the refined best one pays: adding
        it lowers the window's chi-square by init.prune_delta_chi2 or more."""
        cfg = self.config
        c = np.array([e.position_m for e in spawn.entries])
        for q, hyp in enumerate(spawn.hypotheses):
            x = np.concatenate([hyp.position_m, [hyp.source_strength]])
            P = spawn_covariance(cfg.priors, independent_jacobian(cfg.rssi, hyp.position_m, c))
            if len(self.joint) > 0:
                X = self.joint.landmarks()
                x, cost, _ = self._window.refine(x, X)
                gain = self._window.chi2(X) - cost
                if q == 0 and gain < self._window.penalty():
                    logger.info(
                        "landmark group %d: its refined spawn gains chi2 %.2f; retired",
                        spawn.g,
                        gain,
                    )
                    self.manager.retire([h.j for h in spawn.hypotheses])
                    self.n_spawns_refused += 1
                    return
            if q == 0:
                self.joint.add(hyp.j, x, P)
            else:
                self.siblings[hyp.j] = _LandmarkEkf(x, P)

    def _scan(self) -> None:
        """The scan (module docstring): one more source, refined and proposed to the manager
        (LandmarkManager.propose: its sigma, separation and count checks) when it pays the
        penalty; else the relocation of the joint landmark that gains most, if it gains
        init.prune_delta_chi2."""
        cfg = self.config
        if len(self.joint) == 0 or len(self._window) < cfg.init.min_observations:
            return
        X = self.joint.landmarks().copy()
        now = self._window.chi2(X)
        live = np.array([v[0] for v in self.estimates().values()]).reshape(-1, 3)
        grid, lin, box = scan = self._window.grid()
        if len(self.manager.live_landmarks()) < cfg.init.max_landmarks:
            add = self._window.addition(X, live, now, scan)
            if add is not None:
                x, P, cost = add
                prop = LandmarkProposal(x[:3].copy(), P[:3, :3].copy(), float(x[3]), 1.0)
                h = self.manager.propose(prop, self.estimates())
                if h is not None:
                    logger.info(
                        "landmark %d spawned by scan at %s (chi2 %.1f -> %.1f)",
                        h.j,
                        np.round(x[:3], 3).tolist(),
                        now,
                        cost,
                    )
                    self.joint.add(h.j, x, P)
                    self.n_scan_spawns += 1
                    return
        # relocate or split: each joint landmark replaced by the best one or two sources given
        # the others (a one-source fit of several sources stays at its compromise otherwise)
        margin, penalty = cfg.init.prune_delta_chi2, self._window.penalty()
        best: tuple[float, int, list[tuple[np.ndarray, np.ndarray]]] | None = None
        for i, j in enumerate(self.joint.order):
            held = X[np.arange(len(X)) != i]
            away = np.array([v[0] for k, v in self.estimates().items() if k != j])
            cost, x0 = self._window.best_addition(held, away.reshape(-1, 3), grid, lin)
            if not math.isfinite(cost):
                continue
            x1, c1, P1 = self._window.refine(x0, held)
            if not inside(x1, box):
                continue
            moves = [(c1, [(x1, P1)])]
            if len(self.manager.live_landmarks()) < cfg.init.max_landmarks:
                both = np.vstack([held, x1[None, :]])
                away2 = np.vstack([away.reshape(-1, 3), x1[:3]])
                cost, x0 = self._window.best_addition(both, away2, grid, lin)
                if math.isfinite(cost):  # the two refined together: x1 may leave its compromise
                    pair, c2, P2 = self._window.refine(np.vstack([x1, x0]), held)
                    if inside(pair[0], box) and inside(pair[1], box):
                        blocks = [
                            (pair[q], P2[4 * q : 4 * q + 4, 4 * q : 4 * q + 4]) for q in (0, 1)
                        ]
                        moves.append((c2 + penalty, blocks))
            score, new = min(moves, key=lambda m: m[0])
            if score < now - margin and (best is None or score < best[0]):
                best = (score, j, new)
        if best is None:
            return
        score, j, new = best
        logger.info(
            "landmark %d %s %s (chi2 %.1f -> %.1f with the penalty)",
            j,
            "relocated to" if len(new) == 1 else "split into",
            [np.round(x[:3], 3).tolist() for x, _ in new],
            now,
            score,
        )
        self.joint.remove(j)
        self.joint.add(j, *new[0])
        self.n_relocated += 1
        if len(new) == 2:
            x, P = new[1]
            prop = LandmarkProposal(x[:3].copy(), P[:3, :3].copy(), float(x[3]), 1.0)
            h = self.manager.propose(prop, self.estimates())
            if h is not None:
                self.joint.add(h.j, x, P)
                self.n_scan_spawns += 1

    def _sync_leaders(self) -> None:
        """The joint state holds each group's first-ranked hypothesis: swap a sibling the
        mirror pruning ranked first with the group's joint landmark, and promote a first-ranked
        hypothesis whose group has none in the joint state."""
        mgr = self.manager
        leaders = mgr.leaders()
        in_joint = {mgr.group_of(j): j for j in self.joint.order}
        for s in [s for s in self.siblings if s in leaders]:
            g = mgr.group_of(s)
            f = self.siblings.pop(s)
            old = in_joint.get(g)
            if old is not None:
                self.siblings[old] = _LandmarkEkf(*self.joint.remove(old))
            self.joint.add(s, f.x, f.P)

    def _retire_group(self, j: int) -> None:
        mgr = self.manager
        for k in mgr.retire(mgr.live_in_group(mgr.group_of(j))):
            self._drop(k)

    def _count_test(self) -> None:
        """Retire the joint landmark whose removal costs least, if below the penalty over the
        window's readings (see the module docstring); a lone landmark is not weighed against
        none (a spawn passed the manager's gate)."""
        cfg, model = self.config, self.config.rssi
        J = len(self.joint)
        if J < 2 or not self._window:
            return
        pos, z, sig = self._window.arrays()
        X = self.joint.landmarks()
        r_all, _, d_a, _ = model.residual_sum(pos, X[:, :3], X[:, 3], z)
        chi_all = float(np.sum((r_all / sig) ** 2))
        thr = 10.0 ** (-cfg.ekf.sum_contribute_db / 10.0)
        penalty = self._window.penalty()
        worst: tuple[int, float] | None = None
        for i, j in enumerate(self.joint.order):
            if int(np.sum(d_a[:, i] >= thr)) < cfg.init.min_observations:
                continue  # not seen enough in the window: no verdict
            cost = self._window.chi2(X[np.arange(J) != i]) - chi_all
            if cost < penalty and (worst is None or cost < worst[1]):
                worst = (j, cost)
        if worst is not None:
            logger.info("landmark %d: removal costs chi2 %.2f; retired", worst[0], worst[1])
            self._retire_group(worst[0])
            self.n_count_pruned += 1

    def _merge(self) -> None:
        """Merge the first two joint landmarks within init.merge_distance_m (see the module
        docstring)."""
        X = self.joint.landmarks()
        order = self.joint.order
        for a in range(len(order)):
            for b in range(a + 1, len(order)):
                if np.linalg.norm(X[a, :3] - X[b, :3]) >= self.config.init.merge_distance_m:
                    continue
                keep, drop = (a, b) if X[a, 3] >= X[b, 3] else (b, a)
                w = 10.0 ** ((X[[keep, drop], 3] - X[keep, 3]) / 10.0)
                i = 4 * keep
                self.joint.x[i : i + 3] = (w[0] * X[keep, :3] + w[1] * X[drop, :3]) / w.sum()
                self.joint.x[i + 3] = X[keep, 3] + 10.0 * math.log10(float(w.sum()))
                j_keep, j_drop = order[keep], order[drop]
                logger.info("landmark %d merged into landmark %d", j_drop, j_keep)
                self._retire_group(j_drop)
                self.n_merged += 1
                return

    # -- outside hypotheses and the bank ---------------------------------------------------
    def propose(self, proposal: LandmarkProposal) -> int | None:
        """Seed a landmark from a proposal (see LandmarkManager.propose): its j, or None. It
        is the only hypothesis of its group, so it joins the joint state."""
        h = self.manager.propose(proposal, self.estimates())
        if h is not None:
            self.joint.add(h.j, *proposal_state(h, proposal))
            self._bank = None
        return None if h is None else h.j

    def bank(self) -> LandmarkBank:
        if self._bank is None:
            lms = []
            for j in self.manager.live_landmarks():
                if j in self.joint:
                    x, P = self.joint.block(j)
                elif j in self.siblings:
                    x, P = self.siblings[j].x, self.siblings[j].P
                else:
                    continue
                lms.append(
                    Landmark(
                        j=j,
                        position_m=x[:3].copy(),
                        covariance_m2=P[:3, :3].copy(),
                        source_strength=float(x[3]),
                        n_observations=self.manager.n_observations(j),
                        strength_sigma_db=math.sqrt(max(float(P[3, 3]), 0.0)),
                    )
                )
            self._bank = rank_landmarks(self._last_t or 0.0, lms, self.manager.leaders())
        return self._bank
