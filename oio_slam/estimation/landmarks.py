"""Landmark bookkeeping shared by every estimator: association, initialisation, pruning, ranking.

Data association (the stated rule): an observation joins the landmark group whose live
hypotheses predict its RSSI best (smallest |rssi - rssi_hat| over hypotheses), if that residual
is within robust.association_gate_sigma * rssi.sigma_db; otherwise it goes to the initialisation
pool. The pool keeps the last init.pool_size unexplained observations; once it holds
init.min_observations spanning init.min_baseline_m, its spheres (radius = Observation.range_m,
the range at the calibrated source strength) are intersected (two mirror points when the sensor
positions are coplanar). From those points and six more on the mean-range shell around the
sensors, the RSSI model is fitted with A profiled out (so a wrong calibration only scales the
spheres), then again from the mirror images of the best fit (reflection across the sensors'
plane, inversion in their sphere: mirror_points, the other local optima of range-ratio
sensing). If the best fit's RMS residual is below init.gate_sigma sigmas a new
group starts with it, plus the next distinct local optimum (typically the mirror) when its
chi-square is within init.prune_delta_chi2 of the best: up to two hypotheses. Each hypothesis
is its own landmark j with its own source strength A(j); every observation of the group is
added to each live hypothesis.

Non-detections (rssi.censor_db set, rssi <= it) carry the one-sided residual
max(0, rssi_hat - censor) in association and pruning: one where the landmark predicts no
detection is explained exactly and joins its group (it then adds its one-sided factor). They
give no sphere, so the estimators never put them in the initialisation pool (is_censored).

Pruning: a hypothesis dies once its RSSI chi-square over the group's observations exceeds the
best sibling's by init.prune_delta_chi2, or within init.merge_distance_m of a better one.
Every prediction and residual is the configured RssiModel's (EstimatorConfig.rssi).

Proposals (:meth:`LandmarkManager.propose`): a landmark hypothesis from outside the pool (the
seeker's grid belief, whose posterior already holds every reading so far, non-detections
included, which the pool cannot use) starts a group of one at the proposed prior. It is
accepted when its sigma is at most init.max_sigma_m, a live hypothesis is free and no live
landmark lies within init.min_separation_m (else None). The pool is emptied: its readings are
part of the proposer's evidence, so they are not added again (no double counting).

A residual sigma that grows with distance (rssi.heteroscedastic, RssiModel.sigma_at): the
association gate takes each residual in the reading's own sigma on that landmark (at its
estimate and position variance when the reading arrives); the readings that start a group
(the pool's fit and the group's chi-square) are weighed with the far sigma (sigma_db), as there
is no estimate to weigh them at yet (conservative); later readings enter the chi-square with
the sigma they were given on arrival, one per reading for every sibling.

Ranking: by Landmark.sigma_m (sqrt of the largest eigenvalue of the 3x3 marginal position
covariance), smallest first; ties go to the landmark with more observations. Unresolved mirror
siblings (not the lowest-chi-square hypothesis of their group) rank after every group leader:
a tight but less likely mirror must not drive the arm.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from oio_slam.estimation.config import EstimatorConfig
from oio_slam.estimation.multilateration import (
    RssiFit,
    fit_rssi_source,
    mirror_points,
    multilaterate,
)
from oio_slam.models.rssi import RssiModel
from oio_slam.types import Landmark, LandmarkBank, LandmarkProposal

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class PoolEntry:
    """An unexplained observation: step k, time [s], sensor i, sensor position (3,) [m]."""

    k: int
    t_s: float
    i: int
    position_m: np.ndarray
    rssi: float
    range_m: float
    range_sigma_m: float


@dataclass(frozen=True, slots=True)
class Hypothesis:
    """A new landmark j of group g with its initial position (3,) [m] and strength [dB]."""

    j: int
    g: int
    position_m: np.ndarray
    source_strength: float


@dataclass(frozen=True, slots=True)
class Spawn:
    """A new group: its hypotheses and the pool entries that started it."""

    g: int
    hypotheses: tuple[Hypothesis, ...]
    entries: tuple[PoolEntry, ...]


@dataclass(slots=True)
class _Group:
    """A landmark group: its live hypotheses and every reading it was given (sensor position
    [m], RSSI, factor sigma [dB]), kept in arrays that grow by doubling, so that pruning reads
    them as they are instead of building them again from lists at every step."""

    g: int
    live: list[int]
    n: int = 0
    _p: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    _z: np.ndarray = field(default_factory=lambda: np.empty(0))
    _s: np.ndarray = field(default_factory=lambda: np.empty(0))

    def add(self, position_m: np.ndarray, rssi: float, sigma_db: float) -> None:
        if self.n == len(self._z):
            cap = max(16, 2 * self.n)
            self._p = np.concatenate([self._p, np.empty((cap - self.n, 3))])
            self._z = np.concatenate([self._z, np.empty(cap - self.n)])
            self._s = np.concatenate([self._s, np.empty(cap - self.n)])
        self._p[self.n] = position_m
        self._z[self.n] = rssi
        self._s[self.n] = sigma_db
        self.n += 1

    def readings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (n, 3) [m], RSSI (n,), factor sigmas (n,) [dB]: views, not copies."""
        return self._p[: self.n], self._z[: self.n], self._s[: self.n]


