"""Batch re-optimisation over a whole trial's graph.

The graph is exactly the factors the olfactory graph created (oio_slam.estimation.graph with
record=True: per-observation RSSI factors on their poses, odometry, priors), minus those of
pruned mirror hypotheses; bank() solves it from the recorded initial values and reads the
landmark marginals at the optimum. config.batch.engine picks the solver: "gtsam" (the
recorded factors under oio_slam.estimation.lm) or "vectorized" (the same problem as arrays,
oio_slam.estimation.batch_solver). Association, initialisation and pruning
need a current estimate at every step: they run on an online iSAM2 estimator that owns the
recording graph (the batch estimator reads only the graph's public record).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import gtsam
import numpy as np

from oio_slam.errors import EstimationError
from oio_slam.estimation.common import InputCounters
from oio_slam.estimation.config import BatchConfig, EstimatorConfig
from oio_slam.estimation.graph import OlfactoryGraph
from oio_slam.estimation.isam2 import Isam2Estimator
from oio_slam.estimation.landmarks import rank_landmarks
from oio_slam.estimation.lm import LmResult, levenberg_marquardt
from oio_slam.factors.keys import A, L, X, copy_value, key_char, key_index, key_name
from oio_slam.types import Landmark, LandmarkBank, Step

logger = logging.getLogger(__name__)


def landmark_covariances(gfg: gtsam.GaussianFactorGraph, keys: list[int]) -> dict[int, np.ndarray]:
    """Marginal (3, 3) covariances of Point3 keys: eliminate everything else (COLAMD) into
    the joint marginal information of the keys, invert that small matrix. Much cheaper than
    gtsam.Marginals on a 10,000-pose graph (a full Bayes tree); linearise from Python first.
    """
    if not keys:
        return {}
    marginal = gfg.marginal(keys)
    ordering = gtsam.Ordering()
    for key in keys:
        ordering.push_back(key)
    info, _ = marginal.hessian(ordering)
    cov = np.linalg.inv(info)
    return {key: cov[3 * i : 3 * i + 3, 3 * i : 3 * i + 3].copy() for i, key in enumerate(keys)}


class BatchEstimator:
    """Whole-trial re-optimisation on the Estimator protocol; solves lazily when bank() is
    asked."""

    name = "batch"

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config if config is not None else EstimatorConfig()
        self._online = Isam2Estimator(self.config, record=True)
        self._bank: LandmarkBank | None = None
        self.result: LmResult | None = None
        self._covs: dict[int, np.ndarray] = {}  # landmark j -> (3, 3) [m^2], vectorized engine

    @classmethod
    def from_online(
        cls, online: Isam2Estimator, batch: BatchConfig | None = None
    ) -> BatchEstimator:
        """Re-optimise what an online estimator built with record=True has seen; batch: the
        re-optimisation's settings (None: those of online.config)."""
        if not online.record:
            raise EstimationError("batch: the online estimator was not recording; use record=True")
        cfg = online.config if batch is None else dataclasses.replace(online.config, batch=batch)
        b = cls(cfg)
        b._online = online
        return b

    @property
    def online(self) -> Isam2Estimator:
        """The recording online estimator that association, initialisation and pruning run
        on (BatchEstimator.from_online(b.online) re-solves the same recording)."""
        return self._online

    @property
    def recording(self) -> OlfactoryGraph:
        """The recording graph: factors, initial values, readings, pruned hypotheses."""
        return self._online.graph

    @property
    def _graph(self) -> OlfactoryGraph:
        return self._online.graph

    @property
    def counters(self) -> InputCounters:
        return self._graph.counters

    def add_step(self, step: Step) -> None:
        self._online.add_step(step)
        self._bank = None
        self.result = None

    def graph(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The whole trial's graph and initial values (recorded initial guesses)."""
        pruned = self._graph.pruned
        g = gtsam.NonlinearFactorGraph()
        for f, j in self._graph.recorded_factors:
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
        """The solver that runs: config.batch.engine, "gtsam" whenever n is estimated."""
        if self.config.isam2.estimate_n:
            return "gtsam"
        return self.config.batch.engine

    def optimize(self) -> LmResult:
        if self._graph.counters.n_steps == 0:
            raise EstimationError("batch: no steps added yet; add steps before asking for a bank")
        if self.engine == "vectorized":
            return self._optimize_vectorized()
        g, init = self.graph()
        self.result = levenberg_marquardt(g, init, max_iterations=self.config.batch.max_iterations)
        return self.result

    def _optimize_vectorized(self) -> LmResult:
        """The optimum by oio_slam.estimation.batch_solver; its marginals kept for bank()."""
        from oio_slam.estimation.batch_solver import (
            BatchSolverConfig,
            problem_from_recording,
            solve,
        )

        prob = problem_from_recording(self._graph)
        sol = solve(prob, BatchSolverConfig(max_iterations=self.config.batch.max_iterations))
        values = gtsam.Values()
        assert prob.pose_ids is not None and prob.landmark_ids is not None  # set on construction
        for k, m in zip(prob.pose_ids.tolist(), sol.world_T_ee, strict=True):
            values.insert(X(k), gtsam.Pose3(m))
        ids = prob.landmark_ids.tolist()
        for q, j in enumerate(ids):
            values.insert(L(j), sol.landmarks_m[q])
            values.insert(A(j), np.array([sol.strengths_db[q]]))
        self._covs = {j: sol.landmark_covariances_m2[q] for q, j in enumerate(ids)}
        self.result = LmResult(
            values, sol.iterations, sol.error_initial, sol.error_final, sol.converged
        )
        return self.result

    def bank(self) -> LandmarkBank:
        if self._bank is not None:
            return self._bank
        if self._graph.counters.n_steps == 0:
            return LandmarkBank(t_s=0.0)
        res = self.result if self.result is not None else self.optimize()
        live = [j for j in self._graph.manager.live_landmarks() if res.values.exists(L(j))]
        covs: dict[int, np.ndarray] = {}
        if self.engine == "vectorized":
            covs = {j: self._covs[j] for j in live if j in self._covs}
        else:
            g, _ = self.graph()
            try:
                covs = landmark_covariances(g.linearize(res.values), [L(j) for j in live])
                covs = {j: covs[L(j)] for j in live}
            except (RuntimeError, np.linalg.LinAlgError) as e:
                logger.warning("batch marginals failed (%s); covariances set to inf", e)
        lms = [
            Landmark(
                j=j,
                position_m=np.asarray(res.values.atPoint3(L(j))).copy(),
                covariance_m2=covs.get(j, np.full((3, 3), math.inf)),
                source_strength=float(res.values.atVector(A(j))[0]),
                n_observations=self._graph.manager.n_observations(j),
            )
            for j in live
        ]
        t = self._graph.last_t or 0.0
        logger.debug("batch: %d landmarks %s", len(lms), [key_name(L(j)) for j in live])
        self._bank = rank_landmarks(t, lms, self._graph.manager.leaders())
        return self._bank
