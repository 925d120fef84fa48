"""OlfactoryGraph: one step of the olfactory factor graph, shared by the online and batch
estimators.

Per step: the pose factor (a prior at k = 0, else odometry, plus the FK pose prior when
configured), association of each usable observation with a landmark group (RSSI factors on
its live hypotheses) or the initialisation pool, the freeze of old readings into chunks (the
window's rule, see oio_slam.estimation.window), and new landmarks from the pool with their
priors and the readings that started them. :meth:`OlfactoryGraph.step` returns the new
factors, values and stamps as a :class:`GraphUpdate`; record=True also keeps every factor and
initial value on the poses they belong to (the batch estimator's whole-trial graph), and the
plain (k, j, i, rssi) of every recorded RSSI factor (:class:`RecordedReading`).

A residual sigma that grows with distance (config.rssi.heteroscedastic, RssiModel.sigma_at):
each reading's factor sigma is fixed when it arrives, from the landmark estimate of that moment
(RssiModel.factor_sigma_at at the sensor-landmark distance and the trace of the landmark's
marginal covariance, which the estimator passes per step: no marginal per reading), rounded up
to SIGMA_STEP_DB (oio_slam.estimation.common) so one noise model serves many factors; a weight,
not a function of the state. The readings that start a landmark have no estimate yet and get
the far sigma. A constant model gives every reading rssi.factor_sigma_db, as before.

Under the AR(1) residual model (config.rssi.residual_model = "ar1") each landmark's detected
readings form one chain over every sensor (oio_slam.estimation.ar1): a reading is an
rssi_ar1_factor on its predecessor (sensor position fixed at its current estimate), the first
of a chain an rssi_factor with the stationary sigma_db, a non-detection the inflated one-sided
rssi_factor as before (a heteroscedastic residual sigma is not combined with it: the config
refuses the pair). Recording (the batch estimator's graph, whose vectorised solver weighs
readings as independent) supports only the inflated model: a ConfigError says so.

Under the summed measurement (config.isam2.measurement = "sum") a sensor reads the sum in
concentration of every source around it (RssiModel.residual_sum), as in the joint EKF
(oio_slam.estimation.ekf_sum, whose rule this shares through oio_slam.estimation.summed):

* **Which landmarks**: the reading is predicted from the first-ranked hypothesis of every
  landmark group (LandmarkManager.leaders) at the estimate of its arrival; those whose share
  of the summed concentration is at least 10^(-ekf.sum_contribute_db / 10) are the keys of
  its factor (oio_slam.factors.rssi_sum_factor on X(k) and their (L_j, A_j)); the others'
  prediction, at that estimate, is its fixed background. The set is fixed at arrival and not
  revised later (a landmark spawned afterwards does not join an older reading's sum; one the
  mirror pruning removes leaves it at the next freeze, oio_slam.estimation.window). A
  non-detection predicted below the level takes the landmarks whose own prediction is within
  sum_contribute_db of the level (none: it is counted in n_censored_unassociated and dropped).
* **Censoring and the near field**: the one-sided residual and d_eff of the model, as today.
* **Unexplained**: a detection above the summed prediction by more than
  ekf.sum_unexplained_sigma per-reading sigmas (and above every mirror alternative's) goes to
  the initialisation pool with its excess over the prediction (n_unexplained); with no
  landmark yet every detection goes to the pool as it is. A landmark the pool spawns takes
  its readings' excess with no background (the other landmarks held at their estimates of
  the readings' arrival).
* **Mirrors**: a group's other hypotheses take the reading under the sum of the other
  groups' first-ranked landmarks, held at their estimate as the factor's background, and
  itself (keys X(k), L_s, A_s), when it contributes; the reading is recorded in the group of
  every contributing landmark, so the mirror pruning compares siblings as today.
* **Weights**: with a heteroscedastic model the smallest reading sigma over the landmarks the
  reading is weighed against (as the joint EKF). No innovation gate: the robust kernel is.
* **Scan**: every usable reading also enters :attr:`OlfactoryGraph.sum_window`
  (oio_slam.estimation.sum_window.SumWindow), over which the estimator looks for one more
  source (Isam2Estimator, ekf.sum_scan_every).

Not with estimate_n, the AR(1) residual model or recording (ConfigError).

The two sensors' simultaneous pair (config.pair.mode = "pair"): when an action holds one
detection of each paired sensor and both are associated with the same landmark group, each
live hypothesis j of the group gets one pair factor (oio_slam.factors.pair.rssi_pair_factor)
on (X(k), L(j), A(j)) and, with a difference offset (pair.noise.difference_offset_sigma_db >
0), B(j): each landmark its own offset, as each EKF filter has, created at its first pair
factor with a prior of that sigma and kept alive with the landmark. Otherwise (a
non-detection, one reading, the two in different groups) the readings go one by one as
before. The pair factors freeze into per-landmark pair chunks (oio_slam.estimation.window).
Not with recording (the batch estimator), the AR(1) model, an estimated n or the summed
measurement (ConfigError).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import gtsam
import numpy as np

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.estimation.ar1 import Ar1Chains, Ar1Link, ChainEnd, ReadingClock
from oio_slam.estimation.common import (
    InputCounters,
    check_step_time,
    paired_entries,
    paired_readings,
    reading_sigma_db,
    usable_observations,
)
from oio_slam.estimation.config import EstimatorConfig
from oio_slam.estimation.landmarks import LandmarkManager, PoolEntry, Spawn, Variances
from oio_slam.estimation.sum_window import SumWindow
from oio_slam.estimation.summed import (
    SummedReading,
    excess_entry,
    is_unexplained,
    summed_reading,
)
from oio_slam.estimation.window import ChunkRow, ChunkWindow, FactorSlot, PairSlot, SumReading
from oio_slam.factors import (
    odometry_factor,
    pose_prior_factor,
    robust_noise,
    rssi_ar1_factor,
    rssi_factor,
    rssi_sum_factor,
)
from oio_slam.factors.keys import N_KEY, A, B, L, X
from oio_slam.factors.pair import rssi_pair_factor
from oio_slam.models.pair import PairModel
from oio_slam.types import Observation, Step

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class GraphUpdate:
    """What one step adds: factors, initial values, smoother stamps [s] per key, the new
    landmark group (or None), and the iSAM2 factor indices the freeze removes."""

    factors: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    stamps: dict[int, float]
    spawned: Spawn | None
    remove: list[int]


@dataclass(frozen=True, slots=True)
class RecordedReading:
    """The reading behind one recorded RSSI factor: step k, landmark j, sensor i, rssi [dB],
    and the factor sigma [dB] it was given on arrival (rssi.factor_sigma_db for a constant
    model)."""

    k: int
    j: int
    i: int
    rssi: float
    sigma_db: float
    still_s: float = 0.0  # how long the sensor had held still (Observation.still_s) [s]


class OlfactoryGraph:
    """Graph construction: association, spawning, factor creation, optional recording."""

    def __init__(self, config: EstimatorConfig, record: bool = False) -> None:
        if record and config.isam2.measurement == "sum":
            raise ConfigError(
                "the batch estimator records one landmark per reading; for the summed "
                'measurement in the batch fit set [estimator.batch] measurement = "sum" '
                'and keep [estimator.isam2] measurement = "one"'
            )
        if record and config.rssi.ar1:
            raise ConfigError(
                "the batch estimator weighs RSSI readings as independent (residual_model "
                "'inflated'); set [estimator.rssi] residual_model = \"inflated\" for it, or use "
                "the isam2 or ekf estimator with 'ar1'"
            )
        if record and config.pair.on:
            raise ConfigError(
                "the batch estimator takes each reading on its own; set [estimator.pair] "
                "mode = 'off' for it, or use the isam2 or ekf estimator with the pair"
            )
        self.config = config
        self.manager = LandmarkManager(config)
        self.counters = InputCounters()
        self.rssi_noise = robust_noise(
            config.rssi.factor_sigma_db,
            config.robust.kernel,  # type: ignore[arg-type]
            config.robust_factor_k,
        )
        self.record = record
        self.recorded_factors: list[
            tuple[gtsam.NonlinearFactor, int | None]
        ] = []  # (f, landmark j)
        self.recorded_initial = gtsam.Values()
        # with record=True: one entry per recorded RSSI factor, in recording order
        self.recorded_readings: list[RecordedReading] = []
        self.pruned: set[int] = set()
        # the AR(1) residual model's reading index and each landmark's chain
        self.clock = ReadingClock()
        self.chains = Ar1Chains(config.rssi)
        self._ar1_noise: dict[float, gtsam.noiseModel.Base] = {}  # link sigma [dB] -> noise
        # a heteroscedastic model's noise models, one per (quantised) reading sigma [dB]
        self._sigma_noise: dict[float, gtsam.noiseModel.Base] = {}
        # the pair observation (config.pair): its model, the landmarks with a B variable, and
        # the pair factors added and the actions taken one reading at a time instead
        self.pair = (
            PairModel(config.rssi, config.pair.noise)
            if config.pair.on and config.pair.noise is not None
            else None
        )
        self._with_b: set[int] = set()
        self.n_pair_factors = 0
        self.n_pair_unpaired = 0
        self.last_k: int | None = None
        self.last_t: float | None = None
        self.summed = config.isam2.measurement == "sum"
        self.n_unexplained = 0  # "sum": detections the landmarks left unexplained (pooled)
        # "sum": the recent usable readings with their factor sigmas, for the scan
        self.sum_window = SumWindow(config)

    # -- factors and estimates ---------------------------------------------------------------
    def noise(self, sigma_db: float | None) -> gtsam.noiseModel.Base:
        """The robust noise of a reading weighed with factor sigma sigma_db [dB] (None, or a
        constant model: rssi.factor_sigma_db); one object per distinct sigma (the graph's
        sigmas are quantised, oio_slam.estimation.common.reading_sigma_db). The kernel width
        stays robust.k in the reading's own sigma."""
        if sigma_db is None or not self.config.rssi.heteroscedastic:
            return self.rssi_noise
        noise = self._sigma_noise.get(sigma_db)
        if noise is None:
            cfg = self.config
            noise = robust_noise(
                sigma_db,
                cfg.robust.kernel,  # type: ignore[arg-type]
                cfg.robust_factor_k,
            )
            self._sigma_noise[sigma_db] = noise
        return noise

    def rssi_factor(
        self, k: int, j: int, i: int, rssi: float, sigma_db: float | None = None
    ) -> gtsam.CustomFactor:
        """The RSSI factor of reading rssi [dB] of sensor i at step k on landmark j, weighed
        with factor sigma sigma_db [dB] (None: rssi.factor_sigma_db)."""
        cfg = self.config
        keys = (X(k), L(j), A(j)) + ((N_KEY,) if cfg.isam2.estimate_n else ())
        return rssi_factor(keys, rssi, cfg.rssi, self.noise(sigma_db), cfg.mounts[i])

    def ar1_rssi_factor(
        self, k: int, j: int, i: int, rssi: float, link: Ar1Link
    ) -> gtsam.CustomFactor:
        """The factor of detected reading rssi [dB] of sensor i at step k on landmark j, chained
        by link (the AR(1) model): rssi_ar1_factor, or rssi_factor with the stationary sigma
        for the first reading of a chain."""
        cfg = self.config
        keys = (X(k), L(j), A(j)) + ((N_KEY,) if cfg.isam2.estimate_n else ())
        noise = self._ar1_noise.get(link.sigma_db)
        if noise is None:
            noise = robust_noise(
                link.sigma_db,
                cfg.robust.kernel,  # type: ignore[arg-type]
                cfg.robust.k,
            )
            self._ar1_noise[link.sigma_db] = noise
        if link.prev is None:
            return rssi_factor(keys, rssi, cfg.rssi, noise, cfg.mounts[i])
        prev = (link.prev.position_m, link.prev.rssi, link.coefficient)
        return rssi_ar1_factor(keys, rssi, cfg.rssi, noise, cfg.mounts[i], prev)

    def _link(
        self, j: int, n: int, k: int, i: int, p: np.ndarray, rssi: float, estimate: gtsam.Values
    ) -> Ar1Link:
        """The AR(1) link of landmark j's detected reading n (sensor i at step k, position p
        (3,) [m]); the chain then continues from it. The predecessor's sensor position is
        taken at its pose's current estimate when that pose is still in the window."""
        link = self.chains.link(j, n)
        end = link.prev
        if end is not None and estimate.exists(X(end.k)):
            pos = estimate.atPose3(X(end.k)).compose(self.config.mounts[end.i]).translation()
            end = ChainEnd(end.n, end.k, end.i, pos, end.rssi)
            link = Ar1Link(link.coefficient, link.sigma_db, end)
        self.chains.advance(j, ChainEnd(n, k, i, p, rssi))
        return link

    def n(self, estimate: gtsam.Values) -> float:
        """The path-loss exponent: estimated when configured and present, else the model's."""
        if self.config.isam2.estimate_n and estimate.exists(N_KEY):
            return float(estimate.atVector(N_KEY)[0])
        return self.config.rssi.n

    def estimates(self, estimate: gtsam.Values) -> dict[int, tuple[np.ndarray, float]]:
        """j -> (position (3,) [m], A [dB]) of the live landmarks in estimate."""
        out = {}
        for j in self.manager.live_landmarks():
            if estimate.exists(L(j)):
                out[j] = (estimate.atPoint3(L(j)), float(estimate.atVector(A(j))[0]))
        return out

    def _add(
        self,
        window: ChunkWindow,
        graph: gtsam.NonlinearFactorGraph,
        f: gtsam.NonlinearFactor,
        j: int | None,
        slot: FactorSlot | None = None,
    ) -> None:
        window.add(graph, f, slot)
        if self.record:
            self.recorded_factors.append((f, j))

    def _add_rssi(
        self,
        window: ChunkWindow,
        graph: gtsam.NonlinearFactorGraph,
        k: int,
        j: int,
        i: int,
        rssi: float,
        link: Ar1Link | None = None,
        sigma_db: float | None = None,
        still_s: float = 0.0,
    ) -> None:
        """Add the factor of one reading: chained by link (AR(1) model), else independent
        with factor sigma sigma_db [dB] (None: rssi.factor_sigma_db), in its pose's factor
        when the window has one per pose; still_s: how long its sensor had held still [s] (kept
        for the batch's reweighting)."""
        if link is None and window.per_pose:
            window.add_reading(k, j, i, rssi, sigma_db)
            if self.record:  # the batch graph keeps one factor per reading
                self.recorded_factors.append((self.rssi_factor(k, j, i, rssi, sigma_db), j))
        else:
            if link is None:
                f = self.rssi_factor(k, j, i, rssi, sigma_db)
            else:
                f = self.ar1_rssi_factor(k, j, i, rssi, link)
            slot = FactorSlot(k, j, i, rssi, f, link=link, sigma_db=sigma_db)
            self._add(window, graph, f, j, slot)
        if self.record:
            sigma = self.config.rssi.factor_sigma_db if sigma_db is None else sigma_db
            self.recorded_readings.append(RecordedReading(k, j, i, rssi, sigma, still_s))

    # -- one step ----------------------------------------------------------------------------
    def step(
        self,
        step: Step,
        estimate: gtsam.Values,
        window: ChunkWindow,
        variances: Variances | None = None,
    ) -> GraphUpdate:
        """The factors, values and stamps step k adds, given the current estimate (previous
        pose, landmarks) and the window (live factors, freezing). variances: the live
        landmarks' position variance (trace of the 3x3 marginal covariance [m^2]) at the
        estimate, which a heteroscedastic model's per-reading sigma needs (a landmark
        missing from it gets the far sigma); unused with a constant model."""
        cfg, pri = self.config, self.config.priors
        check_step_time(step, self.last_k, self.last_t)
        k, t = step.k, step.t_s
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {X(k): t}

        if self.last_k is None:
            self._add(
                window,
                graph,
                pose_prior_factor(X(k), step.world_T_ee, pri.rot_sigma_rad, pri.trans_sigma_m),
                None,
            )
            pose0 = step.world_T_ee
        else:
            prev = estimate.atPose3(X(self.last_k))
            try:
                if step.odometry is None:
                    raise MeasurementError(f"step {k}: odometry is missing")
                f = odometry_factor(X(self.last_k), X(k), step.odometry)
                self._add(window, graph, f, None)
                pose0 = prev.compose(step.odometry.ee0_T_ee1)
            except MeasurementError as e:
                self.counters.n_bad_odometry += 1
                logger.warning(
                    "step %d: odometry dropped (%s); using a loose prior at the FK pose", k, e
                )
                loose = pose_prior_factor(
                    X(k), step.world_T_ee, 10 * pri.rot_sigma_rad, 10 * pri.trans_sigma_m
                )
                self._add(window, graph, loose, None)
                pose0 = step.world_T_ee
        if (
            pri.fk_trans_sigma_m is not None
            and pri.fk_rot_sigma_rad is not None  # PriorConfig sets both or neither
            and self.last_k is not None
        ):
            fk = pose_prior_factor(
                X(k), step.world_T_ee, pri.fk_rot_sigma_rad, pri.fk_trans_sigma_m
            )
            self._add(window, graph, fk, None)
        values.insert(X(k), pose0)
        if self.record:
            self.recorded_initial.insert(X(k), pose0)
        window.note_pose(k, t)

        n = self.n(estimate)
        est = self.estimates(estimate)
        usable = usable_observations(step, len(cfg.mounts), self.counters)
        n0 = self.clock.n_readings  # reading index of usable[0]
        self.clock.add_step(k, tuple(obs.sensor_id for obs in usable))
        ar1, het = cfg.rssi.ar1, cfg.rssi.heteroscedastic
        var = variances if variances is not None else {}
        paired = None
        if self.pair is not None:
            paired, read = paired_readings(usable, cfg.pair.sensors, self.pair)
            self.n_pair_unpaired += int(paired is None and read)
        held: dict[int, tuple[int, list[int], dict[int, float | None]]] = {}
        for q, obs in enumerate(usable):
            p = pose0.compose(cfg.mounts[obs.sensor_id]).translation()
            if self.summed:
                self._take_summed(window, graph, k, t, obs, p, est, var)
                continue
            g = self.manager.associate(p, obs.rssi, est, n, var)
            if g is None:
                if self.manager.is_censored(obs.rssi):  # a non-detection gives no sphere
                    self.counters.n_censored_unassociated += 1
                    continue
                self.manager.pool_add(
                    PoolEntry(k, t, obs.sensor_id, p, obs.rssi, obs.range_m, obs.range_sigma_m)
                )
                continue
            chained = ar1 and not self.manager.is_censored(obs.rssi)
            # each hypothesis weighs the reading at its own estimate (a weight fixed now);
            # the group's chi-square takes the smallest, one sigma for every sibling
            sigmas: dict[int, float | None] = {}
            for j in self.manager.live_in_group(g):
                sigmas[j] = (
                    reading_sigma_db(
                        cfg.rssi,
                        p,
                        est[j][0] if j in est else None,
                        var.get(j, math.inf),
                        obs.still_s,
                    )
                    if het
                    else None
                )
            common = min((x for x in sigmas.values() if x is not None), default=None)
            js = self.manager.record(g, p, obs.rssi, common)
            if paired is not None and q in paired:  # the pair's factors wait for both
                held[q] = (g, js, sigmas)
                continue
            for j in js:
                link = (
                    self._link(j, n0 + q, k, obs.sensor_id, p, obs.rssi, estimate)
                    if chained
                    else None
                )
                self._add_rssi(
                    window, graph, k, j, obs.sensor_id, obs.rssi, link, sigmas[j], obs.still_s
                )

        if held:
            assert paired is not None  # readings are held only of a pair
            self._add_held(window, graph, values, k, usable, paired, held)
        window.flush(graph)  # this step's readings: their pose's factor
        # freeze before spawning: a new landmark's chunk must be the only one this update
        remove = window.freeze(graph, t, estimate, self.pruned)
        spawn = self.manager.try_spawn(n)
        if spawn is not None:
            remove += self._add_spawn(spawn, graph, values, k, t, estimate, window)
            window.flush(graph)  # the new landmarks' young readings

        for j in self.manager.live_landmarks():
            stamps[L(j)] = t
            stamps[A(j)] = t
            if j in self._with_b:
                stamps[B(j)] = t
        if cfg.isam2.estimate_n and (estimate.exists(N_KEY) or values.exists(N_KEY)):
            stamps[N_KEY] = t
        return GraphUpdate(graph, values, stamps, spawn, remove)

    def _add_held(
        self,
        window: ChunkWindow,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        k: int,
        usable: list,
        paired: tuple[int, int],
        held: dict[int, tuple[int, list[int], dict[int, float | None]]],
    ) -> None:
        """The pair's associated detections held back in step (q -> group, hypotheses,
        sigmas): one pair factor per live hypothesis of their group, or, associated with
        different groups (or only one of them associated), each reading on its own."""
        assert self.pair is not None
        q0, q1 = paired
        o0, o1 = usable[q0], usable[q1]
        if not (q0 in held and q1 in held and held[q0][0] == held[q1][0]):
            self.n_pair_unpaired += 1
            for q, (_, js, sigmas) in held.items():
                obs = usable[q]
                for j in js:
                    self._add_rssi(
                        window, graph, k, j, obs.sensor_id, obs.rssi, None, sigmas[j], obs.still_s
                    )
            return
        for j in held[q1][1]:
            self._add_pair(
                window, graph, values, k, j, (o0.sensor_id, o1.sensor_id), o0.rssi, o1.rssi
            )

    def _add_pair(
        self,
        window: ChunkWindow,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        k: int,
        j: int,
        sensors: tuple[int, int],
        z0: float,
        z1: float,
    ) -> None:
        """Landmark j's pair factor of detections z0, z1 [dB] of sensors (in pair.sensors
        order) at step k; B(j) and its prior with its first one."""
        assert self.pair is not None
        keys = (X(k), L(j), A(j)) + self._offset_key(window, graph, values, j)
        mounts = (self.config.mounts[sensors[0]], self.config.mounts[sensors[1]])
        f = rssi_pair_factor(keys, z0, z1, self.pair, mounts)
        window.add(graph, f, PairSlot(k, j, sensors[0], sensors[1], z0, z1, f))
        self.n_pair_factors += 1

    def _add_spawn(
        self,
        spawn: Spawn,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        k: int,
        t: float,
        estimate: gtsam.Values,
        window: ChunkWindow,
    ) -> list[int]:
        """New landmarks with loose priors and the readings that started them: on their poses
        while those are young, else (pose frozen or gone) as chunk rows at their positions."""
        cfg, pri = self.config, self.config.priors
        remove: list[int] = []
        if cfg.isam2.estimate_n and not estimate.exists(N_KEY) and not values.exists(N_KEY):
            n0 = np.array([cfg.rssi.n])
            values.insert(N_KEY, n0)
            self._add(
                window,
                graph,
                gtsam.PriorFactorVector(
                    N_KEY, n0, gtsam.noiseModel.Isotropic.Sigma(1, pri.n_sigma)
                ),
                None,
            )
            if self.record:
                self.recorded_initial.insert(N_KEY, n0)
        for h in spawn.hypotheses:
            values.insert(L(h.j), h.position_m)
            values.insert(A(h.j), np.array([h.source_strength]))
            if self.record:
                self.recorded_initial.insert(L(h.j), h.position_m)
                self.recorded_initial.insert(A(h.j), np.array([h.source_strength]))
            l_prior = gtsam.noiseModel.Isotropic.Sigma(3, pri.landmark_sigma_m)
            a_prior = gtsam.noiseModel.Isotropic.Sigma(1, pri.strength_sigma_db)
            self._add(window, graph, gtsam.PriorFactorPoint3(L(h.j), h.position_m, l_prior), h.j)
            self._add(
                window,
                graph,
                gtsam.PriorFactorVector(A(h.j), np.array([h.source_strength]), a_prior),
                h.j,
            )
            old: list[ChunkRow] = []
            rows: list[ChunkRow] = []
            entries = spawn.entries
            if cfg.rssi.ar1:  # a chain runs in reading order (the pool holds detections only)
                entries = tuple(sorted(entries, key=lambda e: self.clock.n(e.k, e.i)))
            if self.pair is not None:  # the spawn's pairs as pair factors, the rest alone
                pairs, rest = paired_entries(entries, cfg.pair.sensors, self.pair)
                entries = tuple(rest)
                remove += self._add_spawn_pairs(window, graph, values, k, t, estimate, h.j, pairs)
            for e in entries:
                if self.summed:  # the excess, on the new landmark alone
                    if e.k == k or (estimate.exists(X(e.k)) and t - e.t_s < 0.4 * window.lag_s):
                        self._add_summed(window, graph, e.k, (h.j,), e.i, e.rssi, None, None)
                    else:
                        rows.append(ChunkRow(e.position_m, e.rssi))
                    continue
                link = None
                if cfg.rssi.ar1:
                    r_n = self.clock.n(e.k, e.i)
                    link = self._link(h.j, r_n, e.k, e.i, e.position_m, e.rssi, estimate)
                young = e.k == k or (estimate.exists(X(e.k)) and t - e.t_s < 0.4 * window.lag_s)
                if young:
                    self._add_rssi(window, graph, e.k, h.j, e.i, e.rssi, link)
                else:
                    old.append(ChunkRow(e.position_m, e.rssi, link))
                    if self.record:  # the batch graph keeps every reading on its pose
                        self.recorded_factors.append((self.rssi_factor(e.k, h.j, e.i, e.rssi), h.j))
                        self.recorded_readings.append(
                            RecordedReading(e.k, h.j, e.i, e.rssi, cfg.rssi.factor_sigma_db)
                        )
            if old:
                remove += window.extend_chunk(graph, h.j, old)
            if rows:
                remove += window.extend_sum_chunk(graph, (h.j,), rows)
        return remove

    def _add_spawn_pairs(
        self,
        window: ChunkWindow,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        k: int,
        t: float,
        estimate: gtsam.Values,
        j: int,
        pairs: list,
    ) -> list[int]:
        """The pairs among the readings that started landmark j: pair factors on their poses
        while those are young, else rows of its pair chunk at their positions (as
        _add_spawn's single readings); returns the iSAM2 indices the chunk replaces."""
        old = []
        for e0, e1 in pairs:
            young = e0.k == k or (estimate.exists(X(e0.k)) and t - e0.t_s < 0.4 * window.lag_s)
            if young:
                self._add_pair(window, graph, values, e0.k, j, (e0.i, e1.i), e0.rssi, e1.rssi)
            else:
                old.append((np.array([e0.position_m, e1.position_m]), (e0.rssi, e1.rssi)))
        if not old:
            return []
        self._offset_key(window, graph, values, j)
        return window.extend_pair_chunk(graph, j, old)

    def _offset_key(
        self,
        window: ChunkWindow,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        j: int,
    ) -> tuple[int, ...]:
        """(B(j),) with the pair's difference offset, B(j) and its prior added the first time
        (); without an offset."""
        assert self.pair is not None
        sigma = self.pair.noise.difference_offset_sigma_db
        if sigma == 0.0:
            return ()
        if j not in self._with_b:
            self._with_b.add(j)
            values.insert(B(j), np.zeros(1))
            prior = gtsam.PriorFactorVector(
                B(j), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
            )
            self._add(window, graph, prior, j)
        return (B(j),)

    # -- the summed measurement --------------------------------------------------------------
    def _add_summed(
        self,
        window: ChunkWindow,
        graph: gtsam.NonlinearFactorGraph,
        k: int,
        js: tuple[int, ...],
        i: int,
        rssi: float,
        background_db: float | None,
        sigma_db: float | None,
    ) -> None:
        """The summed factor of one reading (sensor i at step k, rssi [dB]) on landmarks js
        with the fixed background [dB] (None: none), weighed with sigma_db [dB] (None:
        rssi.factor_sigma_db)."""
        if window.per_pose:  # in its pose's factor (the next flush)
            window.add_sum_reading(SumReading(k, js, i, rssi, background_db, sigma_db))
            return
        cfg = self.config
        keys = (X(k),) + tuple(key for j in js for key in (L(j), A(j)))
        f = rssi_sum_factor(
            keys, rssi, cfg.rssi, self.noise(sigma_db), cfg.mounts[i], background_db
        )
        window.add(graph, f, None)  # the full smoother: never frozen

    def _take_summed(
        self,
        window: ChunkWindow,
        graph: gtsam.NonlinearFactorGraph,
        k: int,
        t: float,
        obs: Observation,
        p: np.ndarray,
        est: dict[int, tuple[np.ndarray, float]],
        var: Variances,
    ) -> None:
        """One usable observation at sensor position p (3,) [m] under the summed measurement
        (see the module docstring)."""
        cfg, model, mgr = self.config, self.config.rssi, self.manager
        z = obs.rssi
        firsts = [j for j in sorted(mgr.leaders()) if j in est]
        if not firsts:
            far = reading_sigma_db(model, p, None, 0.0) if model.heteroscedastic else None
            self.sum_window.append((p, z, model.factor_sigma_db if far is None else far))
            if mgr.is_censored(z):  # a non-detection gives no sphere
                self.counters.n_censored_unassociated += 1
                return
            mgr.pool_add(PoolEntry(k, t, obs.sensor_id, p, z, obs.range_m, obs.range_sigma_m))
            return
        contribute = cfg.ekf.sum_contribute_db
        Xl = np.array([[*est[j][0], est[j][1]] for j in firsts])
        rd = summed_reading(model, p, Xl, z, contribute)
        touched = [j for j, c in zip(firsts, rd.contributes, strict=True) if c]
        # each mirror sibling: itself under the other groups' first-ranked landmarks, held
        alts: list[tuple[int, SummedReading, float | None]] = []
        for s in mgr.live_landmarks():
            if s in firsts or s not in est:
                continue
            rows = [q for q, j in enumerate(firsts) if mgr.group_of(j) != mgr.group_of(s)]
            Xs = np.vstack([Xl[rows], [[*est[s][0], est[s][1]]]])
            a = summed_reading(model, p, Xs, z, contribute)
            bg = None
            if rows:
                bg = float(model.predict_sum(p[None, :], Xl[rows, :3], Xl[rows, 3])[0][0])
            alts.append((s, a, bg))
        mirrors = [(s, bg) for s, a, bg in alts if a.contributes[-1]]
        sigma: float | None = None
        if model.heteroscedastic:
            sigma = (
                min(
                    reading_sigma_db(model, p, est[j][0], var.get(j, math.inf), obs.still_s)
                    for j in touched + [s for s, _ in mirrors]
                )
                if touched or mirrors
                else reading_sigma_db(model, p, None, 0.0)
            )
        s_f = model.factor_sigma_db if sigma is None else sigma
        self.sum_window.append((p, z, s_f))
        n_sig = cfg.ekf.sum_unexplained_sigma
        if is_unexplained(model, z, rd.r, s_f, n_sig) and all(
            is_unexplained(model, z, a.r, s_f, n_sig) for _, a, _ in alts
        ):
            mgr.pool_add(excess_entry(model, k, t, obs, p, z + rd.r))
            self.n_unexplained += 1
            return
        if not touched and not mirrors:  # a non-detection no landmark comes near explaining
            self.counters.n_censored_unassociated += 1
            return
        groups = {mgr.group_of(j) for j in touched} | {mgr.group_of(s) for s, _ in mirrors}
        for g in sorted(groups):
            mgr.record(g, p, z, sigma)
        if touched:
            self._add_summed(
                window, graph, k, tuple(touched), obs.sensor_id, z, rd.background_db, sigma
            )
        for s, bg in mirrors:
            self._add_summed(window, graph, k, (s,), obs.sensor_id, z, bg, sigma)

    def finish(self, step: Step, estimate: gtsam.Values) -> list[int]:
        """After the smoother took step k's update: mark it done, prune mirror hypotheses the
        data ruled out (returns them)."""
        self.last_k, self.last_t = step.k, step.t_s
        self.counters.n_steps += 1
        pruned = self.manager.prune(self.estimates(estimate), self.n(estimate))
        self.pruned.update(pruned)
        return pruned