Estimates = Mapping[int, tuple[np.ndarray, float]]  # j -> (position (3,) [m], A [dB])
Variances = Mapping[int, float]  # j -> trace of its 3x3 position covariance [m^2]


class LandmarkManager:
    """Association, initialisation and pruning; no GTSAM, no I/O."""

    def __init__(self, config: EstimatorConfig) -> None:
        self._cfg = config
        self._model = config.rssi
        self._pool: deque[PoolEntry] = deque(maxlen=config.init.pool_size)
        self._groups: dict[int, _Group] = {}
        self._group_of: dict[int, int] = {}
        self._n_obs: dict[int, int] = {}
        self._next_j = 0
        self.n_pruned = 0
        self._last_positions: dict[int, np.ndarray] | None = None
        self._leader: dict[int, int] = {}
        self._pool_new = 0  # entries since the last initialisation attempt
        # new pool entries an attempt waits for: 1 (an attempt per new sphere, none without one)
        self._retry_after = 1

    # -- queries ---------------------------------------------------------------------------
    def live_landmarks(self) -> list[int]:
        return [j for grp in self._groups.values() for j in grp.live]

    def live_in_group(self, g: int) -> list[int]:
        return list(self._groups[g].live)

    def group_of(self, j: int) -> int:
        return self._group_of[j]

    def n_observations(self, j: int) -> int:
        return self._n_obs.get(j, 0)

    def leaders(self) -> set[int]:
        """The lowest-chi-square live hypothesis of every group."""
        out = set()
        for grp in self._groups.values():
            if not grp.live:
                continue
            j = self._leader.get(grp.g)
            out.add(j if j in grp.live else grp.live[0])
        return out

    # -- association -----------------------------------------------------------------------
    def associate(
        self,
        position_m: np.ndarray,
        rssi: float,
        est: Estimates,
        n: float,
        variances: Variances | None = None,
    ) -> int | None:
        """The group that explains this RSSI best within the gate, or None. With a
        heteroscedastic model each residual is taken in the reading's own sigma on that
        landmark (RssiModel.sigma_at at the root of the expected squared distance, variances
        the landmarks' position variance; a landmark without one: the far sigma), expressed
        in far sigmas (sigma_db) so the gate reads as before."""
        model = self._model
        self._last_positions = {j: np.asarray(v[0]) for j, v in est.items()}
        best_g, best_r = None, math.inf
        for grp in self._groups.values():
            for j in grp.live:
                if j not in est:
                    continue
                lm_m, A = est[j]
                # a non-detection (rssi <= censor_db): the one-sided residual, so one far
                # from the landmark (predicted below the level) is explained exactly
                # Python floats: the model's scalar path (a reading meets every landmark)
                d = float(np.linalg.norm(position_m - lm_m))
                pred = model.predict(d, float(A), n=float(n))
                r = abs(model.residual(pred, float(rssi))[0])
                if model.heteroscedastic:
                    var = math.inf if variances is None else variances.get(j, math.inf)
                    r *= model.sigma_db / model.sigma_at(math.sqrt(d**2 + var))
                if r < best_r:
                    best_g, best_r = grp.g, r
        if (
            best_g is not None
            and best_r <= self._cfg.robust.association_gate_sigma * self._model.sigma_db
        ):
            return best_g
        return None

    def record(
        self, g: int, position_m: np.ndarray, rssi: float, sigma_db: float | None = None
    ) -> list[int]:
        """Store an associated observation with the factor sigma [dB] its chi-square uses
        (one for every hypothesis of the group, so siblings are compared on equal weights;
        None: rssi.factor_sigma_db); returns the live landmarks that receive it."""
        grp = self._groups[g]
        sigma = self._model.factor_sigma_db if sigma_db is None else float(sigma_db)
        grp.add(np.asarray(position_m, dtype=np.float64), float(rssi), sigma)
        for j in grp.live:
            self._n_obs[j] = self._n_obs.get(j, 0) + 1
        return list(grp.live)

    def is_censored(self, rssi: float) -> bool:
        """A non-detection: rssi at or below the model's censor_db (never without one)."""
        return bool(self._model.is_censored(rssi))

    def pool_add(self, entry: PoolEntry) -> None:
        self._pool.append(entry)
        self._pool_new += 1

    # -- initialisation --------------------------------------------------------------------
    def try_spawn(self, n: float) -> Spawn | None:
        """Multilaterate the pool; a new group if its spheres agree (see module docstring)."""
        cfg, init, model = self._cfg, self._cfg.init, self._model
        if len(self._pool) < init.min_observations or self._pool_new < self._retry_after:
            return None
        # an attempt only when a new sphere arrived since the previous one (_retry_after is 1:
        # one attempt per new pool entry at most, none while the pool is unchanged)
        self._pool_new = 0
        self._retry_after = 1
        if len(self.live_landmarks()) >= init.max_landmarks:
            return None
        entries = tuple(self._pool)
        c = np.array([e.position_m for e in entries])
        span = float(np.max(np.linalg.norm(c[:, None, :] - c[None, :, :], axis=2)))
        if span < init.min_baseline_m:
            return None
        pri = cfg.priors
        prior = None if pri.strength_db is None else (pri.strength_db, pri.strength_sigma_db)
        fits = pool_fits(entries, model, n, strength_prior=prior)
        if logger.isEnabledFor(logging.DEBUG):  # the list costs more than a fit's iteration
            logger.debug(
                "pool fits (chi2, sigma, position): %s",
                [
                    (round(f.chi2, 1), round(f.sigma_m, 3), np.round(f.position_m, 3).tolist())
                    for f in fits
                ],
            )
        dof = max(len(entries) - 4, 1)
        best = fits[0]
        # chi2 is in factor sigmas; the RMS gate is in per-reading sigmas
        rms = math.sqrt(best.chi2 / dof) * model.factor_sigma_db / model.sigma_db
        if not (np.all(np.isfinite(best.position_m)) and rms <= init.gate_sigma):
            return None
        if best.sigma_m > init.max_sigma_m:
            return None  # not observable yet: wait for more spheres
        existing = [est for est in (self._last_positions or {}).values()]
        if any(np.linalg.norm(best.position_m - q) < init.min_separation_m for q in existing):
            return None  # explained by a known landmark once it converges; keep pooling
        good = [best]
        for f in fits[1:]:
            if f.chi2 - best.chi2 > init.prune_delta_chi2 or len(good) >= 2:
                break
            if f.sigma_m <= 3.0 * init.max_sigma_m and all(
                np.linalg.norm(f.position_m - q.position_m) > init.merge_distance_m for q in good
            ):
                good.append(f)
        g = max(self._groups, default=-1) + 1
        hyps = []
        for f in good[: max(1, init.max_landmarks - len(self.live_landmarks()))]:
            hyps.append(Hypothesis(self._next_j, g, f.position_m.copy(), f.source_strength))
            self._group_of[self._next_j] = g
            self._n_obs[self._next_j] = len(entries)
            self._next_j += 1
        grp = _Group(g, [h.j for h in hyps])
        for e in entries:
            # the readings that started the group have no estimate to be weighed at: far sigma
            grp.add(e.position_m, e.rssi, model.factor_sigma_db)
        self._groups[g] = grp
        self._pool.clear()
        self._retry_after = 1
        logger.info(
            "landmark group %d started from %d spheres: %d hypotheses %s",
            g,
            len(entries),
            len(hyps),
            [np.round(h.position_m, 3).tolist() for h in hyps],
        )
        return Spawn(g, tuple(hyps), entries)

    def propose(self, proposal: LandmarkProposal, est: Estimates) -> Hypothesis | None:
        """A new group of one hypothesis at the proposal's prior mean, or None when it is
        rejected (see the module docstring); est: the live landmarks' estimates."""
        init = self._cfg.init
        pos = np.asarray(proposal.position_m, dtype=np.float64)
        cov = np.asarray(proposal.covariance_m2, dtype=np.float64)
        if pos.shape != (3,) or cov.shape != (3, 3) or not np.all(np.isfinite(pos)):
            logger.warning("landmark proposal dropped: needs a finite (3,) mean and (3, 3) cov")
            return None
        if not (math.isfinite(proposal.strength_db) and proposal.strength_sigma_db > 0):
            logger.warning("landmark proposal dropped: its strength prior is not usable")
            return None
        sigma = proposal.sigma_m
        if not (sigma <= init.max_sigma_m) or float(np.linalg.eigvalsh(cov)[0]) <= 0.0:
            return None
        if len(self.live_landmarks()) >= init.max_landmarks:
            return None
        if any(
            np.linalg.norm(pos - np.asarray(v[0])) < init.min_separation_m for v in est.values()
        ):
            return None
        g = max(self._groups, default=-1) + 1
        j = self._next_j
        self._next_j += 1
        self._group_of[j] = g
        self._n_obs[j] = 0
        self._groups[g] = _Group(g, [j])
        self._leader[g] = j
        self._pool.clear()
        self._pool_new = 0
        logger.info(
            "landmark %d (group %d) proposed at %s, sigma %.3f m",
            j,
            g,
            np.round(pos, 3).tolist(),
            sigma,
        )
        return Hypothesis(j, g, pos.copy(), float(proposal.strength_db))

    # -- pruning ---------------------------------------------------------------------------
    def prune(self, est: Estimates, n: float) -> list[int]:
        """Drop mirror hypotheses the data have ruled out; returns the pruned landmarks."""
        init, model = self._cfg.init, self._model
        pruned: list[int] = []
        for grp in self._groups.values():
            if len(grp.live) < 2:
                continue
            # the chi-square is at the current estimates, so every reading of the group is
            # predicted again: this work grows with the group while two hypotheses live
            p, z, sig = grp.readings()
            chi2 = {}
            for j in grp.live:
                if j not in est:
                    continue
                lm_m, A = est[j]
                pred = model.predict(np.linalg.norm(p - lm_m, axis=1), A, n=n)
                r = model.residual(pred, z)[0]  # one-sided if censored
                chi2[j] = float(np.sum((r / sig) ** 2))
            if len(chi2) < 2:
                continue
            order = sorted(chi2, key=chi2.__getitem__)
            best = order[0]
            self._leader[grp.g] = best
            for j in order[1:]:
                far = np.linalg.norm(est[j][0] - est[best][0]) > init.merge_distance_m
                if chi2[j] - chi2[best] > init.prune_delta_chi2 or not far:
                    grp.live.remove(j)
                    pruned.append(j)
        if pruned:
            self.n_pruned += len(pruned)
            logger.info("pruned landmark hypotheses %s", pruned)
        return pruned

    # -- for an estimator that explains readings by the sum of its landmarks ---------------
    def note_estimates(self, est: Estimates) -> None:
        """The live landmarks' estimates a spawn keeps init.min_separation_m from, for an
        estimator that does not call :meth:`associate` (which notes them otherwise)."""
        self._last_positions = {j: np.asarray(v[0]) for j, v in est.items()}

    def retire(self, js: Sequence[int]) -> list[int]:
        """Remove live landmarks an estimator's own test ruled out (counted in n_pruned);
        returns those that were live."""
        out = []
        for j in js:
            grp = self._groups.get(self._group_of.get(j, -1))
            if grp is not None and j in grp.live:
                grp.live.remove(j)
                out.append(j)
        self.n_pruned += len(out)
        if out:
            logger.info("retired landmark hypotheses %s", out)
        return out


