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

The measurement (BatchSolverConfig.measurement): "one" explains each reading by the landmark
it names (RssiReadings.j), the online graph's model; "sum" by the sum in concentration of
every landmark's contribution, as a sensor reads several sources
(oio_slam.models.rssi.RssiModel.residual_sum: its exact Jacobians w.r.t. every landmark's
position and strength, and the sensor position, carried to the pose through the mount as
under "one"; d/dn from the landmarks' shares). Every landmark contributes to every reading:
no share threshold (the sum is a log-sum-exp, so a far landmark's share underflows to 0
instead of being cut), which costs O(R J) and a dense (R, 4 J [+1]) block of rows: meant for
the few landmarks of a trial (config.init.max_landmarks, 8 by default). A reading then
couples its pose to every dense variable; the Schur complement over the poses handles that
as it handles one landmark. Censoring and the robust kernel act on the summed residual; a
heteroscedastic model's reweighting takes each reading's sigma at its nearest landmark.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import gtsam
import numpy as np
import scipy.linalg
import scipy.linalg.blas
import scipy.linalg.lapack
import scipy.sparse
import scipy.sparse.linalg

from oio_slam.errors import ConfigError, EstimationError, MeasurementError
from oio_slam.estimation import se3
from oio_slam.estimation.config import BATCH_MEASUREMENTS
from oio_slam.factors.keys import N_KEY, A, L, X, key_char, key_index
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
    problem's poses, landmarks and mounts) and the reading z_db (R,) [dB]; still_s (R,) [s]:
    how long each reading's sensor had held still (Observation.still_s; None: every reading
    moving, the far sigma of a heteroscedastic model)."""

    k: np.ndarray
    j: np.ndarray
    i: np.ndarray
    z_db: np.ndarray
    still_s: np.ndarray | None = None

    def __post_init__(self) -> None:
        z = _array(self.z_db, (None,), "rssi readings")
        if not np.all(np.isfinite(z)):
            raise MeasurementError("rssi readings must be finite; drop the bad ones")
        object.__setattr__(self, "z_db", z)
        for name in ("k", "j", "i"):
            object.__setattr__(self, name, _array(getattr(self, name), (len(z),), name, np.int64))
        still = np.zeros(len(z)) if self.still_s is None else self.still_s
        object.__setattr__(self, "still_s", _array(still, (len(z),), "still_s"))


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
class PathLossPrior:
    """The path-loss exponent n as one variable shared by every reading: its initial value
    and a Gaussian prior (mean, sigma; sigma inf: no prior)."""

    initial: float
    mean: float
    sigma: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.initial) and math.isfinite(self.mean)):
            raise MeasurementError("path-loss prior: initial value and mean must be finite")
        if not self.sigma > 0.0:
            raise MeasurementError("path-loss prior: sigma must be > 0 (inf = no prior)")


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
    landmark j); default 0..N-1 and 0..J-1. reading_sigma_db (R,) [dB]: each reading's
    factor sigma (a heteroscedastic model: as fixed on arrival, the start of solve()'s
    reweighting rounds); None: model.factor_sigma_db for every reading.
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
    path_loss: PathLossPrior | None = None
    reading_sigma_db: np.ndarray | None = None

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
        if self.path_loss is not None and not isinstance(self.path_loss, PathLossPrior):
            raise ConfigError("batch problem: path_loss must be a PathLossPrior or None")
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
        if self.reading_sigma_db is not None:
            sig = _array(self.reading_sigma_db, (len(self.readings.z_db),), "reading_sigma_db")
            if not np.all(np.isfinite(sig) & (sig > 0.0)):
                raise MeasurementError("reading_sigma_db must be finite and > 0, one per reading")
            object.__setattr__(self, "reading_sigma_db", sig)


@dataclass(frozen=True, kw_only=True, slots=True)
class BatchSolverConfig:
    """max_iterations: linearisations at most. relative_tol: stop once an accepted step lowers
    the error by less than this fraction. initial_radius: dogleg trust region at the start
    (norm of the whole step in tangent units [rad, m, dB]); None = the first Gauss-Newton
    step's length (try Gauss-Newton first). min_radius: stop when the region shrinks below it.
    blas_threads: BLAS threads while solving (None: as configured outside). The products
    here are thin and memory-bound: more threads only spin, measured 2.5-4x slower on a
    loaded 2-core machine; run problems in parallel processes instead.
    weight_rounds: solves at most with a heteroscedastic model (see :func:`solve`); 1 keeps
    the weights the problem came with. measurement: "one" (each reading explained by its
    landmark j) or "sum" (by every landmark, summed in concentration; see the module
    docstring).
    """

    max_iterations: int = 50
    relative_tol: float = 1e-7
    initial_radius: float | None = None
    min_radius: float = 1e-10
    blas_threads: int | None = 1
    weight_rounds: int = 3
    measurement: str = "one"

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ConfigError("batch solver: max_iterations must be >= 1")
        if self.measurement not in BATCH_MEASUREMENTS:
            raise ConfigError(
                f"batch solver: measurement must be one of {BATCH_MEASUREMENTS}, "
                f"got {self.measurement!r}"
            )
        if self.weight_rounds < 1:
            raise ConfigError("batch solver: weight_rounds must be >= 1")
        for name in ("relative_tol", "min_radius"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"batch solver: {name} must be finite and > 0, got {v}")
        r = self.initial_radius
        if r is not None and not (math.isfinite(r) and r > 0.0):
            raise ConfigError(f"batch solver: initial_radius must be > 0 or None, got {r}")
        if self.blas_threads is not None and self.blas_threads < 1:
            raise ConfigError("batch solver: blas_threads must be >= 1 or None")


@dataclass(frozen=True, slots=True)
class BatchSolution:
    """world_T_ee (N, 4, 4); landmarks_m (J, 3) [m]; strengths_db (J,) [dB];
    landmark_covariances_m2 (J, 3, 3) marginal position covariances [m^2] (inf if the
    marginal failed); strength_sigmas_db (J,) marginal 1-sigma of the strengths;
    iterations (linearisations that produced a step), error_initial / error_final (0.5
    chi^2 with robust losses, the same number gtsam's graph.error gives), converged;
    path_loss_n and its marginal 1-sigma path_loss_n_sigma when n is a variable (else None);
    dense_covariance (D, D): the joint marginal covariance of [L(0), A(0), ..., L(J-1),
    A(J-1)[, n]] [m^2, m dB, dB^2] the per-landmark ones come from (None if it failed)."""

    world_T_ee: np.ndarray
    landmarks_m: np.ndarray
    strengths_db: np.ndarray
    landmark_covariances_m2: np.ndarray
    strength_sigmas_db: np.ndarray
    iterations: int
    error_initial: float
    error_final: float
    converged: bool
    path_loss_n: float | None = None
    path_loss_n_sigma: float | None = None
    dense_covariance: np.ndarray | None = None


# -- the vectorised RSSI pass -----------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RssiLinearization:
    """Whitened, robust-weighted rows of R readings: residual (R,) (= sqrt(w) r / sigma),
    d_pose (R, 6) [rotation, translation], d_landmark (R, 3), d_strength (R,), the robust
    loss (R,) of each reading, and d_n (R,) (the path-loss exponent; empty when n is fixed).
    Under the summed measurement a reading has rows on every landmark: d_landmark (R, J, 3)
    and d_strength (R, J)."""

    residual: np.ndarray
    d_pose: np.ndarray
    d_landmark: np.ndarray
    d_strength: np.ndarray
    loss: np.ndarray
    d_n: np.ndarray = field(default_factory=lambda: np.empty((0,)))


def linearize_rssi(
    problem: BatchProblem,
    world_T_ee: np.ndarray,
    landmarks_m: np.ndarray,
    strengths_db: np.ndarray,
    jacobians: bool = True,
    n: float | None = None,
    measurement: str = "one",
) -> RssiLinearization:
    """Every reading's robust whitened residual and Jacobian rows in one numpy pass, at poses
    world_T_ee (N, 4, 4) [or (N, 12) as gtsam.utilities.extractPose3 gives], landmarks
    (J, 3) [m] and strengths (J,) [dB]; n: the path-loss exponent as a variable (None: the
    model's, no d_n rows). jacobians=False: residuals and losses only. measurement: "one"
    (each reading predicted by its landmark j) or "sum" (by all J, summed in concentration:
    RssiModel.residual_sum)."""
    if measurement not in BATCH_MEASUREMENTS:
        raise ConfigError(f"measurement must be one of {BATCH_MEASUREMENTS}, got {measurement!r}")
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
    if measurement == "sum" and len(landmarks_m):
        return _linearize_sum(problem, rot, t_m, p, landmarks_m, strengths_db, jacobians, n)
    diff = p - landmarks_m[rd.j]
    d = np.sqrt(np.einsum("ra,ra->r", diff, diff))
    pred = model.predict(d, strengths_db[rd.j], n=n)
    r, dr_dpred = model.residual(pred, rd.z_db)
    sigma = (
        float(model.factor_sigma_db)
        if problem.reading_sigma_db is None
        else problem.reading_sigma_db
    )
    e = np.asarray(r, dtype=np.float64) / sigma
    loss = kernel_loss(e, problem.robust_kernel, problem.robust_k)
    sw = np.sqrt(kernel_weight(e, problem.robust_kernel, problem.robust_k))
    if not jacobians:
        empty = np.empty((0,))
        return RssiLinearization(sw * e, empty, empty, empty, loss)
    c = sw * np.asarray(dr_dpred, dtype=np.float64) / sigma  # d whitened / d pred
    g = c * np.asarray(model.slope(d, n=n), dtype=np.float64)  # d whitened / d range
    u = diff / np.maximum(d, 1e-300)[:, None]  # unit vector landmark -> sensor (0 at d = 0)
    v = np.einsum("rba,rb->ra", rot, u)  # the same in the fingertip frame
    # d range / d xi for world_T_ee * Exp([w, t]): [t_m x v, v]
    d_pose = np.concatenate([np.cross(t_m, v), v], axis=1) * g[:, None]
    d_n = np.empty((0,)) if n is None else c * (-10.0 * np.asarray(model.log10_d_eff(d)))
    return RssiLinearization(sw * e, d_pose, -u * g[:, None], c, loss, d_n)


def _whiten(problem: BatchProblem, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e = r / sigma, the robust loss of e, d whitened row / d r = sqrt(w) / sigma) of
    residuals r (R,) [dB] at the problem's reading sigmas."""
    sigma = (
        float(problem.model.factor_sigma_db)
        if problem.reading_sigma_db is None
        else problem.reading_sigma_db
    )
    e = np.asarray(r, dtype=np.float64) / sigma
    loss = kernel_loss(e, problem.robust_kernel, problem.robust_k)
    sw = np.sqrt(kernel_weight(e, problem.robust_kernel, problem.robust_k))
    return e, loss, sw / sigma


def _linearize_sum(
    problem: BatchProblem,
    rot: np.ndarray,
    t_m: np.ndarray,
    p: np.ndarray,
    landmarks_m: np.ndarray,
    strengths_db: np.ndarray,
    jacobians: bool,
    n: float | None,
) -> RssiLinearization:
    """:func:`linearize_rssi` under the summed measurement: rotations rot (R, 3, 3) of each
    reading's pose, its sensor's mount offset t_m (R, 3) [m] and position p (R, 3) [m]."""
    model = problem.model
    r, d_src, d_a, d_x = model.residual_sum(
        p, landmarks_m, strengths_db, problem.readings.z_db, n=n
    )
    _, loss, c = _whiten(problem, r)
    sw_e = c * np.asarray(r, dtype=np.float64)  # sqrt(w) e
    if not jacobians:
        empty = np.empty((0,))
        return RssiLinearization(sw_e, empty, empty, empty, loss)
    v = np.einsum("rba,rb->ra", rot, d_x)  # d r / d sensor position, in the fingertip frame
    # world_T_ee * Exp([w, t]) moves the sensor by R (w x t_m + t): d r / d xi = [t_m x v, v]
    d_pose = np.concatenate([np.cross(t_m, v), v], axis=1) * c[:, None]
    d_n = np.empty((0,))
    if n is not None:  # d pred / d n = sum_j w_j d p_j / d n, d_a = dr/dpred w_j
        diff = landmarks_m[None, :, :] - p[:, None, :]
        log_de = np.asarray(model.log10_d_eff_sq(np.einsum("rjk,rjk->rj", diff, diff)))
        d_n = c * np.einsum("rj,rj->r", d_a, -10.0 * log_de)
    return RssiLinearization(sw_e, d_pose, d_src * c[:, None, None], d_a * c[:, None], loss, d_n)


# -- the linear system ------------------------------------------------------------------
def _x(k: int) -> int:
    """Pose k (position in the problem) of the reference graphs: X(k)."""
    return X(k)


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


def _information(cov: np.ndarray, what: str) -> np.ndarray:
    """Inverse covariances (M, 6, 6); MeasurementError unless positive definite."""
    try:
        np.linalg.cholesky(cov)
        return np.linalg.inv(cov)
    except np.linalg.LinAlgError as e:
        raise MeasurementError(f"{what}: a covariance is not positive definite; fix it") from e


@dataclass(slots=True)
class _Point:
    """A linearisation point: poses R (N, 3, 3), t (N, 3); landmark states lm (J, 4)
    [position (3) m, strength dB]; n (the path-loss exponent, None when fixed)."""

    R: np.ndarray
    t: np.ndarray
    lm: np.ndarray
    n: float | None
    # the pose factors' residuals here, once computed: prior (P, 6), odometry (M, 6) and the
    # odometry's relative poses (R (M, 3, 3), t (M, 3))
    pose_residuals: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def matrices(self) -> np.ndarray:
        out = np.zeros((len(self.R), 4, 4))
        out[:, :3, :3] = self.R
        out[:, :3, 3] = self.t
        out[:, 3, 3] = 1.0
        return out

    def dense(self) -> np.ndarray:
        """The non-pose variables as one vector: [L(0), A(0), ..., L(J-1), A(J-1)[, n]]."""
        v = self.lm.reshape(-1)
        return v if self.n is None else np.append(v, self.n)

    def retract(self, xi: np.ndarray, dl: np.ndarray) -> _Point:
        """Poses T Exp(xi) (xi (N, 6)); the dense variables plus dl."""
        R, t = se3.retract(self.R, self.t, xi)
        nj = self.lm.size
        n = None if self.n is None else self.n + float(dl[nj])
        return _Point(R, t, self.lm + dl[:nj].reshape(-1, 4), n)


_MAX_BANDED_GAP = 8  # odometry across more poses than this: a sparse LU instead of a band


class _Step:
    """The Gauss-Newton system at one point, reduced to the dense variables (Schur
    complement over the poses), and its quadratic model."""

    def __init__(self, system: _System, gp: np.ndarray, gl: np.ndarray, hpp, hpl, hll) -> None:
        self.system = system
        self.gp, self.gl = gp, gl  # gradient: poses (6N,), dense (D,)
        self.hpp, self.hpl, self.hll = hpp, hpl, hll
        rhs = np.empty((len(gp), 1 + hpl.shape[1]), order="F")
        rhs[:, 0] = gp
        rhs[:, 1:] = hpl
        self._cb: np.ndarray | None = None
        if system.banded:
            # Hpp = C C^T (banded Cholesky), w = C^-1 [gp, Hpl]: S = Hll - w_l^T w_l, and
            # the Gauss-Newton step needs one more (single-column) solve with C^T
            cb, info = scipy.linalg.lapack.dpbtrf(hpp, lower=1)
            if info != 0:
                raise _singular_poses(f"banded Cholesky failed at row {info}")
            self._cb = cb
            w, info = scipy.linalg.lapack.dtbtrs(cb, rhs, uplo="L", trans="N")
            if info != 0:
                raise _singular_poses(f"banded solve failed ({info})")
            self.y, self.z = w[:, 0], w[:, 1:]
            self.schur = hll - self.z.T @ self.z
            self.rl = gl - self.z.T @ self.y
        else:
            try:
                w = scipy.sparse.linalg.splu(hpp).solve(rhs)  # Hpp^-1 [gp, Hpl]
            except RuntimeError as e:
                raise _singular_poses(str(e)) from e
            self.y, self.z = w[:, 0], w[:, 1:]
            self.schur = hll - hpl.T @ self.z
            self.rl = gl - hpl.T @ self.y

    def gauss_newton(self) -> tuple[np.ndarray, np.ndarray]:
        """The Gauss-Newton step (poses (6N,), dense (D,))."""
        if self.gl.size:
            try:
                c = scipy.linalg.cho_factor(self.schur)
            except np.linalg.LinAlgError as e:
                raise EstimationError(
                    "batch solver: the landmark system is singular; add priors on the landmarks"
                ) from e
            dl = -scipy.linalg.cho_solve(c, self.rl)
        else:
            dl = np.zeros(0)
        if self._cb is None:
            return -(self.y + self.z @ dl), dl
        v = np.asfortranarray((self.y + self.z @ dl)[:, None])
        dp, _ = scipy.linalg.lapack.dtbtrs(self._cb, v, uplo="L", trans="T")
        return -dp[:, 0], dl

    def hessian_times(self, vp: np.ndarray, vl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (
            self.system.pose_matvec(self.hpp, vp) + self.hpl @ vl,
            self.hpl.T @ vp + self.hll @ vl,
        )

    def decrease(self, dp: np.ndarray, dl: np.ndarray) -> float:
        """The quadratic model's predicted error decrease for step (dp, dl)."""
        hp, hl = self.hessian_times(dp, dl)
        return -float(self.gp @ dp + self.gl @ dl + 0.5 * (dp @ hp + dl @ hl))

    def cauchy(self) -> tuple[np.ndarray, np.ndarray]:
        """The minimiser of the quadratic model along the steepest descent direction."""
        hp, hl = self.hessian_times(self.gp, self.gl)
        gg = self.gp @ self.gp + self.gl @ self.gl
        ghg = self.gp @ hp + self.gl @ hl
        s = gg / ghg if ghg > 0.0 else 0.0
        return -s * self.gp, -s * self.gl

    def covariance(self) -> np.ndarray:
        """Marginal covariance (D, D) of the dense variables: the inverse Schur complement."""
        return np.linalg.inv(self.schur)


def _singular_poses(why: str) -> EstimationError:
    return EstimationError(
        f"batch solver: singular pose system ({why}); every pose needs a prior or odometry "
        "to a pose that has one"
    )


class _System:
    """The problem's normal equations from the vectorised linearisation: poses banded
    (odometry couples pose pairs), the dense variables (landmarks, strengths, n) coupled to
    every pose that observed them. Sums over factors are np.bincount over index arrays built
    once here. measurement "sum": every reading has rows on every dense variable; their
    products are dense matrix products (a reading-to-pose selection for the pose coupling)."""

    def __init__(self, problem: BatchProblem, measurement: str = "one") -> None:
        if measurement not in BATCH_MEASUREMENTS:
            raise ConfigError(
                f"batch solver: measurement must be one of {BATCH_MEASUREMENTS}, "
                f"got {measurement!r}"
            )
        self.problem = problem
        self.summed = measurement == "sum" and len(problem.landmarks_m) > 0
        self.measurement = measurement
        self.n_poses = n = len(problem.world_T_ee)
        self.n_lm = len(problem.landmarks_m)
        self.estimate_n = problem.path_loss is not None
        self.dim = dim = 4 * self.n_lm + int(self.estimate_n)  # dense variables
        pp, od, rd = problem.pose_priors, problem.odometry, problem.readings
        self.prior_k = pp.index
        self.prior_R, self.prior_t = pp.world_T_ee[:, :3, :3], pp.world_T_ee[:, :3, 3]
        self.prior_info = _information(pp.covariance, "pose prior")
        self.odo_R, self.odo_t = od.ee0_T_ee1[:, :3, :3], od.ee0_T_ee1[:, :3, 3]
        self.odo_info = _information(od.covariance, "odometry")
        self.k0, self.k1 = od.index[:, 0], od.index[:, 1]
        if np.any(self.k0 == self.k1):
            raise MeasurementError("odometry: a pose pair must name two different poses")
        # odometry between near poses (the estimators record k -> k + 1): a banded pose
        # system, lower bandwidth 6 gap + 5; far pairs: a sparse LU
        gap = int(np.max(np.abs(self.k1 - self.k0))) if len(self.k0) else 0
        self.banded = gap <= _MAX_BANDED_GAP
        self.band = 6 * gap + 5
        # diagonal pose blocks (N * 36) from pose priors, both ends of odometry, readings
        e36, e6 = np.arange(36), np.arange(6)
        self.diag_idx = np.concatenate(
            [(36 * k[:, None] + e36).ravel() for k in (self.prior_k, self.k0, self.k1, rd.k)]
        )
        self.grad_idx = np.concatenate(
            [(6 * k[:, None] + e6).ravel() for k in (self.prior_k, self.k0, self.k1, rd.k)]
        )
        # pose-dense coupling (6N * D): reading r's pose rows times its dense columns
        if self.summed:  # every column: reading r -> pose k(r) as a sparse (N, R) selection
            n_r = len(rd.k)
            self.select = scipy.sparse.csr_matrix(
                (np.ones(n_r), (rd.k, np.arange(n_r))), shape=(n, n_r)
            )
        else:
            cols = 4 * rd.j[:, None] + np.arange(4)[None, :]  # (R, 4)
            if self.estimate_n:
                cols = np.concatenate([cols, np.full((len(rd.k), 1), dim - 1)], axis=1)
            self.cols = cols
            self.hpl_idx = (
                ((6 * rd.k[:, None] + e6)[:, :, None] * dim) + cols[:, None, :]
            ).ravel()  # (R, 6, C)
            self.hll_idx = (cols[:, :, None] * dim + cols[:, None, :]).ravel()  # (R, C, C)
            self.gl_idx = cols.ravel()
        if self.banded:
            a, b = np.tril_indices(6)
            base = 6 * np.arange(n)[:, None]
            n6 = 6 * n
            self.tril = (a, b)
            diag_ab = ((a - b) * n6 + base + b).ravel()  # ab[a - b, 6k + b] = D_k[a, b]
            hi, lo = np.maximum(self.k0, self.k1), np.minimum(self.k0, self.k1)
            aa, bb = np.meshgrid(e6, e6, indexing="ij")
            r_ = 6 * hi[:, None, None] + aa
            c_ = 6 * lo[:, None, None] + bb
            self.ab_idx = np.concatenate([diag_ab, ((r_ - c_) * n6 + c_).ravel()])
            self.odo_up = self.k1 > self.k0  # then the block H[k1, k0] is the lower one
        lp = problem.landmark_priors
        sig = np.concatenate(
            [np.repeat(lp.position_sigma_m[:, None], 3, axis=1), lp.strength_sigma_db[:, None]],
            axis=1,
        ).reshape(-1)
        mean = np.concatenate([lp.position_m, lp.strength_db[:, None]], axis=1).reshape(-1)
        if problem.path_loss is not None:
            sig = np.append(sig, problem.path_loss.sigma)
            mean = np.append(mean, problem.path_loss.mean)
        self.prior_w = 1.0 / sig**2  # 0 for no prior (sigma inf)
        self.prior_mean = mean

    # -- the pose block -------------------------------------------------------------------
    def _pose_blocks(self, diag: np.ndarray, off: np.ndarray):
        """Hpp from diagonal blocks (N, 6, 6) and odometry blocks H[k1, k0] (M, 6, 6): banded
        lower storage (band + 1, 6N), or a sparse matrix when the band would be too wide."""
        n6 = 6 * self.n_poses
        if self.banded:
            a, b = self.tril
            low = np.where(self.odo_up[:, None, None], off, np.swapaxes(off, 1, 2))
            band_vals = np.concatenate([diag[:, a, b].ravel(), low.ravel()])
            ab = np.bincount(self.ab_idx, band_vals, minlength=(self.band + 1) * n6)
            return np.asfortranarray(ab.reshape(self.band + 1, n6))
        base = 6 * np.arange(self.n_poses)
        ii, jj = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
        rows: list[np.ndarray] = [(base[:, None, None] + ii).ravel()]
        cols: list[np.ndarray] = [(base[:, None, None] + jj).ravel()]
        vals: list[np.ndarray] = [diag.ravel()]
        for r0, c0, blk in ((self.k1, self.k0, off), (self.k0, self.k1, np.swapaxes(off, 1, 2))):
            rows.append((6 * r0[:, None, None] + ii).ravel())
            cols.append((6 * c0[:, None, None] + jj).ravel())
            vals.append(blk.ravel())
        return scipy.sparse.csc_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n6, n6)
        )

    def pose_matvec(self, hpp, v: np.ndarray) -> np.ndarray:
        if self.banded:
            return scipy.linalg.blas.dsbmv(self.band, 1.0, hpp, v, lower=1)
        return hpp @ v

    # -- error and linearisation ----------------------------------------------------------
    def _dense_prior(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        r = x - self.prior_mean
        return 0.5 * float(np.sum(self.prior_w * r * r)), self.prior_w * r

    def _pose_residuals(self, pt: _Point) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if pt.pose_residuals is None:
            ep, _ = se3.prior_residual(
                pt.R[self.prior_k], pt.t[self.prior_k], self.prior_R, self.prior_t, jacobian=False
            )
            eo, relR, relt = se3.between_parts(
                pt.R[self.k0], pt.t[self.k0], pt.R[self.k1], pt.t[self.k1], self.odo_R, self.odo_t
            )
            pt.pose_residuals = (ep, eo, relR, relt)
        return pt.pose_residuals

    def error(self, pt: _Point) -> float:
        """The total error (0.5 chi^2 with robust losses) at pt."""
        lin = linearize_rssi(
            self.problem,
            pt.matrices(),
            pt.lm[:, :3],
            pt.lm[:, 3],
            jacobians=False,
            n=pt.n,
            measurement=self.measurement,
        )
        ep, eo, _, _ = self._pose_residuals(pt)
        chi = np.einsum("pa,pab,pb->", ep, self.prior_info, ep)
        chi += np.einsum("pa,pab,pb->", eo, self.odo_info, eo)
        return float(lin.loss.sum()) + 0.5 * float(chi) + self._dense_prior(pt.dense())[0]

    def linearize(self, pt: _Point) -> _Step:
        """The Gauss-Newton system at pt."""
        n, dim = self.n_poses, self.dim
        lin = linearize_rssi(
            self.problem,
            pt.matrices(),
            pt.lm[:, :3],
            pt.lm[:, 3],
            n=pt.n,
            measurement=self.measurement,
        )
        # pose priors and odometry: J^T Lambda J and J^T Lambda e
        ep, eo, relR, relt = self._pose_residuals(pt)
        Jp = se3.log_derivative(ep)
        J0, J1 = se3.between_jacobians(eo, relR, relt)
        JptL = np.swapaxes(Jp, 1, 2) @ self.prior_info
        J0tL = np.swapaxes(J0, 1, 2) @ self.odo_info
        J1tL = np.swapaxes(J1, 1, 2) @ self.odo_info
        res, dp = lin.residual, lin.d_pose
        if self.summed:  # (R, J, 4) -> (R, 4 J): [L(0), A(0), L(1), ...]
            rows = [
                np.concatenate([lin.d_landmark, lin.d_strength[:, :, None]], axis=2).reshape(
                    len(res), -1
                )
            ]
        else:
            rows = [lin.d_landmark, lin.d_strength[:, None]]
        if self.estimate_n:
            rows.append(lin.d_n[:, None])
        dense = np.concatenate(rows, axis=1)  # (R, C): reading r's rows on its dense columns
        diag_vals = np.concatenate(
            [
                (JptL @ Jp).ravel(),
                (J0tL @ J0).ravel(),
                (J1tL @ J1).ravel(),
                (dp[:, :, None] * dp[:, None, :]).ravel(),
            ]
        )
        diag = np.bincount(self.diag_idx, diag_vals, minlength=36 * n).reshape(n, 6, 6)
        grad_vals = np.concatenate(
            [
                np.einsum("pab,pb->pa", JptL, ep).ravel(),
                np.einsum("pab,pb->pa", J0tL, eo).ravel(),
                np.einsum("pab,pb->pa", J1tL, eo).ravel(),
                (dp * res[:, None]).ravel(),
            ]
        )
        gp = np.bincount(self.grad_idx, grad_vals, minlength=6 * n)
        off = J1tL @ J0  # H[k1, k0]
        _, prior_grad = self._dense_prior(pt.dense())
        if self.summed:
            prod = (dp[:, :, None] * dense[:, None, :]).reshape(len(res), 6 * dim)
            hpl = np.asarray(self.select @ prod).reshape(6 * n, dim)
            hll = dense.T @ dense + np.diag(self.prior_w)
            gl = dense.T @ res + prior_grad
        else:
            hpl = np.bincount(
                self.hpl_idx, (dp[:, :, None] * dense[:, None, :]).ravel(), minlength=6 * n * dim
            ).reshape(6 * n, dim)
            hll = np.bincount(
                self.hll_idx,
                (dense[:, :, None] * dense[:, None, :]).ravel(),
                minlength=dim * dim,
            ).reshape(dim, dim) + np.diag(self.prior_w)
            gl = (
                np.bincount(self.gl_idx, (dense * res[:, None]).ravel(), minlength=dim) + prior_grad
            )
        return _Step(self, gp, gl, self._pose_blocks(diag, off), hpl, hll)


def _dogleg(step: _Step, gn: tuple[np.ndarray, np.ndarray], radius: float, cauchy: list):
    """Powell's dogleg point of radius on the path 0 -> Cauchy point -> gn (Gauss-Newton);
    the Cauchy point is computed (and kept in cauchy) only when gn is too long."""
    gv = np.concatenate(gn)
    n_gn = float(np.linalg.norm(gv))
    if n_gn <= radius:
        return gn
    if not cauchy:
        cauchy.append(np.concatenate(step.cauchy()))
    sd = cauchy[0]
    n_sd = float(np.linalg.norm(sd))
    if n_sd >= radius:
        out = sd * (radius / n_sd)
    else:  # |sd + tau (gn - sd)| = radius, tau in [0, 1]
        diff = gv - sd
        a = diff @ diff
        b = 2.0 * sd @ diff
        c = n_sd * n_sd - radius * radius
        tau = (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
        out = sd + tau * diff
    m = len(gn[0])
    return out[:m], out[m:]


def solve(problem: BatchProblem, config: BatchSolverConfig | None = None) -> BatchSolution:
    """Minimise the problem's error from its initial values (Powell's dogleg over
    Gauss-Newton on the vectorised linearisation); marginal covariances at the optimum.

    A heteroscedastic model (problem.model.sigma_near_db > 0) is solved by iteratively
    reweighted rounds: the first with the problem's reading sigmas (those fixed on arrival),
    then each reading's sigma is re-evaluated at the solution (:func:`reading_sigmas`: the
    sensor-landmark distance and the trace of the landmark's marginal covariance) and the
    problem solved again from it, up to config.weight_rounds solves or until no sigma
    changes; the covariances are those of the last solve, at the final weights. Within one
    solve the weights are constants (a sigma inside the error function would pull the
    sources toward where readings weigh less)."""
    cfg = config if config is not None else BatchSolverConfig()
    if cfg.blas_threads is None:
        return _solve_reweighted(problem, cfg)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=cfg.blas_threads, user_api="blas"):
        return _solve_reweighted(problem, cfg)


def sensor_positions(problem: BatchProblem, world_T_ee: np.ndarray) -> np.ndarray:
    """Each reading's sensor position (R, 3) [m] at fingertip poses world_T_ee (N, 4, 4)."""
    rd = problem.readings
    t_m = problem.ee_T_sensor[rd.i, :3, 3]
    return np.einsum("rab,rb->ra", world_T_ee[rd.k, :3, :3], t_m) + world_T_ee[rd.k, :3, 3]


def reading_sigmas(
    problem: BatchProblem, solution: BatchSolution, measurement: str = "one"
) -> np.ndarray:
    """Each reading's factor sigma (R,) [dB] at a solution: the model's factor_sigma_at at
    the distance from its sensor to its landmark (measurement "sum": to the nearest landmark)
    and that landmark's position variance (trace of its marginal covariance; inf when the
    marginal failed: the far sigma), rounded up as the online graph rounds
    (oio_slam.estimation.common.reading_sigmas_db)."""
    from oio_slam.estimation.common import reading_sigmas_db

    rd = problem.readings
    sensors = sensor_positions(problem, solution.world_T_ee)
    j = rd.j
    if measurement == "sum" and len(solution.landmarks_m):
        off = solution.landmarks_m[None, :, :] - sensors[:, None, :]
        j = np.argmin(np.einsum("rjk,rjk->rj", off, off), axis=1)
    diff = sensors - solution.landmarks_m[j]
    d = np.sqrt(np.einsum("ra,ra->r", diff, diff))
    var = np.trace(solution.landmark_covariances_m2, axis1=1, axis2=2)[j]
    var = np.where(np.isfinite(var), var, np.inf)
    return np.asarray(reading_sigmas_db(problem.model, d, var, rd.still_s), dtype=np.float64)


def _solve_reweighted(problem: BatchProblem, cfg: BatchSolverConfig) -> BatchSolution:
    sol = _solve(problem, cfg)
    if not problem.model.heteroscedastic:
        return sol
    import dataclasses

    sigma = problem.reading_sigma_db
    for _ in range(cfg.weight_rounds - 1):
        new = reading_sigmas(problem, sol, cfg.measurement)
        if sigma is not None and np.array_equal(new, sigma):
            break
        sigma = new
        problem = dataclasses.replace(
            problem,
            world_T_ee=sol.world_T_ee,
            landmarks_m=sol.landmarks_m,
            strengths_db=sol.strengths_db,
            path_loss=(
                None
                if problem.path_loss is None or sol.path_loss_n is None
                else dataclasses.replace(problem.path_loss, initial=sol.path_loss_n)
            ),
            reading_sigma_db=sigma,
        )
        sol = _solve(problem, cfg)
    return sol


def _solve(problem: BatchProblem, cfg: BatchSolverConfig) -> BatchSolution:
    sysm = _System(problem, cfg.measurement)
    pl = problem.path_loss
    pt = _Point(
        problem.world_T_ee[:, :3, :3].copy(),
        problem.world_T_ee[:, :3, 3].copy(),
        np.concatenate([problem.landmarks_m, problem.strengths_db[:, None]], axis=1),
        None if pl is None else pl.initial,
    )
    radius = cfg.initial_radius
    iterations = 0
    converged = False
    accepted = False
    err = err0 = sysm.error(pt)
    st = sysm.linearize(pt)
    while True:
        iterations += 1
        gn = st.gauss_newton()
        n_gn = float(math.sqrt(gn[0] @ gn[0] + gn[1] @ gn[1]))
        if radius is None:
            radius = n_gn
        cauchy: list[np.ndarray] = []
        accepted = False
        while radius >= cfg.min_radius:
            dp, dl = _dogleg(st, gn, radius, cauchy)
            predicted = st.decrease(dp, dl)
            cand = pt.retract(dp.reshape(-1, 6), dl)
            new_err = sysm.error(cand)
            actual = err - new_err
            step_norm = float(math.sqrt(dp @ dp + dl @ dl))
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
                pt, err = cand, new_err
                accepted = True
                converged = actual <= cfg.relative_tol * max(err + actual, 1e-300)
                break
            radius = 0.5 * step_norm
        if not accepted:
            converged = True  # no descent at any radius: at a minimum
        if converged or iterations >= cfg.max_iterations:
            break
        st = sysm.linearize(pt)
    if accepted:  # marginals at the optimum: the system a next step would solve
        st = sysm.linearize(pt)
    covs = np.full((sysm.n_lm, 3, 3), math.inf)
    a_sig = np.full(sysm.n_lm, math.inf)
    n_sig: float | None = None
    dense_cov: np.ndarray | None = None
    if sysm.dim:
        try:
            cov = st.covariance()
        except np.linalg.LinAlgError as e:
            logger.warning("batch solver: landmark marginals failed: %s", e)
        else:
            dense_cov = cov
            for j in range(sysm.n_lm):
                c4 = cov[4 * j : 4 * j + 4, 4 * j : 4 * j + 4]
                covs[j] = c4[:3, :3]
                a_sig[j] = math.sqrt(max(c4[3, 3], 0.0))
            if sysm.estimate_n:
                n_sig = math.sqrt(max(cov[-1, -1], 0.0))
    logger.debug("batch solver: %d iterations, error %.6g -> %.6g", iterations, err0, err)
    return BatchSolution(
        pt.matrices(),
        pt.lm[:, :3].copy(),
        pt.lm[:, 3].copy(),
        covs,
        a_sig,
        iterations,
        float(err0),
        float(err),
        converged,
        pt.n,
        n_sig,
        dense_cov,
    )


# -- from what an online estimator recorded ---------------------------------------------
def _covariance(f: gtsam.NoiseModelFactor) -> np.ndarray:
    # gtsam's stub types noiseModel() as the Base class; these factors carry Gaussian models
    return np.asarray(f.noiseModel().covariance(), dtype=np.float64)  # type: ignore[attr-defined]


def problem_from_recording(graph: OlfactoryGraph, measurement: str = "one") -> BatchProblem:
    """The batch problem of what a recording OlfactoryGraph (record=True) has seen: its
    recorded initial values, pose priors, odometry, landmark and strength priors and RSSI
    readings, minus the pruned mirror hypotheses (the graph BatchEstimator.graph() builds, as
    arrays), with the config's RSSI model and robust kernel.

    measurement "sum" (the problem a summed solve takes): each group's leading hypothesis
    only (LandmarkManager.leaders; its live siblings are alternatives for the same source,
    which a sum would count twice), and each reading once: the online graph gives every
    live hypothesis of a group its own copy, and a group's readings all reach its leader."""
    if not graph.record:
        raise EstimationError("batch solver: the graph was not recording; use record=True")
    if measurement not in BATCH_MEASUREMENTS:
        raise ConfigError(
            f"batch solver: measurement must be one of {BATCH_MEASUREMENTS}, got {measurement!r}"
        )
    cfg = graph.config
    rec = graph.recorded_initial
    pruned = set(graph.pruned)
    if measurement == "sum":
        leaders = graph.manager.leaders()
        pruned |= {
            key_index(key)
            for key in rec.keys()  # noqa: SIM118 - gtsam.Values
            if key_char(key) == "l" and key_index(key) not in leaders
        }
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
    path_loss: PathLossPrior | None = None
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
        elif isinstance(f, gtsam.PriorFactorVector) and f.keys()[0] == N_KEY:
            n0 = float(rec.atVector(N_KEY)[0])
            sigma = math.sqrt(_covariance(f)[0, 0])
            path_loss = PathLossPrior(n0, float(f.prior()[0]), sigma)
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
    if measurement == "sum":
        seen: set[tuple[int, int]] = set()
        unique = []
        for r in readings:
            if (r.k, r.i) not in seen:
                seen.add((r.k, r.i))
                unique.append(r)
        if len(unique) < len(readings):
            logger.info(
                "batch solver: %d duplicate (step, sensor) readings; each kept once",
                len(readings) - len(unique),
            )
        readings = unique
    rk = np.array([kpos[r.k] for r in readings], dtype=np.int64)
    rj = np.array([jpos[r.j] for r in readings], dtype=np.int64)
    ri = np.array([r.i for r in readings], dtype=np.int64)
    rz = np.array([r.rssi for r in readings], dtype=np.float64)
    rs = np.array([r.still_s for r in readings], dtype=np.float64)
    sigmas = (
        np.array([r.sigma_db for r in readings], dtype=np.float64)
        if cfg.rssi.heteroscedastic
        else None
    )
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
        readings=RssiReadings(rk, rj, ri, rz, rs),
        ee_T_sensor=np.array([m.matrix() for m in cfg.mounts]),
        landmarks_m=lms,
        strengths_db=strengths,
        landmark_priors=LandmarkPriors(lp_pos, lp_sig, sp_mean, sp_sig),
        model=cfg.rssi,
        robust_kernel=cfg.robust.kernel,
        robust_k=cfg.robust_factor_k,
        pose_ids=np.array(ks, dtype=np.int64),
        landmark_ids=np.array(js, dtype=np.int64),
        path_loss=path_loss if cfg.isam2.estimate_n else None,
        reading_sigma_db=sigmas,
    )


def factor_graph(problem: BatchProblem) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The same problem as a gtsam graph of per-reading RSSI CustomFactors
    (oio_slam.factors.rssi_factor on X(k), L(j), A(j)[, N], k and j positions in the problem)
    with the problem's model, compiled pose priors and odometry, landmark / strength priors
    (and the n prior), with its initial values: the reference the vectorised solver
    reproduces (one solve: at the problem's reading sigmas)."""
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
    noises: dict[float, gtsam.noiseModel.Base] = {}
    sig = problem.reading_sigma_db
    mounts = [gtsam.Pose3(m) for m in problem.ee_T_sensor]
    extra: tuple[int, ...] = ()
    pl = problem.path_loss
    if pl is not None:
        extra = (N_KEY,)
        values.insert(N_KEY, np.array([pl.initial]))
        if math.isfinite(pl.sigma):
            g.add(
                gtsam.PriorFactorVector(
                    N_KEY, np.array([pl.mean]), gtsam.noiseModel.Isotropic.Sigma(1, pl.sigma)
                )
            )
    rd = problem.readings
    for q, (k, j, i, z) in enumerate(
        zip(rd.k.tolist(), rd.j.tolist(), rd.i.tolist(), rd.z_db.tolist(), strict=True)
    ):
        nq = noise
        if sig is not None:  # per-reading sigmas: one noise model per distinct value
            s_q = float(sig[q])
            if s_q not in noises:
                noises[s_q] = robust_noise(s_q, kernel, problem.robust_k)  # type: ignore[arg-type]
            nq = noises[s_q]
        g.add(rssi_factor((X(k), L(j), A(j), *extra), z, model, nq, mounts[i]))
    return g, values
