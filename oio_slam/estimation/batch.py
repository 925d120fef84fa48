"""Batch re-optimisation over a whole trial's graph, standing alone (no online smoother).

The graph is exactly the factors the olfactory graph creates (oio_slam.estimation.graph with
record=True: per-observation RSSI factors on their poses, odometry, priors), minus those of
pruned mirror hypotheses; bank() solves it once from the recorded initial values and reads the
landmark marginals at the optimum. config.batch.engine picks the solver: "gtsam" (the
recorded factors under oio_slam.estimation.lm) or "vectorized" (the same problem as arrays,
oio_slam.estimation.batch_solver; n included when isam2.estimate_n).

config.batch.measurement = "sum" (a trial TOML's ``[estimator.batch] measurement = "sum"``;
the vectorized engine only) re-solves under the summed measurement: each reading is the sum
in concentration of every landmark's contribution (oio_slam.models.rssi.RssiModel
.residual_sum) instead of its associated landmark's alone. The landmark set is the one the
association built (each group's leading hypothesis: its mirror siblings are alternatives, not
further sources, and drop out of the bank), every recorded reading counted once. With
``count = "fixed"`` (the default) it keeps that set; ``count = "bic"`` lets the summed fit
choose how many sources there are (oio_slam.estimation.batch_count.select_count: landmarks
spawned where the readings stay unexplained, pruned or merged where they do not pay, by the
Bayesian information criterion). A spawned landmark gets a fresh index j past every recorded
one and leads its own group in the bank; a pruned or merged one drops out of it. A
standalone run counts from every usable reading it was given (non-detections and readings
no landmark took included: the recording holds only the associated ones); a recording
handed in alone (from_recording) from its recorded readings; with_batch re-solves what an
estimator has seen, those readings kept.

Association, initialisation and pruning need a current estimate at every step. Here it comes
from two cheap recursive estimators instead of iSAM2: a pose filter (odometry prediction,
then the forward-kinematics prior as a measurement, in the Pose3 tangent) gives the latest
fingertip pose, and :class:`LandmarkTracker` the landmark positions, strengths (and n) from
their readings at the filtered sensor positions, linearised incrementally and relinearised
past the smoother's thresholds (config.isam2.relinearize_*), as iSAM2 does. They decide the
association and give the recorded initial values (each pose predicted from the filtered one
before it); the solve then moves every variable to the whole trial's optimum.

A heteroscedastic RSSI model (config.rssi.sigma_near_db > 0): the graph weighs each reading
when it arrives, at the tracker's estimate and position variance; the solve then reweighs
them at its own solution in config.batch.weight_rounds rounds (iteratively reweighted least
squares, both engines alike: oio_slam.estimation.batch_solver.solve), and the landmark
covariances are those at the final weights.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from oio_slam.errors import EstimationError
from oio_slam.estimation.common import InputCounters, observation_problem
from oio_slam.estimation.config import BatchConfig, EstimatorConfig
from oio_slam.estimation.graph import OlfactoryGraph, RecordedReading
from oio_slam.estimation.landmarks import LandmarkManager, rank_landmarks
from oio_slam.estimation.lm import LmResult, levenberg_marquardt
from oio_slam.estimation.window import ChunkWindow
from oio_slam.factors.keys import N_KEY, A, L, X, copy_value, key_char, key_index, key_name
from oio_slam.factors.robust import kernel_weight
from oio_slam.types import Landmark, LandmarkBank, Step

if TYPE_CHECKING:
    from oio_slam.estimation.batch_count import CountSelection
    from oio_slam.estimation.batch_solver import BatchProblem, BatchSolution, BatchSolverConfig

logger = logging.getLogger(__name__)


def landmark_covariances(gfg: gtsam.GaussianFactorGraph, keys: list[int]) -> dict[int, np.ndarray]:
    """Marginal (3, 3) covariances of Point3 keys: eliminate everything else (COLAMD) into
    the joint marginal information of the keys, invert that small matrix. Much cheaper than
    gtsam.Marginals on a 10,000-pose graph (a full Bayes tree); linearise from Python first.
    """
    return marginal_covariances(gfg, keys, [3] * len(keys))


def marginal_covariances(
    gfg: gtsam.GaussianFactorGraph, keys: list[int], dims: list[int]
) -> dict[int, np.ndarray]:
    """Marginal (d, d) covariance of each key (its dimension in ``dims``) from one joint
    marginal of all of them (see :func:`landmark_covariances`)."""
    if not keys:
        return {}
    marginal = gfg.marginal(keys)
    ordering = gtsam.Ordering()
    for key in keys:
        ordering.push_back(key)
    info, _ = marginal.hessian(ordering)
    cov = np.linalg.inv(info)
    out: dict[int, np.ndarray] = {}
    start = 0
    for key, dim in zip(keys, dims, strict=True):
        out[key] = cov[start : start + dim, start : start + dim].copy()
        start += dim
    return out


# -- the running estimate association needs ----------------------------------------------
class PoseFilter:
    """The latest fingertip pose: odometry prediction, then the FK pose prior
    (config.priors.fk_*) as a measurement; covariance (6, 6) in GTSAM's tangent order
    [rotation, translation] [rad^2, m^2]. Without FK priors it dead-reckons, as the graph."""

    def __init__(self, config: EstimatorConfig) -> None:
        pri = config.priors
        self._first = np.diag([pri.rot_sigma_rad**2] * 3 + [pri.trans_sigma_m**2] * 3)
        self._loose = 100.0 * self._first  # the graph's loose prior after bad odometry
        self._fk: np.ndarray | None = None
        if pri.fk_rot_sigma_rad is not None and pri.fk_trans_sigma_m is not None:
            self._fk = np.diag([pri.fk_rot_sigma_rad**2] * 3 + [pri.fk_trans_sigma_m**2] * 3)
        self.pose: gtsam.Pose3 | None = None
        self.cov = self._first

    def update(self, step: Step, predicted: gtsam.Pose3, odometry_used: bool) -> gtsam.Pose3:
        """The pose of step after the graph predicted it (predicted: previous estimate
        composed with the odometry, or the FK pose when there is none or it was dropped)."""
        if self.pose is None:
            self.pose, self.cov = predicted, self._first
            return predicted
        if odometry_used:
            assert step.odometry is not None  # odometry_used says it was there and valid
            ad = step.odometry.ee0_T_ee1.inverse().AdjointMap()
            cov = ad @ self.cov @ ad.T + np.asarray(step.odometry.covariance)
        else:
            cov = self._loose
        pose = predicted
        if self._fk is not None:
            nu = pose.localCoordinates(step.world_T_ee)
            gain = cov @ np.linalg.inv(cov + self._fk)
            pose = pose.retract(gain @ nu)
            cov = (np.eye(6) - gain) @ cov
            cov = 0.5 * (cov + cov.T)
        self.pose, self.cov = pose, cov
        return pose


@dataclass(slots=True)
class _Track:
    """One landmark's readings and linearisation: sensor positions (M, 3) [m], readings (M,)
    [dB], the linearisation point x0 = [position (3), strength] and the normal equations of
    its readings there (h (4, 4), hn (4,), hnn: the n coupling; g (4,), gn), its prior."""

    positions: list[np.ndarray] = field(default_factory=list)
    z: list[float] = field(default_factory=list)
    sigmas: list[float] = field(default_factory=list)  # factor sigma of each reading [dB]
    x0: np.ndarray = field(default_factory=lambda: np.zeros(4))
    h: np.ndarray = field(default_factory=lambda: np.zeros((4, 4)))
    hn: np.ndarray = field(default_factory=lambda: np.zeros(4))
    hnn: float = 0.0
    g: np.ndarray = field(default_factory=lambda: np.zeros(4))
    gn: float = 0.0
    n_linearized: int = 0  # readings in h, g
    prior_mean: np.ndarray = field(default_factory=lambda: np.zeros(4))
    prior_w: np.ndarray = field(default_factory=lambda: np.zeros(4))


class LandmarkTracker:
    """Landmark positions and strengths (and the shared n) from their RSSI readings at known
    sensor positions, updated every step: the readings' robust normal equations at a
    linearisation point, one Gauss-Newton solve per update, and a relinearisation of a
    landmark (all of them when n moves) once its solution leaves config.isam2's thresholds.
    The rows are the chunk factor's (oio_slam.factors.rssi_batch_factor)."""

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.tracks: dict[int, _Track] = {}
        self.x: dict[int, np.ndarray] = {}  # j -> [position (3), strength] estimate
        # j -> trace of its position covariance [m^2] at the last solve (a heteroscedastic
        # model's per-reading sigma needs it; empty otherwise)
        self.var: dict[int, float] = {}
        self.estimate_n = config.isam2.estimate_n
        self.n = config.rssi.n
        self.n0 = config.rssi.n  # linearisation point of n
        self._n_prior = (config.rssi.n, 1.0 / config.priors.n_sigma**2)

    def spawn(self, j: int, position_m: np.ndarray, strength_db: float) -> None:
        pri = self.config.priors
        x = np.append(np.asarray(position_m, dtype=np.float64), strength_db)
        w = np.array([1.0 / pri.landmark_sigma_m**2] * 3 + [1.0 / pri.strength_sigma_db**2])
        self.tracks[j] = _Track(x0=x.copy(), prior_mean=x.copy(), prior_w=w)
        self.x[j] = x

    def remove(self, j: int) -> None:
        self.tracks.pop(j, None)
        self.x.pop(j, None)
        self.var.pop(j, None)

    def add(
        self, j: int, position_m: np.ndarray, rssi: float, sigma_db: float | None = None
    ) -> None:
        """Landmark j's reading rssi [dB] at sensor position (3,) [m] with factor sigma
        sigma_db [dB] (None: rssi.factor_sigma_db)."""
        tr = self.tracks[j]
        tr.positions.append(np.asarray(position_m, dtype=np.float64))
        tr.z.append(float(rssi))
        tr.sigmas.append(self.config.rssi.factor_sigma_db if sigma_db is None else sigma_db)

    def _rows(
        self, tr: _Track, start: int
    ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, float]:
        """Normal-equation terms of readings start.. of tr at its linearisation point."""
        cfg, model = self.config, self.config.rssi
        p = np.array(tr.positions[start:])
        z = np.array(tr.z[start:])
        diff = tr.x0[:3] - p
        d_sq = np.einsum("ra,ra->r", diff, diff)
        n = self.n0 if self.estimate_n else None
        pred = model.predict_sq(d_sq, tr.x0[3], n=n)
        r, dr = model.residual(pred, z)
        sigma = np.array(tr.sigmas[start:]) if model.heteroscedastic else model.factor_sigma_db
        e = np.asarray(r, dtype=np.float64) / sigma
        w = kernel_weight(e, cfg.robust.kernel, cfg.robust_factor_k)
        c = np.asarray(dr, dtype=np.float64) / sigma
        jac = np.concatenate([model.gradient(diff, n=n), np.ones((len(z), 1))], axis=1)
        jac *= c[:, None]
        jn = c * (-10.0 * model.log10_d_eff_sq(d_sq))
        wj = w[:, None] * jac
        return (
            wj.T @ jac,
            wj.T @ jn,
            float(np.sum(w * jn * jn)),
            wj.T @ e,
            float(np.sum(w * jn * e)),
        )

    def _linearize(self, tr: _Track, full: bool) -> None:
        if full:
            tr.h[:], tr.hn[:], tr.g[:] = 0.0, 0.0, 0.0
            tr.hnn = tr.gn = 0.0
            tr.n_linearized = 0
        if tr.n_linearized == len(tr.z):
            return
        h, hn, hnn, g, gn = self._rows(tr, tr.n_linearized)
        tr.h += h
        tr.hn += hn
        tr.hnn = tr.hnn + hnn
        tr.g += g
        tr.gn = tr.gn + gn
        tr.n_linearized = len(tr.z)

    def _solve(self) -> tuple[dict[int, np.ndarray], float]:
        """The Gauss-Newton solution at the current linearisation points."""
        js = list(self.tracks)
        dim = 4 * len(js) + int(self.estimate_n)
        H = np.zeros((dim, dim))
        g = np.zeros(dim)
        for q, j in enumerate(js):
            tr = self.tracks[j]
            s = slice(4 * q, 4 * q + 4)
            H[s, s] = tr.h + np.diag(tr.prior_w)
            g[s] = tr.g + tr.prior_w * (tr.x0 - tr.prior_mean)
            if self.estimate_n:
                H[s, -1] = H[-1, s] = tr.hn
                H[-1, -1] += tr.hnn
                g[-1] += tr.gn
        if self.estimate_n:
            mean, w = self._n_prior
            H[-1, -1] += w
            g[-1] += w * (self.n0 - mean)
        try:
            delta = -np.linalg.solve(H, g)
            if self.config.rssi.heteroscedastic:
                cov = np.linalg.inv(H)
                self.var = {
                    j: float(np.trace(cov[4 * q : 4 * q + 3, 4 * q : 4 * q + 3]))
                    for q, j in enumerate(js)
                }
        except np.linalg.LinAlgError:
            logger.debug("landmark tracker: singular system; estimates kept")
            return dict(self.x), self.n
        x = {j: self.tracks[j].x0 + delta[4 * q : 4 * q + 4] for q, j in enumerate(js)}
        return x, (self.n0 + float(delta[-1]) if self.estimate_n else self.n)

    def update(self) -> None:
        """Fold in the readings added since the last update and solve once. As iSAM2: first
        relinearise the landmarks whose last solution left the thresholds
        (config.isam2.relinearize_*; every one when n did), then add the new readings at
        the linearisation points, then one Gauss-Newton solve."""
        if not self.tracks:
            return
        ic = self.config.isam2
        relin_n = self.estimate_n and abs(self.n - self.n0) > ic.relinearize_threshold
        if relin_n:
            self.n0 = self.n
        for j, tr in self.tracks.items():
            xj = self.x[j]
            if (
                relin_n
                or np.max(np.abs(xj[:3] - tr.x0[:3])) > ic.relinearize_threshold
                or abs(xj[3] - tr.x0[3]) > ic.relinearize_strength_db
            ):
                tr.x0 = xj.copy()
                self._linearize(tr, full=True)
            else:
                self._linearize(tr, full=False)
        self.x, self.n = self._solve()


