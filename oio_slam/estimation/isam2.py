"""Online estimator: iSAM2 (GTSAM's IncrementalFixedLagSmoother) over fingertip poses,
landmarks and source strengths, fed only new factors and values each step.

Design (measured in benchmarks/bench_estimation.py): the RSSI factor is a Python CustomFactor
(our model, unknown source strength A per landmark), and GTSAM's optimisers copy the whole
Values into every Python factor call, so its cost grows with the graph. So the poses live in a
fixed-lag window (config.isam2.window_s, default 10 s): landmarks, strengths and n stay alive
(re-stamped every step). Marginalising a pose together with its RSSI factors would freeze
their linearisation at an early, poor landmark estimate (measured: NEES far above chi-square),
so before a pose leaves the window (at half the window's age) its RSSI factors are removed
from iSAM2 and their readings re-added as a few nonlinear chunk factors on (L, A) with the
sensor position fixed at the pose's estimate (oio_slam.factors.rssi_batch_factor); the pose
then leaves with its odometry factors only. window_s = math.inf gives full iSAM2.

Non-detections (config.rssi.censor_db): both factor kinds get the detection level and give
such readings the one-sided residual; unassociated ones are counted, not pooled.
"""

from __future__ import annotations

import logging
import math
import re

import gtsam
import numpy as np

from oio_slam.errors import EstimationError, MeasurementError
from oio_slam.estimation.common import InputCounters, check_step_time, usable_observations
from oio_slam.estimation.config import EstimatorConfig
from oio_slam.estimation.landmarks import LandmarkManager, PoolEntry, Spawn, rank_landmarks
from oio_slam.factors import (
    odometry_factor,
    pose_prior_factor,
    robust_noise,
    rssi_batch_factor,
    rssi_factor,
)
from oio_slam.factors.keys import N_KEY, A, L, X, copy_value, key_char, key_index, key_name
from oio_slam.types import Landmark, LandmarkBank, Step

logger = logging.getLogger(__name__)


_BIG_LAG_S = 1e12


def _failing_key(e: RuntimeError) -> str:
    m = re.search(r"near variable (\d+)", str(e))
    return key_name(int(m.group(1))) if m else "unknown key"