def pool_fits(
    entries: Sequence[PoolEntry],
    model: RssiModel,
    n: float | None,
    *,
    strength_prior: tuple[float, float] | None = None,
) -> list[RssiFit]:
    """The RSSI fits of an initialisation pool (at least 4 entries), best (lowest chi2) first:
    one batch from the spheres' intersections and six points on the shell of median range
    around the sensors' centroid, then one from the mirror images of its best fit (reflection
    across the sensors' plane, inversion in their sphere). The second batch starts where the
    first one ended, so the two cannot share one: each costs about the same (per iteration,
    hardly per start). n: the path-loss exponent (None: model.n); strength_prior: as for
    fit_rssi_source."""
    c = np.array([e.position_m for e in entries])
    r = np.array([e.range_m for e in entries])
    s = np.array([e.range_sigma_m for e in entries])
    rssi = np.array([e.rssi for e in entries])
    starts = [cand.position_m for cand in multilaterate(c, r, s)]
    centroid = c.mean(axis=0)
    rm = float(np.median(r))
    starts += [centroid + rm * axis for axis in np.vstack([np.eye(3), -np.eye(3)])]
    fits = fit_rssi_source(c, rssi, model, starts, n=n, strength_prior=strength_prior)
    fits += fit_rssi_source(
        c, rssi, model, mirror_points(c, fits[0].position_m), n=n, strength_prior=strength_prior
    )
    fits.sort(key=lambda f: f.chi2)
    return fits


def rank_landmarks(
    t_s: float, landmarks: list[Landmark], leaders: set[int] | None = None
) -> LandmarkBank:
    """Sort group leaders first, then by sigma_m (largest-eigenvalue sqrt), then by more
    observations; set rank. leaders None: every landmark leads its own group."""

    def key(lm: Landmark) -> tuple[int, float, int]:
        lead = 0 if leaders is None or lm.j in leaders else 1
        return (lead, lm.sigma_m, -lm.n_observations)

    # a landmark whose estimate or marginal is not finite (a degenerate linearisation) is no
    # evidence a controller can act on: it is left out of the bank, and logged
    finite = [
        lm
        for lm in landmarks
        if np.all(np.isfinite(lm.position_m)) and np.all(np.isfinite(lm.covariance_m2))
    ]
    if len(finite) < len(landmarks):
        logger.warning(
            "left %d landmark(s) with a non-finite estimate or covariance out of the bank",
            len(landmarks) - len(finite),
        )
    ordered = sorted(finite, key=key)
    out = tuple(dataclasses.replace(lm, rank=r) for r, lm in enumerate(ordered))
    return LandmarkBank(t_s=t_s, landmarks=out)
