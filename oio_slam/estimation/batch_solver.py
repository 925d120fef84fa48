"""Whole-trial batch re-optimisation with the RSSI readings linearised in one numpy pass.

The problem is the one BatchEstimator solves (fingertip poses with absolute priors and
odometry, landmark positions and source strengths with loose priors, one RSSI reading per
(pose, landmark, sensor)), held as plain arrays in a BatchProblem. Why not Python factors:
a gtsam.CustomFactor costs tens of microseconds per linearisation, and inside GTSAM's own
optimisers each call copies the whole Values (O(N) per factor, O(N^2) per iteration).

Each iteration of solve():
1. all R readings at once: sensor positions, ranges, the RSSI model's predict, slope and
   residual (oio_slam.models.rssi.RssiModel: its methods only, the formula lives there),
   robust (IRLS) weights as GTSAM's Robust noise model applies them, and the Jacobian rows
   w.r.t. the pose tangent (GTSAM's Pose3 order [rotation, translation],
   world_T_ee * Exp(xi)), the landmark position and the source strength;
2. the rows become gtsam.JacobianFactors, one per landmark and run of at most two
   consecutive poses (keys X(k), X(k+1), M(j); M(j) = [position (3), strength (1)], the
   landmark's position and strength in one 4-vector, a vector space like Point3 x Vector1);
   pose priors and odometry stay compiled factors (PriorFactorPose3, BetweenFactorPose3)
   linearised by GTSAM;
3. multifrontal Cholesky with the poses in time order and the landmarks last, then Powell's
   dogleg step (Gauss-Newton step and Cauchy point from the same Bayes tree: a rejected step
   shrinks the trust region without a new factorisation); poses retract via Values.retract.

Landmark covariances: the marginal of M(j) in the Bayes tree of the system linearised at the
optimum (the factorisation a next step would start from; the robust weights there matter);
the landmarks are eliminated last, so they sit in the root clique: no second solve.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from oio_slam.errors import ConfigError, EstimationError, MeasurementError
from oio_slam.factors.keys import A, L, X, key_char, key_index
from oio_slam.factors.noise import ROBUST_KERNELS
from oio_slam.factors.robust import kernel_loss, kernel_weight
from oio_slam.models.rssi import RssiModel

if TYPE_CHECKING:
    from oio_slam.estimation.graph import OlfactoryGraph

logger = logging.getLogger(__name__)


def _pose_matrices(poses, name: str) -> np.ndarray:
    """(N, 4, 4) float64 from a sequence of gtsam.Pose3 or an (N, 4, 4) array."""
    if isinstance(poses, np.ndarray):
        out = np.array(poses, dtype=np.float64)
    else:
        out = np.array(
            [p.matrix() if isinstance(p, gtsam.Pose3) else np.asarray(p) for p in poses],
            dtype=np.float64,
        )
    if out.ndim != 3 or out.shape[1:] != (4, 4):
        raise MeasurementError(f"{name} must be Pose3s or an (N, 4, 4) array, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise MeasurementError(f"{name} contains NaN/inf; drop those poses")
    return out


def _array(value, shape: tuple[int | None, ...], name: str, dtype=np.float64) -> np.ndarray:
    a = np.array(value, dtype=dtype)
    if a.ndim != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, a.shape, strict=True)
    ):
        raise MeasurementError(f"{name} must have shape {shape}, got {a.shape}")
    if dtype is np.float64 and not np.all(np.isfinite(a) | (a == math.inf)):
        raise MeasurementError(f"{name} contains NaN or -inf; drop or fix those entries")
    return a


def _check_index(idx: np.ndarray, n: int, name: str) -> None:
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise MeasurementError(f"{name} must index 0..{n - 1}, got {idx.min()}..{idx.max()}")


@dataclass(frozen=True, slots=True)
class PosePriors:
    """Absolute priors on poses: index (P,) into the problem's poses, world_T_ee (P, 4, 4)
    and covariance (P, 6, 6) [rad^2, m^2] in GTSAM's tangent order [rotation, translation]."""

    index: np.ndarray
    world_T_ee: np.ndarray
    covariance: np.ndarray

    def __post_init__(self) -> None:
        index = _array(self.index, (None,), "pose prior index", np.int64)
        object.__setattr__(self, "index", index)
        object.__setattr__(self, "world_T_ee", _pose_matrices(self.world_T_ee, "pose priors"))
        cov = _array(self.covariance, (len(index), 6, 6), "pose prior covariance")
        object.__setattr__(self, "covariance", cov)
        if len(self.world_T_ee) != len(index):
            raise MeasurementError("pose priors: one world_T_ee per index")


