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
sensor position fixed at the pose's estimate (oio_slam.estimation.window); the pose then
leaves with its odometry factors only. window_s = math.inf gives full iSAM2.

The estimator composes the graph construction (oio_slam.estimation.graph.OlfactoryGraph:
association, spawning, factors), that window, the smoother, its rebuild after a GTSAM failure,
and the bank (marginal covariances). Non-detections (config.rssi.censor_db): both factor kinds
give such readings the one-sided residual; unassociated ones are counted, not pooled. With
a heteroscedastic model (config.rssi.sigma_near_db > 0) each reading's factor sigma is fixed
on arrival from the landmark's estimate and the trace of its marginal covariance in the bank
of that moment (computed at most once per step, and not again when the caller already asked
for the bank). With config.rssi.residual_model = "ar1" the graph chains each landmark's
detected readings as an AR(1) residual (prewhitened factors, their chunks likewise; see
oio_slam.estimation.ar1). With config.isam2.measurement = "sum" a reading is the sum in
concentration of the landmarks around it: one factor on its pose and every first-ranked
landmark that contributes, fixed at its arrival, frozen into one chunk per landmark set
(oio_slam.estimation.graph and oio_slam.estimation.window say how); every ekf.sum_scan_every
steps (0: never) without a spawn, the scan of the joint EKF looks for one more source over
the last ekf.sum_window_readings readings (oio_slam.estimation.sum_window: the grid point and
strength that, added to the sum of the first-ranked landmarks, lower the window's chi-square
most, refined with the others held, kept when it pays the penalty), and a source found is
proposed (LandmarkManager.propose) with the refined position and strength as its prior (the
window's readings inform it through that prior only: their factors keep the landmarks they
were given at arrival). The joint EKF's relocation, split, count test and merge are not
done here.
"""

from __future__ import annotations

import logging
import math
import re

import gtsam
import numpy as np

from oio_slam.errors import EstimationError
from oio_slam.estimation.config import EstimatorConfig, Isam2Config
from oio_slam.estimation.graph import OlfactoryGraph
from oio_slam.estimation.landmarks import rank_landmarks
from oio_slam.estimation.proposal import seed_update
from oio_slam.estimation.window import ChunkWindow, Slot
from oio_slam.factors import pose_prior_factor
from oio_slam.factors.keys import (
    N_KEY,  # noqa: F401  (re-exported: the old import path)
    A,
    L,
    X,
    copy_value,
    key_char,
    key_index,
    key_name,
)
from oio_slam.types import Landmark, LandmarkBank, LandmarkProposal, Step

logger = logging.getLogger(__name__)

_BIG_LAG_S = 1e12


def _failing_key(e: RuntimeError) -> str:
    m = re.search(r"near variable (\d+)", str(e))
    return key_name(int(m.group(1))) if m else "unknown key"


def smoother_params(ic: Isam2Config) -> gtsam.ISAM2Params:
    """The ISAM2Params of the online smoother for ic (also what a benchmark's bare iSAM2 runs
    with to be compared on equal settings)."""
    p = gtsam.ISAM2Params()
    # per variable type: poses [rad, m] and landmarks [m] at relinearize_threshold, the
    # source strength (and the pair's difference offset) and n at their own (a 0.01 dB
    # change is noise, and relinearising A relinearises every RSSI and chunk factor of its
    # landmark)
    thr = ic.relinearize_threshold
    tmap = gtsam.ISAM2ThresholdMap()
    tmap.insert(("x", np.full(6, thr)))
    tmap.insert(("l", np.full(3, thr)))
    tmap.insert(("a", np.array([ic.relinearize_strength_db])))
    tmap.insert(("n", np.array([thr])))
    tmap.insert(("b", np.array([ic.relinearize_strength_db])))  # the pair's offset [dB]
    p.setRelinearizeThreshold(tmap)
    p.relinearizeSkip = 1
    # the window removes and adds factors every step: reuse the freed slots, or iSAM2's
    # factor list grows with the trial (null slots that every error evaluation walks)
    p.findUnusedFactorSlots = True
    if ic.optimizer == "dogleg":
        # trust region: on a plume landmark's curved range ridge Gauss-Newton overshoots
        # from side to side (measured: 0.11 m of position and 0.17-0.69 m of sigma swing
        # per step, error steady at 0.1 m); Powell's dogleg steps stay on it (7 mm)
        d = gtsam.ISAM2DoglegParams()
        d.setInitialDelta(ic.dogleg_initial_delta)
        p.setOptimizationParams(d)
    if ic.factorization == "QR":
        p.setFactorization("QR")
    return p


class Isam2Estimator:
    """Online olfactory landmark SLAM on the Estimator protocol.

    record=True keeps every factor and initial value the graph creates (see OlfactoryGraph).
    """

    name = "isam2"

    def __init__(self, config: EstimatorConfig | None = None, record: bool = False) -> None:
        self.config = config if config is not None else EstimatorConfig()
        window_s = self.config.isam2.window_s
        self._lag = window_s if math.isfinite(window_s) else _BIG_LAG_S
        self._smoother = self._new_smoother()
        self.graph = OlfactoryGraph(self.config, record=record)
        self.window = ChunkWindow(self.config, self._lag)
        self._est = gtsam.Values()
        self._bank: LandmarkBank | None = None
        self.n_scan_spawns = 0  # "sum": landmarks the scan started

    # the graph's state, under the names the estimators share
    manager = property(lambda self: self.graph.manager)
    counters = property(lambda self: self.graph.counters)
    record = property(lambda self: self.graph.record)
    recorded_factors = property(lambda self: self.graph.recorded_factors)
    recorded_initial = property(lambda self: self.graph.recorded_initial)
    pruned = property(lambda self: self.graph.pruned)
    n_frozen_poses = property(lambda self: self.window.n_frozen_poses)
    n_unexplained = property(lambda self: self.graph.n_unexplained)

    # -- plumbing --------------------------------------------------------------------------
    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        return gtsam.IncrementalFixedLagSmoother(self._lag, smoother_params(self.config.isam2))

    def _smoother_update(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        stamps: dict[int, float],
        remove: list[int] | None = None,
    ) -> None:
        # gtsam's stub wants a Mapping keyed by SupportsInt, which a dict[int, float] is not
        self._smoother.update(graph, values, stamps, remove or [])  # type: ignore[arg-type]

    # -- protocol --------------------------------------------------------------------------
    def add_step(self, step: Step) -> None:
        """Add step k: odometry factor from k-1 (or a prior at k = 0), RSSI factors for
        associated observations, new landmarks from the pool; one iSAM2 update."""
        if self.config.rssi.heteroscedastic:
            # the per-reading sigmas are fixed at the landmarks' marginals of this moment:
            # the bank's (cached when the caller asked for it after the last step), so the
            # weights do not depend on whether it did
            variances = {lm.j: float(np.trace(lm.covariance_m2)) for lm in self.bank().landmarks}
            up = self.graph.step(step, self._est, self.window, variances)
        else:
            up = self.graph.step(step, self._est, self.window)
        self._update(up.factors, up.values, up.stamps, up.remove)
        self._bank = None
        self.graph.finish(step, self._est)
        self.window.trim(self._est)
        every = self.config.ekf.sum_scan_every
        if self.graph.summed and every > 0 and up.spawned is None and (step.k + 1) % every == 0:
            self._scan()

    def _scan(self) -> None:
        """One more source under the summed measurement (see the module docstring)."""
        cfg, win = self.config, self.graph.sum_window
        est = self.graph.estimates(self._est)
        firsts = [j for j in sorted(self.manager.leaders()) if j in est]
        if not firsts or len(win) < cfg.init.min_observations:
            return
        if len(self.manager.live_landmarks()) >= cfg.init.max_landmarks:
            return
        X = np.array([[*est[j][0], est[j][1]] for j in firsts])
        now = win.chi2(X)
        live = np.array([v[0] for v in est.values()]).reshape(-1, 3)
        add = win.addition(X, live, now, win.grid())
        if add is None:
            return
        x, P, cost = add
        prop = LandmarkProposal(x[:3].copy(), P[:3, :3].copy(), float(x[3]), math.sqrt(P[3, 3]))
        j = self.propose(prop)
        if j is not None:
            logger.info(
                "landmark %d spawned by scan at %s (chi2 %.1f -> %.1f)",
                j,
                np.round(x[:3], 3).tolist(),
                now,
                cost,
            )
            self.n_scan_spawns += 1

    def _update(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        stamps: dict[int, float],
        remove: list[int] | None = None,
    ) -> None:
        pending = self.window.take_pending()
        try:
            self._smoother_update(graph, values, stamps, remove)
            if self.window.active:
                self.window.register(
                    self._smoother.getISAM2Result().getNewFactorsIndices(), pending
                )
            for _ in range(self.config.isam2.extra_updates):  # more steps, no new data
                self._smoother_update(gtsam.NonlinearFactorGraph(), gtsam.Values(), stamps, [])
            self._est = self._smoother.calculateEstimate()
            return
        except RuntimeError as e:
            self.counters.n_failures += 1
            err = EstimationError(
                f"iSAM2 update failed near {_failing_key(e)}: {e}; rebuilding the graph"
            )
            logger.error("%s", err)
            cause = e
        try:
            self._rebuild(values, stamps)
        except RuntimeError as e2:
            raise EstimationError(
                f"iSAM2 could not recover (near {_failing_key(e2)}): {e2}; "
                "check the observations and the landmark priors"
            ) from cause

    def _rebuild(self, new_values: gtsam.Values, stamps: dict[int, float]) -> None:
        """A fresh smoother from the live factors over the live keys, at the last good
        estimate, with weak priors on the new keys and on the carried-over landmarks."""
        cfg, pri = self.config, self.config.priors
        values = gtsam.Values()
        for src in (self._est, new_values):
            for key in src.keys():
                if not values.exists(key):
                    copy_value(src, values, key)
        graph = gtsam.NonlinearFactorGraph()
        carried: list[tuple[gtsam.NonlinearFactor, Slot | None]] = []
        for lf in self.window.live:
            if all(values.exists(key) for key in lf.factor.keys()):
                carried.append((lf.factor, lf.slot))
        weak_pose = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
        # the window's oldest pose carried the marginalised past: anchor it at its estimate
        pose_ks = [key_index(key) for key in values.keys() if key_char(key) == "x"]
        if pose_ks and math.isfinite(cfg.isam2.window_s):
            k0 = min(pose_ks)
            carried.append(
                (
                    pose_prior_factor(
                        X(k0), values.atPose3(X(k0)), pri.rot_sigma_rad, pri.trans_sigma_m
                    ),
                    None,
                )
            )
        for key in values.keys():
            c = key_char(key)
            if c == "x" and new_values.exists(key):
                carried.append((gtsam.PriorFactorPose3(key, values.atPose3(key), weak_pose), None))
            elif c == "l":
                noise = gtsam.noiseModel.Isotropic.Sigma(3, pri.landmark_sigma_m)
                carried.append((gtsam.PriorFactorPoint3(key, values.atPoint3(key), noise), None))
        for f, _ in carried:
            graph.add(f)
        last_t = self.graph.last_t or 0.0
        all_stamps = {
            key: self.window.t_of_k.get(key_index(key), last_t)
            for key in values.keys()
            if key_char(key) == "x"
        }
        all_stamps.update(stamps)
        for key in values.keys():
            all_stamps.setdefault(key, max(all_stamps.values()))
        self._smoother = self._new_smoother()
        # factor indices of the old smoother are void: register the carried-over RSSI and
        # chunk factors under their new indices
        self.window.forget_indices()
        pending = [(pos, slot) for pos, (_, slot) in enumerate(carried) if slot is not None]
        self._smoother_update(graph, values, all_stamps)
        self._est = self._smoother.calculateEstimate()
        if self.window.active:
            self.window.register(self._smoother.getISAM2Result().getNewFactorsIndices(), pending)
        logger.warning(
            "iSAM2 rebuilt over %d variables and %d factors", values.size(), graph.size()
        )

    def propose(self, proposal: LandmarkProposal) -> int | None:
        """Seed a landmark from a proposal (see LandmarkManager.propose): its j, or None."""
        h = self.manager.propose(proposal, self.graph.estimates(self._est))
        if h is not None:
            self._update(*seed_update(self.graph, self.window, self._est, h, proposal))
            self._bank = None
        return None if h is None else h.j

    # -- results ---------------------------------------------------------------------------
    def estimate(self) -> gtsam.Values:
        """The current estimate of the live variables (poses in the window, landmarks, A)."""
        return self._est

    def _marginals(self, js: list[int]) -> dict[int, tuple[np.ndarray, float]]:
        """j -> (position covariance (3, 3) [m^2], strength variance [dB^2]) of landmarks js:
        the blocks of one joint marginal of all their variables (one pass over the Bayes
        tree instead of one per variable), or each variable's own marginal where that fails
        (inf covariance, nan variance where those fail too)."""
        keys = [L(j) for j in js] + [A(j) for j in js]
        try:
            joint = self._smoother.getISAM2().jointMarginalCovariance(gtsam.KeyVector(keys))
            return {
                j: (
                    np.array(joint.at(L(j), L(j))),
                    float(np.asarray(joint.at(A(j), A(j)))[0, 0]),
                )
                for j in js
            }
        except RuntimeError as e:
            logger.warning("joint marginal of the landmarks failed (%s); one by one", e)
        out = {}
        for j in js:
            try:
                cov = np.asarray(self._smoother.marginalCovariance(L(j)))
            except RuntimeError as e:
                logger.warning("marginal covariance of %s failed: %s", key_name(L(j)), e)
                cov = np.full((3, 3), math.inf)
            try:
                var_a = float(np.asarray(self._smoother.marginalCovariance(A(j)))[0, 0])
            except RuntimeError:
                var_a = math.nan
            out[j] = (cov, var_a)
        return out

    def bank(self) -> LandmarkBank:
        if self._bank is not None:
            return self._bank
        lms = []
        js = [j for j in self.manager.live_landmarks() if self._est.exists(L(j))]
        marginals = self._marginals(js) if js else {}
        for j in js:
            cov, var_a = marginals[j]
            lms.append(
                Landmark(
                    j=j,
                    position_m=np.asarray(self._est.atPoint3(L(j))).copy(),
                    covariance_m2=cov,
                    source_strength=float(self._est.atVector(A(j))[0]),
                    n_observations=self.manager.n_observations(j),
                    strength_sigma_db=math.sqrt(var_a) if var_a >= 0.0 else math.nan,
                )
            )
        self._bank = rank_landmarks(self.graph.last_t or 0.0, lms, self.manager.leaders())
        return self._bank