# -- the estimator -------------------------------------------------------------------------
class BatchEstimator:
    """Whole-trial re-optimisation on the Estimator protocol; solves lazily when bank() is
    asked."""

    name = "batch"

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config if config is not None else EstimatorConfig()
        self._graph = OlfactoryGraph(self.config, record=True)
        # no smoother: the window never freezes (every reading stays on its pose)
        still = dataclasses.replace(
            self.config, isam2=dataclasses.replace(self.config.isam2, window_s=math.inf)
        )
        self._window = ChunkWindow(still, math.inf)
        self._poses = PoseFilter(self.config)
        self._tracker = LandmarkTracker(self.config)
        self._est = gtsam.Values()  # latest pose, every pose so far, landmarks, A, n
        self._standalone = True
        self._bank: LandmarkBank | None = None
        self.result: LmResult | None = None
        self._covs: dict[int, np.ndarray] = {}  # landmark j -> (3, 3) [m^2], vectorized engine
        self._strength_sigmas: dict[int, float] = {}  # landmark j -> [dB], vectorized engine
        # count = "bic": the landmarks the count kept or spawned (j -> readings nearest it);
        # None: the recorded set (count = "fixed")
        self._counted: dict[int, int] | None = None
        # every usable reading of the steps this estimator was given (standalone only): the
        # readings count = "bic" explains, associated or not, detections or not
        self._observed: list[RecordedReading] = []
        self.count_selection: CountSelection | None = None  # the last one (count = "bic")
        # the gtsam engine's reading sigmas after its reweighting rounds (None: as recorded)
        self._sigmas: list[float] | None = None

    @classmethod
    def from_recording(
        cls, graph: OlfactoryGraph, batch: BatchConfig | None = None
    ) -> BatchEstimator:
        """Re-optimise what a recording OlfactoryGraph (record=True, e.g. an online
        estimator's) has seen; batch: the re-optimisation's settings (None: the graph's)."""
        if not graph.record:
            raise EstimationError("batch: the graph was not recording; use record=True")
        cfg = graph.config if batch is None else dataclasses.replace(graph.config, batch=batch)
        b = cls(cfg)
        b._graph = graph
        b._standalone = False
        return b

    def with_batch(self, batch: BatchConfig) -> BatchEstimator:
        """What this estimator has seen (its recording and, standalone, every usable
        reading), to re-solve with other batch settings."""
        b = BatchEstimator.from_recording(self._graph, batch)
        b._observed = list(self._observed)
        return b

    @classmethod
    def from_online(cls, online, batch: BatchConfig | None = None) -> BatchEstimator:
        """Re-optimise what an online estimator built with record=True has seen."""
        if not online.record:
            raise EstimationError("batch: the online estimator was not recording; use record=True")
        return cls.from_recording(online.graph, batch)

    @property
    def recording(self) -> OlfactoryGraph:
        """The recording graph: factors, initial values, readings, pruned hypotheses."""
        return self._graph

    @property
    def manager(self) -> LandmarkManager:
        return self._graph.manager

    @property
    def counters(self) -> InputCounters:
        return self._graph.counters

    def estimate(self) -> gtsam.Values:
        """The running estimate association uses (filtered poses, tracked landmarks); the
        optimum is result.values once bank() ran."""
        return self._est

    def add_step(self, step: Step) -> None:
        if not self._standalone:
            raise EstimationError(
                "batch: this estimator re-solves a recording; add steps to its source"
            )
        g = self._graph
        n_bad = g.counters.n_bad_odometry
        n_rec = len(g.recorded_readings)
        n_sensors = len(self.config.mounts)
        self._observed.extend(
            RecordedReading(
                step.k, -1, o.sensor_id, o.rssi, self.config.rssi.factor_sigma_db, o.still_s
            )
            for o in step.observations
            if o.warm and observation_problem(o, n_sensors) is None
        )
        up = g.step(step, self._est, self._window, self._tracker.var)
        self._window.take_pending()
        used = (
            step.odometry is not None
            and g.counters.n_bad_odometry == n_bad
            and g.last_k is not None
        )
        pose = self._poses.update(step, up.values.atPose3(X(step.k)), used)
        self._est.insert(X(step.k), pose)
        if up.spawned is not None:
            for h in up.spawned.hypotheses:
                self._tracker.spawn(h.j, h.position_m, h.source_strength)
        mounts = self.config.mounts
        for r in g.recorded_readings[n_rec:]:
            p = self._est.atPose3(X(r.k)).compose(mounts[r.i]).translation()
            self._tracker.add(r.j, p, r.rssi, r.sigma_db)
        self._tracker.update()
        for j, x in self._tracker.x.items():
            for key, v in ((L(j), x[:3]), (A(j), x[3:])):
                if self._est.exists(key):
                    self._est.update(key, v)
                else:
                    self._est.insert(key, v)
        if self.config.isam2.estimate_n and self._tracker.tracks:
            nv = np.array([self._tracker.n])
            if self._est.exists(N_KEY):
                self._est.update(N_KEY, nv)
            else:
                self._est.insert(N_KEY, nv)
        for j in g.finish(step, self._est):
            self._tracker.remove(j)
        self._bank = None
        self.result = None

    def graph(
        self, sigmas: list[float] | None = None
    ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The whole trial's graph and initial values (recorded initial guesses). sigmas:
        one factor sigma [dB] per recorded reading (recording order) for its RSSI factor
        (None: the reweighted sigmas of the last optimize(), else those fixed on arrival)."""
        pruned = self._graph.pruned
        sigmas = self._sigmas if sigmas is None else sigmas
        readings = self._graph.recorded_readings
        g = gtsam.NonlinearFactorGraph()
        q = 0  # the recorded reading behind the next RSSI factor
        for f, j in self._graph.recorded_factors:
            if sigmas is not None and isinstance(f, gtsam.CustomFactor):
                r = readings[q]
                q += 1
                if j is not None and j in pruned:
                    continue
                f = self._graph.rssi_factor(r.k, r.j, r.i, r.rssi, sigmas[q - 1])
            if j is None or j not in pruned:
                g.add(f)
        init = gtsam.Values()
        rec = self._graph.recorded_initial
        for key in rec.keys():  # noqa: SIM118 - gtsam.Values
            if key_char(key) in "la" and key_index(key) in pruned:
                continue
            copy_value(rec, init, key)
        return g, init

    @property
    def engine(self) -> str:
        """The solver that runs: config.batch.engine."""
        return self.config.batch.engine

    def optimize(self) -> LmResult:
        if self._graph.counters.n_steps == 0:
            raise EstimationError("batch: no steps added yet; add steps before asking for a bank")
        if self.engine == "vectorized":
            return self._optimize_vectorized()
        self._sigmas = None
        g, init = self.graph()
        its = self.config.batch.max_iterations
        self.result = levenberg_marquardt(g, init, max_iterations=its)
        if self.config.rssi.heteroscedastic:
            self.result = self._reweighted(self.result, its)
        return self.result

    def _reweighted(self, result: LmResult, its: int) -> LmResult:
        """The gtsam engine's reweighting rounds (config.batch.weight_rounds solves in all):
        each reading's sigma re-evaluated at the last solution (its sensor-landmark distance,
        the trace of the landmark's marginal covariance, rounded as the online graph rounds),
        then Levenberg-Marquardt again from that solution; stops when no sigma changes."""
        from oio_slam.estimation.common import reading_sigmas_db

        model, mounts = self.config.rssi, self.config.mounts
        readings = self._graph.recorded_readings
        sigmas = [r.sigma_db for r in readings]
        for _ in range(self.config.batch.weight_rounds - 1):
            v = result.values
            g, _ = self.graph(sigmas)
            keys = [L(j) for j in self._graph.manager.live_landmarks() if v.exists(L(j))]
            try:
                covs = landmark_covariances(g.linearize(v), keys)
            except (RuntimeError, np.linalg.LinAlgError) as e:
                logger.warning("batch reweighting: marginals failed (%s); weights kept", e)
                break
            d = np.zeros(len(readings))
            var = np.full(len(readings), np.inf)
            for q, r in enumerate(readings):
                if not v.exists(L(r.j)):
                    continue  # a pruned hypothesis: its factors are not in the graph
                p = v.atPose3(X(r.k)).compose(mounts[r.i]).translation()
                d[q] = float(np.linalg.norm(p - v.atPoint3(L(r.j))))
                c = covs.get(L(r.j))
                if c is not None and np.all(np.isfinite(c)):
                    var[q] = float(np.trace(c))
            still = np.array([r.still_s for r in readings], dtype=np.float64)
            new = [float(x) for x in reading_sigmas_db(model, d, var, still)]
            if new == sigmas:
                break
            sigmas = new
            g, _ = self.graph(sigmas)
            result = levenberg_marquardt(g, v, max_iterations=its)
        self._sigmas = sigmas
        return result

    def _optimize_vectorized(self) -> LmResult:
        """The optimum by oio_slam.estimation.batch_solver; its marginals kept for bank()."""
        from oio_slam.estimation.batch_solver import (
            BatchSolverConfig,
            problem_from_recording,
            solve,
        )

        b = self.config.batch
        prob = problem_from_recording(self._graph, b.measurement)
        solver = BatchSolverConfig(
            max_iterations=b.max_iterations,
            weight_rounds=b.weight_rounds,
            measurement=b.measurement,
        )
        self._counted = None
        if b.count == "bic" and len(prob.landmarks_m):  # no landmark: no reading to count
            prob, sol = self._select_count(prob, solver)
        else:
            sol = solve(prob, solver)
        values = gtsam.Values()
        assert prob.pose_ids is not None and prob.landmark_ids is not None  # set on construction
        for k, m in zip(prob.pose_ids.tolist(), sol.world_T_ee, strict=True):
            values.insert(X(k), gtsam.Pose3(m))
        ids = prob.landmark_ids.tolist()
        for q, j in enumerate(ids):
            values.insert(L(j), sol.landmarks_m[q])
            values.insert(A(j), np.array([sol.strengths_db[q]]))
        if sol.path_loss_n is not None:
            values.insert(N_KEY, np.array([sol.path_loss_n]))
        self._covs = {j: sol.landmark_covariances_m2[q] for q, j in enumerate(ids)}
        self._strength_sigmas = {j: float(sol.strength_sigmas_db[q]) for q, j in enumerate(ids)}
        self.result = LmResult(
            values, sol.iterations, sol.error_initial, sol.error_final, sol.converged
        )
        return self.result

    def _select_count(
        self, prob: BatchProblem, solver: BatchSolverConfig
    ) -> tuple[BatchProblem, BatchSolution]:
        """(the chosen count's problem, with the caller's landmark indices, and its
        solution): oio_slam.estimation.batch_count.select_count from the recording's summed
        problem; kept landmarks keep their index j, spawned ones get new ones."""
        from oio_slam.estimation.batch_count import CountConfig, select_count
        from oio_slam.estimation.batch_solver import sensor_positions

        b, pri = self.config.batch, self.config.priors
        prob = self._every_reading(prob)
        cfg = CountConfig(
            max_sources=b.count_max_sources,
            penalty=b.count_penalty,
            position_sigma_m=pri.landmark_sigma_m,
            strength_sigma_db=pri.strength_sigma_db,
        )
        sel = select_count(prob, solver, cfg)
        self.count_selection = sel
        assert prob.landmark_ids is not None  # set on construction
        recorded = [
            key_index(key)
            for key in self._graph.recorded_initial.keys()  # noqa: SIM118 - gtsam.Values
            if key_char(key) == "l"
        ]
        fresh = max(recorded, default=-1) + 1
        ids = []
        for o in sel.best.origin:
            if o >= 0:
                ids.append(int(prob.landmark_ids[o]))
            else:
                ids.append(fresh)
                fresh += 1
        sol = sel.best.solution
        chosen = dataclasses.replace(sel.best.problem, landmark_ids=np.array(ids, dtype=np.int64))
        sensors = sensor_positions(chosen, sol.world_T_ee)
        off = sensors[:, None, :] - sol.landmarks_m[None, :, :]
        nearest = np.argmin(np.einsum("rjk,rjk->rj", off, off), axis=1)
        counts = np.bincount(nearest, minlength=len(ids))
        self._counted = {j: int(c) for j, c in zip(ids, counts, strict=True)}
        return chosen, sol

    def _every_reading(self, prob: BatchProblem) -> BatchProblem:
        """prob with every usable reading of the trial (standalone: what add_step saw,
        non-detections and readings no landmark took included; each reading's sigma the
        recorded one where it has one, else rssi.factor_sigma_db); a re-solved recording
        keeps its recorded readings."""
        if not self._observed:
            return prob
        from oio_slam.estimation.batch_count import with_landmarks
        from oio_slam.estimation.batch_solver import RssiReadings

        assert prob.pose_ids is not None  # set on construction
        kpos = {int(k): q for q, k in enumerate(prob.pose_ids.tolist())}
        obs = [r for r in self._observed if r.k in kpos]
        sig = {(r.k, r.i): r.sigma_db for r in self._graph.recorded_readings}
        readings = RssiReadings(
            np.array([kpos[r.k] for r in obs], dtype=np.int64),
            np.zeros(len(obs), dtype=np.int64),
            np.array([r.i for r in obs], dtype=np.int64),
            np.array([r.rssi for r in obs], dtype=np.float64),
            np.array([r.still_s for r in obs], dtype=np.float64),
        )
        sigmas = None
        if self.config.rssi.heteroscedastic:
            sigmas = np.array([sig.get((r.k, r.i), r.sigma_db) for r in obs], dtype=np.float64)
        logger.debug(
            "batch count: %d readings (%d recorded with a landmark)",
            len(obs),
            len(prob.readings.z_db),
        )
        full = dataclasses.replace(prob, readings=readings, reading_sigma_db=sigmas)
        full = with_landmarks(full, full.landmarks_m, full.strengths_db, full.landmark_priors)
        return dataclasses.replace(full, landmark_ids=prob.landmark_ids)

    def bank(self) -> LandmarkBank:
        if self._bank is not None:
            return self._bank
        if self._graph.counters.n_steps == 0:
            return LandmarkBank(t_s=0.0)
        res = self.result if self.result is not None else self.optimize()
        counted = self._counted if self.engine == "vectorized" else None
        if counted is not None:
            live = list(counted)
        else:
            live = [j for j in self._graph.manager.live_landmarks() if res.values.exists(L(j))]
        covs: dict[int, np.ndarray] = {}
        strength_sigmas: dict[int, float] = {}
        if self.engine == "vectorized":
            covs = {j: self._covs[j] for j in live if j in self._covs}
            strength_sigmas = {j: self._strength_sigmas[j] for j in live if j in self._covs}
        else:
            g, _ = self.graph()
            try:
                keys = [key for j in live for key in (L(j), A(j))]
                m = marginal_covariances(g.linearize(res.values), keys, [3, 1] * len(live))
                covs = {j: m[L(j)] for j in live}
                strength_sigmas = {j: math.sqrt(max(float(m[A(j)][0, 0]), 0.0)) for j in live}
            except (RuntimeError, np.linalg.LinAlgError) as e:
                logger.warning("batch marginals failed (%s); covariances set to inf", e)
        lms = [
            Landmark(
                j=j,
                position_m=np.asarray(res.values.atPoint3(L(j))).copy(),
                covariance_m2=covs.get(j, np.full((3, 3), math.inf)),
                source_strength=float(res.values.atVector(A(j))[0]),
                strength_sigma_db=strength_sigmas.get(j, math.nan),
                n_observations=(
                    self._graph.manager.n_observations(j) if counted is None else counted[j]
                ),
            )
            for j in live
        ]
        t = self._graph.last_t or 0.0
        logger.debug("batch: %d landmarks %s", len(lms), [key_name(L(j)) for j in live])
        leaders = self._graph.manager.leaders() if counted is None else set(counted)
        self._bank = rank_landmarks(t, lms, leaders)
        return self._bank