@dataclass(frozen=True, slots=True)
class OdometryChain:
    """Relative pose measurements: index (M, 2) = [k0, k1] into the problem's poses,
    ee0_T_ee1 (M, 4, 4) and covariance (M, 6, 6) [rad^2, m^2] ([rotation, translation])."""

    index: np.ndarray
    ee0_T_ee1: np.ndarray
    covariance: np.ndarray

    def __post_init__(self) -> None:
        index = _array(np.reshape(self.index, (-1, 2)), (None, 2), "odometry index", np.int64)
        object.__setattr__(self, "index", index)
        object.__setattr__(
            self, "ee0_T_ee1", _pose_matrices(np.reshape(self.ee0_T_ee1, (-1, 4, 4)), "odometry")
        )
        cov = _array(np.reshape(self.covariance, (-1, 6, 6)), (len(index), 6, 6), "odometry cov")
        object.__setattr__(self, "covariance", cov)
        if len(self.ee0_T_ee1) != len(index):
            raise MeasurementError("odometry: one ee0_T_ee1 per index pair")


@dataclass(frozen=True, slots=True)
class RssiReadings:
    """R readings: pose index k (R,), landmark index j (R,), sensor index i (R,) (into the
    problem's poses, landmarks and mounts) and the reading z_db (R,) [dB]."""

    k: np.ndarray
    j: np.ndarray
    i: np.ndarray
    z_db: np.ndarray

    def __post_init__(self) -> None:
        z = _array(self.z_db, (None,), "rssi readings")
        if not np.all(np.isfinite(z)):
            raise MeasurementError("rssi readings must be finite; drop the bad ones")
        object.__setattr__(self, "z_db", z)
        for name in ("k", "j", "i"):
            object.__setattr__(self, name, _array(getattr(self, name), (len(z),), name, np.int64))


@dataclass(frozen=True, slots=True)
class LandmarkPriors:
    """Gaussian priors on the landmarks: position_m (J, 3) [m] with isotropic
    position_sigma_m (J,), strength_db (J,) [dB] with strength_sigma_db (J,); a sigma of inf
    means no prior."""

    position_m: np.ndarray
    position_sigma_m: np.ndarray
    strength_db: np.ndarray
    strength_sigma_db: np.ndarray

    def __post_init__(self) -> None:
        pos = _array(self.position_m, (None, 3), "landmark prior positions")
        object.__setattr__(self, "position_m", pos)
        n = len(pos)
        for name in ("position_sigma_m", "strength_db", "strength_sigma_db"):
            object.__setattr__(self, name, _array(getattr(self, name), (n,), name))
        if not (np.all(self.position_sigma_m > 0) and np.all(self.strength_sigma_db > 0)):
            raise MeasurementError("landmark prior sigmas must be > 0 (inf = no prior)")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(self.strength_db))):
            raise MeasurementError("landmark prior means must be finite")