class Isam2Estimator:
    """Online olfactory landmark SLAM on the Estimator protocol.

    record=True keeps every factor and initial value it creates (BatchEstimator uses it).
    """

    name = "isam2"

    def __init__(self, config: EstimatorConfig | None = None, record: bool = False) -> None:
        self.config = config if config is not None else EstimatorConfig()
        cfg = self.config
        self._lag = cfg.isam2.window_s if math.isfinite(cfg.isam2.window_s) else _BIG_LAG_S
        self._smoother = self._new_smoother()
        self.manager = LandmarkManager(cfg)
        self.counters = InputCounters()
        self._rssi_noise = robust_noise(cfg.rssi.factor_sigma_db, cfg.robust.kernel, cfg.robust_factor_k)  # type: ignore[arg-type]
        self._est = gtsam.Values()
        self._last_k: int | None = None
        self._last_t: float | None = None
        self._t_of_k: dict[int, float] = {}
        self._window_factors: list[gtsam.NonlinearFactor] = []
        self._bank: LandmarkBank | None = None
        self._cov_cache: dict[int, np.ndarray] = {}
        self.record = record
        self.recorded_factors: list[tuple[gtsam.NonlinearFactor, int | None]] = []
        self.recorded_initial = gtsam.Values()
        self.pruned: set[int] = set()
        self._pending: list[tuple[int, int, int, int, float, gtsam.NonlinearFactor]] = []
        self._rssi_index: dict[int, list[tuple[int, int, int, float]]] = {}  # k -> idx, j, i, rssi
        self._removed_cache: dict[int, gtsam.NonlinearFactor] = {}
        self._chunk_rows: dict[int, tuple[list[np.ndarray], list[float]]] = {}
        self._chunk: dict[int, tuple[int, gtsam.NonlinearFactor]] = {}  # j -> iSAM2 index, factor
        self._pending_chunks: list[tuple[int, int, gtsam.NonlinearFactor]] = []
        self._rssi_meta: dict[int, tuple[int, int, int, float]] = {}  # id(factor) -> k, j, i, rssi
        self._chunk_meta: dict[int, int] = {}  # id(chunk factor) -> j
        self._unfrozen: list[int] = []  # pose indices k with RSSI factors still in iSAM2
        self.n_frozen_poses = 0

    # -- plumbing --------------------------------------------------------------------------
    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        p = gtsam.ISAM2Params()
        # per variable type: poses [rad, m] and landmarks [m] at relinearize_threshold, the
        # source strength and n at their own (a 0.01 dB change is noise, and relinearising A
        # relinearises every RSSI and chunk factor of its landmark)
        ic = self.config.isam2
        thr = ic.relinearize_threshold
        tmap = gtsam.ISAM2ThresholdMap()
        tmap.insert(("x", np.full(6, thr)))
        tmap.insert(("l", np.full(3, thr)))
        tmap.insert(("a", np.array([ic.relinearize_strength_db])))
        tmap.insert(("n", np.array([thr])))
        p.setRelinearizeThreshold(tmap)
        p.relinearizeSkip = 1
        if ic.optimizer == "dogleg":
            # trust region: on a plume landmark's curved range ridge Gauss-Newton overshoots
            # from side to side (measured: 0.11 m of position and 0.17-0.69 m of sigma swing
            # per step, error steady at 0.1 m); Powell's dogleg steps stay on it (7 mm)
            d = gtsam.ISAM2DoglegParams()
            d.setInitialDelta(ic.dogleg_initial_delta)
            p.setOptimizationParams(d)
        if ic.factorization == "QR":
            p.setFactorization("QR")
        return gtsam.IncrementalFixedLagSmoother(self._lag, p)

    def _n(self) -> float:
        if self.config.isam2.estimate_n and self._est.exists(N_KEY):
            return float(self._est.atVector(N_KEY)[0])
        return self.config.rssi.n

    def _estimates(self) -> dict[int, tuple[np.ndarray, float]]:
        out = {}
        for j in self.manager.live_landmarks():
            if self._est.exists(L(j)):
                out[j] = (self._est.atPoint3(L(j)), float(self._est.atVector(A(j))[0]))
        return out

    def _add(self, graph: gtsam.NonlinearFactorGraph, f: gtsam.NonlinearFactor, j: int | None) -> None:
        graph.add(f)
        self._window_factors.append(f)
        if self.record:
            self.recorded_factors.append((f, j))

    def _add_rssi(self, graph: gtsam.NonlinearFactorGraph, k: int, j: int, i: int, rssi: float) -> None:
        f = self._rssi(k, j, i, rssi)
        self._rssi_meta[id(f)] = (k, j, i, rssi)
        self._pending.append((graph.size(), k, j, i, rssi, f))
        self._add(graph, f, j)

    def _rssi(self, k: int, j: int, i: int, rssi: float) -> gtsam.CustomFactor:
        cfg = self.config
        keys = (X(k), L(j), A(j)) + ((N_KEY,) if cfg.isam2.estimate_n else ())
        return rssi_factor(keys, rssi, cfg.rssi, self._rssi_noise, cfg.mounts[i])

    # -- protocol --------------------------------------------------------------------------
    def add_step(self, step: Step) -> None:
        """Add step k: odometry factor from k-1 (or a prior at k = 0), RSSI factors for
        associated observations, new landmarks from the pool; one iSAM2 update."""
        cfg = self.config
        check_step_time(step, self._last_k, self._last_t)
        k, t = step.k, step.t_s
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {X(k): t}

        if self._last_k is None:
            self._add(graph, pose_prior_factor(X(k), step.world_T_ee, cfg.priors.rot_sigma_rad, cfg.priors.trans_sigma_m), None)
            pose0 = step.world_T_ee
        else:
            prev = self._est.atPose3(X(self._last_k))
            try:
                if step.odometry is None:
                    raise MeasurementError(f"step {k}: odometry is missing")
                f = odometry_factor(X(self._last_k), X(k), step.odometry)
                self._add(graph, f, None)
                pose0 = prev.compose(step.odometry.ee0_T_ee1)
            except MeasurementError as e:
                self.counters.n_bad_odometry += 1
                logger.warning("step %d: odometry dropped (%s); using a loose prior at the FK pose", k, e)
                self._add(graph, pose_prior_factor(X(k), step.world_T_ee, 10 * cfg.priors.rot_sigma_rad, 10 * cfg.priors.trans_sigma_m), None)
                pose0 = step.world_T_ee
        if cfg.priors.fk_trans_sigma_m is not None and self._last_k is not None:
            self._add(graph, pose_prior_factor(X(k), step.world_T_ee, cfg.priors.fk_rot_sigma_rad, cfg.priors.fk_trans_sigma_m), None)
        values.insert(X(k), pose0)
        if self.record:
            self.recorded_initial.insert(X(k), pose0)
        self._t_of_k[k] = t

        n = self._n()
        est = self._estimates()
        for obs in usable_observations(step, len(cfg.mounts), self.counters):
            p = pose0.compose(cfg.mounts[obs.sensor_id]).translation()
            g = self.manager.associate(p, obs.rssi, est, n)
            if g is None:
                if self.manager.is_censored(obs.rssi):  # a non-detection gives no sphere
                    self.counters.n_censored_unassociated += 1
                    continue
                self.manager.pool_add(PoolEntry(k, t, obs.sensor_id, p, obs.rssi, obs.range_m, obs.range_sigma_m))
                continue
            for j in self.manager.record(g, p, obs.rssi):
                self._add_rssi(graph, k, j, obs.sensor_id, obs.rssi)

        # freeze before spawning: a new landmark's chunk must be the only one this update
        remove: list[int] = self._freeze(graph, t) if math.isfinite(cfg.isam2.window_s) else []
        spawn = self.manager.try_spawn(n)
        if spawn is not None:
            remove += self._add_spawn(spawn, graph, values, k, t)

        for j in self.manager.live_landmarks():
            stamps[L(j)] = t
            stamps[A(j)] = t
        if cfg.isam2.estimate_n and (self._est.exists(N_KEY) or values.exists(N_KEY)):
            stamps[N_KEY] = t

        self._update(graph, values, stamps, remove)
        self._last_k, self._last_t = k, t
        self.counters.n_steps += 1
        self._bank = None
        pruned = self.manager.prune(self._estimates(), self._n())
        self.pruned.update(pruned)
        if len(self._window_factors) > 4096 and math.isfinite(cfg.isam2.window_s):
            self._window_factors = [
                f for f in self._window_factors if all(self._est.exists(key) for key in f.keys())
            ]

    def _add_spawn(self, spawn: Spawn, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, k: int, t: float) -> list[int]:
        """New landmarks with loose priors and the readings that started them: on their poses
        while those are young, else (pose frozen or gone) as chunk rows at their positions."""
        cfg = self.config
        remove: list[int] = []
        if cfg.isam2.estimate_n and not self._est.exists(N_KEY) and not values.exists(N_KEY):
            values.insert(N_KEY, np.array([cfg.rssi.n]))
            self._add(graph, gtsam.PriorFactorVector(N_KEY, np.array([cfg.rssi.n]), gtsam.noiseModel.Isotropic.Sigma(1, cfg.priors.n_sigma)), None)
            if self.record:
                self.recorded_initial.insert(N_KEY, np.array([cfg.rssi.n]))
        for h in spawn.hypotheses:
            values.insert(L(h.j), h.position_m)
            values.insert(A(h.j), np.array([h.source_strength]))
            if self.record:
                self.recorded_initial.insert(L(h.j), h.position_m)
                self.recorded_initial.insert(A(h.j), np.array([h.source_strength]))
            self._add(graph, gtsam.PriorFactorPoint3(L(h.j), h.position_m, gtsam.noiseModel.Isotropic.Sigma(3, cfg.priors.landmark_sigma_m)), h.j)
            self._add(graph, gtsam.PriorFactorVector(A(h.j), np.array([h.source_strength]), gtsam.noiseModel.Isotropic.Sigma(1, cfg.priors.strength_sigma_db)), h.j)
            old_pos, old_z = [], []
            for e in spawn.entries:
                young = e.k == k or (self._est.exists(X(e.k)) and t - e.t_s < 0.4 * self._lag)
                if young:
                    self._add_rssi(graph, e.k, h.j, e.i, e.rssi)
                else:
                    old_pos.append(e.position_m)
                    old_z.append(e.rssi)
                    if self.record:  # the batch graph keeps every reading on its pose
                        self.recorded_factors.append((self._rssi(e.k, h.j, e.i, e.rssi), h.j))
            if old_pos:
                remove += self._extend_chunk(graph, h.j, old_pos, old_z)
        return remove

    def _freeze(self, graph: gtsam.NonlinearFactorGraph, t: float) -> list[int]:
        """Move the RSSI readings of poses older than half the window into chunk factors on
        (L, A); returns the iSAM2 factor indices to remove. Runs once a quarter window of
        poses is due, so chunks hold many readings."""
        age = 0.5 * self._lag
        due = [k for k in self._unfrozen if t - self._t_of_k[k] >= age]
        if not due or t - self._t_of_k[due[0]] < age + 0.25 * self._lag:
            return []
        cfg = self.config
        rows: dict[int, tuple[list[np.ndarray], list[float]]] = {}
        remove: list[int] = []
        for k in due:
            pose = self._est.atPose3(X(k))
            for idx, j, i, rssi in self._rssi_index.pop(k, []):
                remove.append(idx)
                if j in self.pruned:
                    continue
                pr = rows.setdefault(j, ([], []))
                pr[0].append(pose.compose(cfg.mounts[i]).translation())
                pr[1].append(rssi)
        due_set = set(due)
        self._unfrozen = [k for k in self._unfrozen if k not in due_set]
        self.n_frozen_poses += len(due)
        removed = {id(f) for f in self._factors_by_index(remove)}
        for fid in removed:
            self._rssi_meta.pop(fid, None)
        self._window_factors = [f for f in self._window_factors if id(f) not in removed]
        for j, (pos, z) in rows.items():
            remove += self._extend_chunk(graph, j, pos, z)
        return remove

    def _extend_chunk(self, graph: gtsam.NonlinearFactorGraph, j: int, pos: list[np.ndarray], z: list[float]) -> list[int]:
        """Append readings to landmark j's chunk factor (one per landmark, replaced by a longer
        one); returns the iSAM2 index of the factor it replaces, if any."""
        cfg = self.config
        allpos, allz = self._chunk_rows.setdefault(j, ([], []))
        allpos.extend(pos)
        allz.extend(z)
        remove = []
        old = self._chunk.pop(j, None)
        if old is not None:
            remove.append(old[0])
            self._chunk_meta.pop(id(old[1]), None)
            self._window_factors = [f for f in self._window_factors if f is not old[1]]
        keys = (L(j), A(j)) + ((N_KEY,) if cfg.isam2.estimate_n else ())
        f = rssi_batch_factor(keys, np.array(allpos), np.array(allz), cfg.rssi, cfg.robust.kernel,
                              cfg.robust_factor_k)
        self._pending_chunks.append((graph.size(), j, f))
        self._chunk_meta[id(f)] = j
        graph.add(f)
        self._window_factors.append(f)
        return remove

    def _factors_by_index(self, idx: list[int]) -> list[gtsam.NonlinearFactor]:
        return [self._removed_cache.pop(i) for i in idx if i in self._removed_cache]

    def _smoother_update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: dict[int, float], remove: list[int] | None = None) -> None:
        self._smoother.update(graph, values, stamps, remove or [])

    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: dict[int, float], remove: list[int] | None = None) -> None:
        pending, self._pending = self._pending, []
        chunks, self._pending_chunks = self._pending_chunks, []
        try:
            self._smoother_update(graph, values, stamps, remove)
            self._register(pending, chunks)
            for _ in range(self.config.isam2.extra_updates):  # more Gauss-Newton steps, no new data
                self._smoother_update(gtsam.NonlinearFactorGraph(), gtsam.Values(), stamps, [])
            self._est = self._smoother.calculateEstimate()
            return
        except RuntimeError as e:
            self.counters.n_failures += 1
            err = EstimationError(f"iSAM2 update failed near {_failing_key(e)}: {e}; rebuilding the graph")
            logger.error("%s", err)
            cause = e
        try:
            self._rebuild(values, stamps)
        except RuntimeError as e2:
            raise EstimationError(
                f"iSAM2 could not recover (near {_failing_key(e2)}): {e2}; "
                "check the observations and the landmark priors"
            ) from cause

    def _register(self, pending: list, chunks: list) -> None:
        """Remember the iSAM2 indices of the RSSI and chunk factors just added (for freezing)."""
        if not math.isfinite(self.config.isam2.window_s):
            return
        new_idx = self._smoother.getISAM2Result().getNewFactorsIndices()
        ks = set()
        for pos, k, j, i, rssi, f in pending:
            idx = int(new_idx[pos])
            self._rssi_index.setdefault(k, []).append((idx, j, i, rssi))
            self._removed_cache[idx] = f
            ks.add(k)
        for pos, j, f in chunks:
            self._chunk[j] = (int(new_idx[pos]), f)
        self._unfrozen = sorted(set(self._unfrozen) | ks)

    def _rebuild(self, new_values: gtsam.Values, stamps: dict[int, float]) -> None:
        """A fresh smoother from the recorded factors over the live keys, at the last good
        estimate, with weak priors on the new keys and on the carried-over landmarks."""
        cfg = self.config
        values = gtsam.Values()
        for src in (self._est, new_values):
            for key in src.keys():
                if not values.exists(key):
                    copy_value(src, values, key)
        graph = gtsam.NonlinearFactorGraph()
        graph_factors = []
        for f in self._window_factors:
            if all(values.exists(key) for key in f.keys()):
                graph.add(f)
                graph_factors.append(f)
        weak_pose = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
        # the window's oldest pose carried the marginalised past: anchor it at its estimate
        pose_ks = [key_index(key) for key in values.keys() if key_char(key) == "x"]
        if pose_ks and math.isfinite(cfg.isam2.window_s):
            k0 = min(pose_ks)
            f0 = pose_prior_factor(X(k0), values.atPose3(X(k0)), cfg.priors.rot_sigma_rad, cfg.priors.trans_sigma_m)
            graph.add(f0)
            graph_factors.append(f0)
        for key in values.keys():
            c = key_char(key)
            if c == "x" and new_values.exists(key):
                f = gtsam.PriorFactorPose3(key, values.atPose3(key), weak_pose)
            elif c == "l":
                f = gtsam.PriorFactorPoint3(key, values.atPoint3(key), gtsam.noiseModel.Isotropic.Sigma(3, cfg.priors.landmark_sigma_m))
            else:
                continue
            graph.add(f)
            graph_factors.append(f)
        all_stamps = {key: self._t_of_k.get(key_index(key), self._last_t or 0.0) for key in values.keys() if key_char(key) == "x"}
        all_stamps.update(stamps)
        for key in values.keys():
            all_stamps.setdefault(key, max(all_stamps.values()))
        self._smoother = self._new_smoother()
        # factor indices of the old smoother are void: register the carried-over RSSI and
        # chunk factors under their new indices (pending lists are rebuilt from the graph)
        self._rssi_index.clear()
        self._removed_cache.clear()
        self._chunk.clear()
        self._unfrozen.clear()
        pending, chunks = [], []
        for pos, f in enumerate(graph_factors):
            if id(f) in self._rssi_meta:
                k, j, i, rssi = self._rssi_meta[id(f)]
                pending.append((pos, k, j, i, rssi, f))
            elif id(f) in self._chunk_meta:
                chunks.append((pos, self._chunk_meta[id(f)], f))
        self._smoother_update(graph, values, all_stamps)
        self._est = self._smoother.calculateEstimate()
        self._register(pending, chunks)
        logger.warning("iSAM2 rebuilt over %d variables and %d factors", values.size(), graph.size())

    # -- results ---------------------------------------------------------------------------
    def estimate(self) -> gtsam.Values:
        """The current estimate of the live variables (poses in the window, landmarks, A)."""
        return self._est

    def bank(self) -> LandmarkBank:
        if self._bank is not None:
            return self._bank
        lms = []
        for j in self.manager.live_landmarks():
            if not self._est.exists(L(j)):
                continue
            try:
                cov = np.asarray(self._smoother.marginalCovariance(L(j)))
            except RuntimeError as e:
                logger.warning("marginal covariance of %s failed: %s", key_name(L(j)), e)
                cov = np.full((3, 3), math.inf)
            lms.append(
                Landmark(
                    j=j, position_m=np.asarray(self._est.atPoint3(L(j))).copy(), covariance_m2=cov,
                    source_strength=float(self._est.atVector(A(j))[0]),
                    n_observations=self.manager.n_observations(j),
                )
            )
        self._bank = rank_landmarks(self._last_t or 0.0, lms, self.manager.leaders())
        return self._bank