@dataclass(frozen=True, slots=True)
class BatchProblem:
    """A whole trial's batch problem as plain data.

    world_T_ee: initial poses, Pose3s or (N, 4, 4). pose_priors, odometry: see their classes.
    readings: the RSSI readings. ee_T_sensor: (S, 4, 4) or Pose3s, mount of sensor i.
    landmarks_m (J, 3) [m] and strengths_db (J,) [dB]: initial landmark positions and
    source strengths; landmark_priors: their priors. model: the RSSI model, whole (the
    solver calls its predict, slope, residual and factor_sigma_db). robust_kernel ("huber", "tukey",
    "gaussian") and robust_k: the kernel on residual / model.factor_sigma_db, width in
    those units. pose_ids (N,) and landmark_ids (J,): the caller's labels (step index k,
    landmark j); default 0..N-1 and 0..J-1.
    """

    world_T_ee: np.ndarray
    pose_priors: PosePriors
    odometry: OdometryChain
    readings: RssiReadings
    ee_T_sensor: np.ndarray
    landmarks_m: np.ndarray
    strengths_db: np.ndarray
    landmark_priors: LandmarkPriors
    model: RssiModel
    robust_kernel: str = "huber"
    robust_k: float = 2.0
    pose_ids: np.ndarray | None = None
    landmark_ids: np.ndarray | None = None

    def __post_init__(self) -> None:
        poses = _pose_matrices(self.world_T_ee, "world_T_ee")
        if len(poses) == 0:
            raise MeasurementError("batch problem: no poses; add steps first")
        object.__setattr__(self, "world_T_ee", poses)
        object.__setattr__(self, "ee_T_sensor", _pose_matrices(self.ee_T_sensor, "ee_T_sensor"))
        lms = _array(self.landmarks_m, (None, 3), "landmarks_m")
        if not np.all(np.isfinite(lms)):
            raise MeasurementError("landmarks_m must be finite")
        object.__setattr__(self, "landmarks_m", lms)
        a = _array(self.strengths_db, (len(lms),), "strengths_db")
        if not np.all(np.isfinite(a)):
            raise MeasurementError("strengths_db must be finite")
        object.__setattr__(self, "strengths_db", a)
        if not isinstance(self.model, RssiModel):
            raise ConfigError(f"batch problem: model must be an RssiModel, got {self.model!r}")
        n, n_lm = len(poses), len(lms)
        if len(self.landmark_priors.position_m) != n_lm:
            raise MeasurementError("landmark_priors: one prior per landmark")
        _check_index(self.pose_priors.index, n, "pose prior index")
        _check_index(self.odometry.index, n, "odometry index")
        _check_index(self.readings.k, n, "reading pose index k")
        _check_index(self.readings.j, n_lm, "reading landmark index j")
        _check_index(self.readings.i, len(self.ee_T_sensor), "reading sensor index i")
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ConfigError(
                f"robust_kernel must be one of {ROBUST_KERNELS}, got {self.robust_kernel!r}"
            )
        if not (math.isfinite(self.robust_k) and self.robust_k > 0.0):
            raise ConfigError(f"robust_k must be finite and > 0, got {self.robust_k}")
        ids = (
            np.arange(n)
            if self.pose_ids is None
            else _array(self.pose_ids, (n,), "pose_ids", np.int64)
        )
        object.__setattr__(self, "pose_ids", ids)
        lids = (
            np.arange(n_lm)
            if self.landmark_ids is None
            else _array(self.landmark_ids, (n_lm,), "landmark_ids", np.int64)
        )
        object.__setattr__(self, "landmark_ids", lids)


@dataclass(frozen=True, kw_only=True, slots=True)
class BatchSolverConfig:
    """max_iterations: linearisations at most. relative_tol: stop once an accepted step lowers
    the error by less than this fraction. initial_radius: dogleg trust region at the start
    (norm of the whole step in tangent units [rad, m, dB]); None = the first Gauss-Newton
    step's length (try Gauss-Newton first). min_radius: stop when the region shrinks below it.
    """

    max_iterations: int = 50
    relative_tol: float = 1e-7
    initial_radius: float | None = None
    min_radius: float = 1e-10

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ConfigError("batch solver: max_iterations must be >= 1")
        for name in ("relative_tol", "min_radius"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"batch solver: {name} must be finite and > 0, got {v}")
        r = self.initial_radius
        if r is not None and not (math.isfinite(r) and r > 0.0):
            raise ConfigError(f"batch solver: initial_radius must be > 0 or None, got {r}")


@dataclass(frozen=True, slots=True)
class BatchSolution:
    """world_T_ee (N, 4, 4); landmarks_m (J, 3) [m]; strengths_db (J,) [dB];
    landmark_covariances_m2 (J, 3, 3) marginal position covariances [m^2] (inf if the
    marginal failed); strength_sigmas_db (J,) marginal 1-sigma of the strengths;
    iterations (linearisations that produced a step), error_initial / error_final (0.5
    chi^2 with robust losses, the same number gtsam's graph.error gives), converged."""

    world_T_ee: np.ndarray
    landmarks_m: np.ndarray
    strengths_db: np.ndarray
    landmark_covariances_m2: np.ndarray
    strength_sigmas_db: np.ndarray
    iterations: int
    error_initial: float
    error_final: float
    converged: bool


# -- the vectorised RSSI pass -----------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RssiLinearization:
    """Whitened, robust-weighted rows of R readings: residual (R,) (= sqrt(w) r / sigma),
    d_pose (R, 6) [rotation, translation], d_landmark (R, 3), d_strength (R,), and the
    robust loss (R,) of each reading."""

    residual: np.ndarray
    d_pose: np.ndarray
    d_landmark: np.ndarray
    d_strength: np.ndarray
    loss: np.ndarray


def linearize_rssi(
    problem: BatchProblem,
    world_T_ee: np.ndarray,
    landmarks_m: np.ndarray,
    strengths_db: np.ndarray,
    jacobians: bool = True,
) -> RssiLinearization:
    """Every reading's robust whitened residual and Jacobian rows in one numpy pass, at poses
    world_T_ee (N, 4, 4) [or (N, 12) as gtsam.utilities.extractPose3 gives], landmarks
    (J, 3) [m] and strengths (J,) [dB]. jacobians=False: residuals and losses only."""
    rd = problem.readings
    model = problem.model
    if world_T_ee.ndim == 2:  # (N, 12): row-major rotation, then translation
        rot = world_T_ee[rd.k, :9].reshape(-1, 3, 3)
        trans = world_T_ee[rd.k, 9:]
    else:
        rot = world_T_ee[rd.k, :3, :3]
        trans = world_T_ee[rd.k, :3, 3]
    t_m = problem.ee_T_sensor[rd.i, :3, 3]  # sensor position in the fingertip frame
    p = np.einsum("rab,rb->ra", rot, t_m) + trans
    diff = p - landmarks_m[rd.j]
    d = np.sqrt(np.einsum("ra,ra->r", diff, diff))
    pred = model.predict(d, strengths_db[rd.j])
    r, dr_dpred = model.residual(pred, rd.z_db)
    sigma = float(model.factor_sigma_db)
    e = np.asarray(r, dtype=np.float64) / sigma
    loss = kernel_loss(e, problem.robust_kernel, problem.robust_k)
    sw = np.sqrt(kernel_weight(e, problem.robust_kernel, problem.robust_k))
    if not jacobians:
        empty = np.empty((0,))
        return RssiLinearization(sw * e, empty, empty, empty, loss)
    c = sw * np.asarray(dr_dpred, dtype=np.float64) / sigma  # d whitened / d pred
    g = c * np.asarray(model.slope(d), dtype=np.float64)  # d whitened / d range
    u = diff / np.maximum(d, 1e-300)[:, None]  # unit vector landmark -> sensor (0 at d = 0)
    v = np.einsum("rba,rb->ra", rot, u)  # the same in the fingertip frame
    # d range / d xi for world_T_ee * Exp([w, t]): [t_m x v, v]
    d_pose = np.concatenate([np.cross(t_m, v), v], axis=1) * g[:, None]
    return RssiLinearization(sw * e, d_pose, -u * g[:, None], c, loss)


# -- the linear system ------------------------------------------------------------------
def _x(k: int) -> int:
    """Pose k (position in the problem) of the linear system: the graph's X(k)."""
    return X(k)


def _m(j: int) -> int:
    """Landmark j's [position, strength] 4-vector of the linear system."""
    return gtsam.symbol("m", j)


def _noise6(cov: np.ndarray, cache: dict[bytes, gtsam.noiseModel.Base]) -> gtsam.noiseModel.Base:
    """Gaussian noise of a (6, 6) covariance (Diagonal when it is diagonal), one object per
    distinct covariance."""
    key = cov.tobytes()
    noise = cache.get(key)
    if noise is None:
        if np.count_nonzero(cov - np.diag(np.diag(cov))) == 0:
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(cov)))
        else:
            noise = gtsam.noiseModel.Gaussian.Covariance(cov)
        cache[key] = noise
    return noise


def pose_graph(problem: BatchProblem) -> gtsam.NonlinearFactorGraph:
    """Pose priors and odometry as compiled factors on X(k) (k = position in the problem)."""
    g = gtsam.NonlinearFactorGraph()
    cache: dict[bytes, gtsam.noiseModel.Base] = {}
    xs = [_x(k) for k in range(len(problem.world_T_ee))]
    pp = problem.pose_priors
    for k, m, cov in zip(pp.index.tolist(), pp.world_T_ee, pp.covariance, strict=True):
        g.add(gtsam.PriorFactorPose3(xs[k], gtsam.Pose3(m), _noise6(cov, cache)))
    od = problem.odometry
    for (k0, k1), m, cov in zip(od.index.tolist(), od.ee0_T_ee1, od.covariance, strict=True):
        g.add(gtsam.BetweenFactorPose3(xs[k0], xs[k1], gtsam.Pose3(m), _noise6(cov, cache)))
    return g


@dataclass(frozen=True, slots=True)
class _Blocks:
    """Readings grouped into factors: order (R,) sorts readings by factor; bounds (G + 1,)
    delimit each factor's rows; second (R,) marks rows on the factor's second pose;
    keys: per factor (X(k0), X(k1) or None, M(j))."""

    order: np.ndarray
    bounds: np.ndarray
    second: np.ndarray
    keys: list[tuple[int, int | None, int]]


def _group_readings(problem: BatchProblem) -> _Blocks:
    """One factor per landmark j and run of at most two consecutive poses observing it."""
    rd = problem.readings
    if len(rd.z_db) == 0:
        return _Blocks(np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, bool), [])
    order = np.lexsort((rd.k, rd.j))
    kk, jj = rd.k[order], rd.j[order]
    starts = np.flatnonzero(np.r_[True, (kk[1:] != kk[:-1]) | (jj[1:] != jj[:-1])])
    pair_k, pair_j = kk[starts].tolist(), jj[starts].tolist()
    group_of_pair = np.empty(len(starts), dtype=np.int64)
    second_of_pair = np.zeros(len(starts), dtype=bool)
    keys: list[tuple[int, int | None, int]] = []
    a = 0
    while a < len(pair_k):
        k0, j0 = pair_k[a], pair_j[a]
        if a + 1 < len(pair_k) and pair_j[a + 1] == j0 and pair_k[a + 1] == k0 + 1:
            group_of_pair[a] = group_of_pair[a + 1] = len(keys)
            second_of_pair[a + 1] = True
            keys.append((_x(k0), _x(k0 + 1), _m(j0)))
            a += 2
        else:
            group_of_pair[a] = len(keys)
            keys.append((_x(k0), None, _m(j0)))
            a += 1
    pair_of_row = np.cumsum(np.r_[True, (kk[1:] != kk[:-1]) | (jj[1:] != jj[:-1])]) - 1
    # rows of one group are contiguous already (sorted by j, then k)
    group = group_of_pair[pair_of_row]
    bounds = np.searchsorted(group, np.arange(len(keys) + 1))
    return _Blocks(order, bounds, second_of_pair[pair_of_row], keys)


class _System:
    """Builds the Gaussian factor graph of the problem at a linearisation point."""

    def __init__(self, problem: BatchProblem) -> None:
        self.problem = problem
        self.n_poses = len(problem.world_T_ee)
        self.n_lm = len(problem.landmarks_m)
        self.pose_graph = pose_graph(problem)
        self.blocks = _group_readings(problem)
        self.units: dict[int, gtsam.noiseModel.Unit] = {}
        self._starts = self.blocks.bounds[:-1].tolist()
        self._ends = self.blocks.bounds[1:].tolist()
        self._units_of_blocks = [
            self._unit(e - s) for s, e in zip(self._starts, self._ends, strict=True)
        ]
        self.ordering = gtsam.Ordering()
        for k in range(self.n_poses):
            self.ordering.push_back(_x(k))
        for j in range(self.n_lm):
            self.ordering.push_back(_m(j))
        lp = problem.landmark_priors
        self.prior_sigma = np.concatenate(
            [np.repeat(lp.position_sigma_m[:, None], 3, axis=1), lp.strength_sigma_db[:, None]],
            axis=1,
        )  # (J, 4)
        self.prior_mean = np.concatenate([lp.position_m, lp.strength_db[:, None]], axis=1)

    def _unit(self, m: int) -> gtsam.noiseModel.Unit:
        u = self.units.get(m)
        if u is None:
            u = self.units[m] = gtsam.noiseModel.Unit.Create(m)
        return u

    def error(self, values: gtsam.Values, lm: np.ndarray) -> float:
        """Total error at poses values and landmark states lm (J, 4)."""
        pose12 = gtsam.utilities.extractPose3(values)
        lin = linearize_rssi(self.problem, pose12, lm[:, :3], lm[:, 3], jacobians=False)
        return float(lin.loss.sum()) + self.pose_graph.error(values) + self._prior_error(lm)

    def _prior_error(self, lm: np.ndarray) -> float:
        w = (lm - self.prior_mean) / self.prior_sigma
        return 0.5 * float(np.sum(w * w))

    def linearize(
        self, values: gtsam.Values, lm: np.ndarray, with_error: bool = True
    ) -> tuple[gtsam.GaussianFactorGraph, float]:
        """The linear system at (values, lm) and the total nonlinear error there (nan when
        with_error is False)."""
        pose12 = gtsam.utilities.extractPose3(values)
        lin = linearize_rssi(self.problem, pose12, lm[:, :3], lm[:, 3])
        gfg = self.pose_graph.linearize(values)
        b = self.blocks
        o = b.order
        second = b.second[:, None]
        d_pose = lin.d_pose[o]
        first_rows = np.where(second, 0.0, d_pose)  # (R, 6) rows on a factor's first pose
        second_rows = np.where(second, d_pose, 0.0)  # (R, 6) rows on its second pose
        lm_rows = np.concatenate([lin.d_landmark[o], lin.d_strength[o][:, None]], axis=1)
        rhs = -lin.residual[o]
        add = gfg.add
        jf = gtsam.JacobianFactor
        units = self._units_of_blocks
        for (kx0, kx1, km), s, e, unit in zip(b.keys, self._starts, self._ends, units, strict=True):
            if kx1 is None:
                add(jf(kx0, first_rows[s:e], km, lm_rows[s:e], rhs[s:e], unit))
            else:
                add(
                    jf(
                        kx0,
                        first_rows[s:e],
                        kx1,
                        second_rows[s:e],
                        km,
                        lm_rows[s:e],
                        rhs[s:e],
                        unit,
                    )
                )
        unit4 = self._unit(4)
        for j in range(self.n_lm):
            inv = 1.0 / self.prior_sigma[j]
            add(
                gtsam.JacobianFactor(
                    _m(j), np.diag(inv), -(lm[j] - self.prior_mean[j]) * inv, unit4
                )
            )
        if not with_error:
            return gfg, math.nan
        err = float(lin.loss.sum()) + self.pose_graph.error(values) + self._prior_error(lm)
        return gfg, err


def _dogleg(gn: gtsam.VectorValues, cauchy, radius: float) -> gtsam.VectorValues:
    """Powell's dogleg point of radius on the path 0 -> Cauchy point -> gn (Gauss-Newton);
    cauchy() computes the Cauchy point, only when the Gauss-Newton step is too long."""
    n_gn = gn.norm()
    if n_gn <= radius:
        return gn
    sd = cauchy()
    n_sd = sd.norm()
    if n_sd >= radius:
        return sd.scale(radius / n_sd)
    # |sd + tau (gn - sd)| = radius, tau in [0, 1]
    diff = gn.subtract(sd)
    a = diff.dot(diff)
    b = 2.0 * sd.dot(diff)
    c = n_sd * n_sd - radius * radius
    tau = (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
    return sd.add(diff.scale(tau))


def _eliminate(gfg: gtsam.GaussianFactorGraph, ordering: gtsam.Ordering) -> gtsam.GaussianBayesTree:
    try:
        return gfg.eliminateMultifrontal(ordering)
    except RuntimeError as e:
        raise EstimationError(
            f"batch solver: singular linear system ({e}); add priors on unconstrained variables"
        ) from e


def solve(problem: BatchProblem, config: BatchSolverConfig | None = None) -> BatchSolution:
    """Minimise the problem's error from its initial values (dogleg over Gauss-Newton on the
    vectorised linearisation); marginal landmark covariances at the optimum."""
    cfg = config if config is not None else BatchSolverConfig()
    sysm = _System(problem)
    values = gtsam.Values()
    for k, m in enumerate(problem.world_T_ee):
        values.insert(_x(k), gtsam.Pose3(m))
    lm = np.concatenate([problem.landmarks_m, problem.strengths_db[:, None]], axis=1)
    radius = cfg.initial_radius
    iterations = 0
    converged = False
    gfg, err = sysm.linearize(values, lm)
    err0 = err
    zero: gtsam.VectorValues | None = None
    while True:
        bt = _eliminate(gfg, sysm.ordering)
        iterations += 1
        gn = bt.optimize()
        sd: list[gtsam.VectorValues] = []

        def cauchy(bt: gtsam.GaussianBayesTree = bt, sd: list = sd) -> gtsam.VectorValues:
            if not sd:
                sd.append(bt.optimizeGradientSearch())
            return sd[0]

        if radius is None:
            radius = gn.norm()
        if zero is None:
            zero = gn.scale(0.0)
        model0 = bt.error(zero)
        accepted = False
        while radius >= cfg.min_radius:
            step = _dogleg(gn, cauchy, radius)
            predicted = model0 - bt.error(step)
            cand_values = values.retract(step)
            cand_lm = lm + np.stack([step.at(_m(j)) for j in range(sysm.n_lm)]) if sysm.n_lm else lm
            new_err = sysm.error(cand_values, cand_lm)
            actual = err - new_err
            step_norm = step.norm()
            logger.debug(
                "it %d radius %.3g |step| %.3g err %.9g -> %.9g (predicted decrease %.3g)",
                iterations, radius, step_norm, err, new_err, predicted,
            )  # fmt: skip
            if math.isfinite(new_err) and actual >= 0.0:
                rho = actual / predicted if predicted > 0.0 else 1.0
                if rho > 0.75:
                    radius = max(radius, 3.0 * step_norm)
                elif rho < 0.25:
                    radius = 0.5 * step_norm
                values, lm, err = cand_values, cand_lm, new_err
                accepted = True
                converged = actual <= cfg.relative_tol * max(err + actual, 1e-300)
                break
            radius = 0.5 * step_norm
        if not accepted:
            converged = True  # no descent at any radius: at a minimum
        if converged or iterations >= cfg.max_iterations:
            break
        gfg, _ = sysm.linearize(values, lm, with_error=False)
    if accepted:  # marginals at the optimum: the factorisation the next step would use
        bt = _eliminate(sysm.linearize(values, lm, with_error=False)[0], sysm.ordering)
    covs = np.full((sysm.n_lm, 3, 3), math.inf)
    a_sig = np.full(sysm.n_lm, math.inf)
    for j in range(sysm.n_lm):
        try:
            c4 = np.asarray(bt.marginalCovariance(_m(j)))
        except RuntimeError as e:
            logger.warning("batch solver: marginal of landmark %d failed: %s", j, e)
            continue
        covs[j] = c4[:3, :3]
        a_sig[j] = math.sqrt(max(c4[3, 3], 0.0))
    poses = gtsam.utilities.extractPose3(values)
    world_T_ee = np.zeros((sysm.n_poses, 4, 4))
    world_T_ee[:, :3, :3] = poses[:, :9].reshape(-1, 3, 3)
    world_T_ee[:, :3, 3] = poses[:, 9:]
    world_T_ee[:, 3, 3] = 1.0
    logger.debug("batch solver: %d iterations, error %.6g -> %.6g", iterations, err0, err)
    return BatchSolution(
        world_T_ee,
        lm[:, :3].copy(),
        lm[:, 3].copy(),
        covs,
        a_sig,
        iterations,
        float(err0),
        float(err),
        converged,
    )


# -- from what an online estimator recorded ---------------------------------------------
def _covariance(f: gtsam.NoiseModelFactor) -> np.ndarray:
    # gtsam's stub types noiseModel() as the Base class; these factors carry Gaussian models
    return np.asarray(f.noiseModel().covariance(), dtype=np.float64)  # type: ignore[attr-defined]


def problem_from_recording(graph: OlfactoryGraph) -> BatchProblem:
    """The batch problem of what a recording OlfactoryGraph (record=True) has seen: its
    recorded initial values, pose priors, odometry, landmark and strength priors and RSSI
    readings, minus the pruned mirror hypotheses (the graph BatchEstimator.graph() builds, as
    arrays), with the config's RSSI model and robust kernel."""
    if not graph.record:
        raise EstimationError("batch solver: the graph was not recording; use record=True")
    cfg = graph.config
    if cfg.isam2.estimate_n:
        raise EstimationError(
            "batch solver: isam2.estimate_n is not supported by the vectorised solver; "
            "use batch.engine = 'gtsam' for a shared path-loss exponent"
        )
    rec = graph.recorded_initial
    pruned = graph.pruned
    ks, js = [], []
    for key in rec.keys():  # noqa: SIM118 - gtsam.Values
        c, idx = key_char(key), key_index(key)
        if c == "x":
            ks.append(idx)
        elif c == "l" and idx not in pruned:
            js.append(idx)
    if not ks:
        raise EstimationError("batch solver: no steps recorded; add steps first")
    ks.sort()
    js.sort()
    kpos = {k: p for p, k in enumerate(ks)}
    jpos = {j: q for q, j in enumerate(js)}
    poses = np.array([rec.atPose3(X(k)).matrix() for k in ks])
    lms = np.array([rec.atPoint3(L(j)) for j in js]).reshape(-1, 3)
    strengths = np.array([rec.atVector(A(j))[0] for j in js])
    prior_i, prior_T, prior_c = [], [], []
    odo_i, odo_T, odo_c = [], [], []
    lp_pos, lp_sig = lms.copy(), np.full(len(js), math.inf)
    sp_mean, sp_sig = strengths.copy(), np.full(len(js), math.inf)
    n_custom = 0
    for f, j in graph.recorded_factors:
        if j is not None and j in pruned:
            continue
        if isinstance(f, gtsam.PriorFactorPose3):
            prior_i.append(kpos[key_index(f.keys()[0])])
            prior_T.append(f.prior().matrix())
            prior_c.append(_covariance(f))
        elif isinstance(f, gtsam.BetweenFactorPose3):
            k0, k1 = (kpos[key_index(key)] for key in f.keys())  # noqa: SIM118
            odo_i.append((k0, k1))
            odo_T.append(f.measured().matrix())
            odo_c.append(_covariance(f))
        elif isinstance(f, gtsam.PriorFactorPoint3):
            q = jpos[key_index(f.keys()[0])]
            lp_pos[q] = f.prior()
            lp_sig[q] = math.sqrt(_covariance(f)[0, 0])
        elif isinstance(f, gtsam.PriorFactorVector):
            q = jpos[key_index(f.keys()[0])]
            sp_mean[q] = f.prior()[0]
            sp_sig[q] = math.sqrt(_covariance(f)[0, 0])
        elif isinstance(f, gtsam.CustomFactor):
            n_custom += 1
        else:
            raise EstimationError(f"batch solver: unexpected recorded factor {type(f).__name__}")
    readings = [r for r in graph.recorded_readings if r.j not in pruned]
    if len(readings) != n_custom:
        raise EstimationError(
            f"batch solver: {n_custom} recorded RSSI factors but {len(readings)} recorded "
            "readings; record every RSSI reading with its factor"
        )
    rk = np.array([kpos[r.k] for r in readings], dtype=np.int64)
    rj = np.array([jpos[r.j] for r in readings], dtype=np.int64)
    ri = np.array([r.i for r in readings], dtype=np.int64)
    rz = np.array([r.rssi for r in readings], dtype=np.float64)
    return BatchProblem(
        world_T_ee=poses,
        pose_priors=PosePriors(
            np.array(prior_i, dtype=np.int64),
            np.reshape(prior_T, (-1, 4, 4)),
            np.reshape(prior_c, (-1, 6, 6)),
        ),
        odometry=OdometryChain(
            np.reshape(np.array(odo_i, dtype=np.int64), (-1, 2)),
            np.reshape(odo_T, (-1, 4, 4)),
            np.reshape(odo_c, (-1, 6, 6)),
        ),
        readings=RssiReadings(rk, rj, ri, rz),
        ee_T_sensor=np.array([m.matrix() for m in cfg.mounts]),
        landmarks_m=lms,
        strengths_db=strengths,
        landmark_priors=LandmarkPriors(lp_pos, lp_sig, sp_mean, sp_sig),
        model=cfg.rssi,
        robust_kernel=cfg.robust.kernel,
        robust_k=cfg.robust_factor_k,
        pose_ids=np.array(ks, dtype=np.int64),
        landmark_ids=np.array(js, dtype=np.int64),
    )


def factor_graph(problem: BatchProblem) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The same problem as a gtsam graph of per-reading RSSI CustomFactors
    (oio_slam.factors.rssi_factor on X(k), L(j), A(j), k and j positions in the problem) with
    the problem's model, compiled pose priors and odometry, and landmark / strength priors,
    with its initial values: the reference the vectorised solver reproduces."""
    from oio_slam.factors import robust_noise, rssi_factor

    model = problem.model
    g = pose_graph(problem)
    values = gtsam.Values()
    for k, m in enumerate(problem.world_T_ee):
        values.insert(X(k), gtsam.Pose3(m))
    lp = problem.landmark_priors
    for j, (p, a) in enumerate(zip(problem.landmarks_m, problem.strengths_db, strict=True)):
        values.insert(L(j), p)
        values.insert(A(j), np.array([a]))
        if math.isfinite(lp.position_sigma_m[j]):
            g.add(
                gtsam.PriorFactorPoint3(
                    L(j),
                    lp.position_m[j],
                    gtsam.noiseModel.Isotropic.Sigma(3, lp.position_sigma_m[j]),
                )
            )
        if math.isfinite(lp.strength_sigma_db[j]):
            g.add(
                gtsam.PriorFactorVector(
                    A(j),
                    np.array([lp.strength_db[j]]),
                    gtsam.noiseModel.Isotropic.Sigma(1, lp.strength_sigma_db[j]),
                )
            )
    kernel = problem.robust_kernel
    noise = robust_noise(model.factor_sigma_db, kernel, problem.robust_k)  # type: ignore[arg-type]
    mounts = [gtsam.Pose3(m) for m in problem.ee_T_sensor]
    rd = problem.readings
    for k, j, i, z in zip(
        rd.k.tolist(), rd.j.tolist(), rd.i.tolist(), rd.z_db.tolist(), strict=True
    ):
        g.add(rssi_factor((X(k), L(j), A(j)), z, model, noise, mounts[i]))
    return g, values
