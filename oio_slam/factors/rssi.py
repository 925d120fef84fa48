"""Our RSSI factor: the log-distance model with the source strength as a variable.

    rssi = A - 10 n log10(d_eff),   d = |world_T_ee * ee_t_sensor - world_t_source|  [m]

with the calibrated :class:`oio_slam.models.rssi.RssiModel` (its n, near field d_eff, clamp and
detection level); every number of the model comes from that one object.

Variables: pose X(k) (Pose3, or Pose2 for planar datasets), landmark L(j) (Point3 / Point2),
source strength A(j) (a 1-vector [dB]) and optionally the path-loss exponent n (a 1-vector).
Residual (1,) [dB] = predicted - measured. Jacobians are analytic, chained from GTSAM's own
compose/range H-argument overloads.

An unknown multiplicative range bias s (r = s d) is the same model with n = 1:
-10 log10(r) = -10 log10(s) - 10 log10(d), so A = -10 log10(s); see oio_slam.io.plaza.

Near field (optional, model.near_field_m = d0 > 0): a real plume source has a finite size and the
concentration saturates in its core, so the model uses d_eff = sqrt(d^2 + d0^2) in place of d,

    rssi = A - 10 n log10(d_eff),   d rssi / d d = -10 n / ln10 * d / d_eff^2,

which bounds the geometric gradient by 10 n / (ln10 * 2 d0) (at d = d0) instead of letting
10 n / (ln10 d) explode when the nose sits on the source. d0 = 0 is the plain model.

Non-detections (optional, model.censor_db = c): a reading at or below the sensor's detection level
(no odour: the RSSI sits at the floor) says only "the predicted RSSI here is at most c", not
"the source is far". Such a censored reading (z <= c, decided from the factor's own measured
value) gets the one-sided (Tobit-like hinge) residual

    e = max(0, pred - c),   pred = A - 10 n log10(d_eff),

zero with zero Jacobians while the model predicts no detection there, and the usual residual
pred - c with the usual Jacobians when the landmark predicts a detectable signal. Robust
kernels act on it like on any residual (RssiModel.residual). censor_db None: every reading is
exact.

Correlated residuals (model.residual_model = "ar1", see RssiModel.ar1_phi): the residuals of
consecutive detected readings form an AR(1) sequence, r_n = phi r_(n-1) + w_n. Of the two
standard exact treatments, a bias state per reading linked by b_n = phi b_(n-1) + w (one
variable per reading, marginalised with its pose into a linear prior on the landmark: the
frozen linearisation the online window avoids) and prewhitening, these factors prewhiten:
:func:`rssi_ar1_factor` has the residual r_n - c r_m [dB] (c = phi^(n - m), 1-sigma
sigma_db sqrt(1 - c^2) in its noise model), on (X_n, L, A[, N]) with the previous reading m's
sensor position held fixed at its estimate. Its pose is known to about 1 mm and enters only
through r_m, whose position gradient times that is below 0.1 dB against an innovation sigma of
several dB; so the factor keeps the keys of the per-reading factor (the online window's freeze
and rebuild treat both alike) and r_m is still relinearised at the current landmark, A and n.
:func:`rssi_ar1_batch_factor` is its chunk form (per-row sigma and coefficient; c = 0 rows are
chain starts or non-detections).

A residual sigma that grows with distance (model.sigma_near_db > 0, RssiModel.sigma_at): the
factors do not evaluate it. Each reading's sigma is a weight the estimator fixes when the
reading arrives (in the noise model of :func:`rssi_factor`, per row in :func:`rssi_batch_factor`):
a sigma that moved with the landmark inside the error function would pull the estimate toward
distances where readings weigh less.

Fewer Python calls (GTSAM copies the Values into each, and its dogleg step evaluates every
factor at the linearisation point and at the trial point on each iSAM2 update):
:func:`rssi_pose_factor` is every reading of one pose (:class:`PoseReadings`) as one factor,
with the stacked Gaussian factor and the summed error of their :func:`rssi_factor`'s.

Degenerate case: below model.min_range_m the effective range is clamped and the geometric Jacobians
are zero (the direction to a coincident source is undefined); the residual stays finite. With
d0 >= min_range_m the clamp never acts and d = 0 gives a finite residual and zero Jacobians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import gtsam
import numpy as np

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.factors.noise import ROBUST_KERNELS
from oio_slam.factors.robust import kernel_loss, kernel_weight
from oio_slam.models.rssi import RssiModel

_TEN_OVER_LN10 = 10.0 / math.log(10.0)
_HALF_OVER_LN10 = 0.5 / math.log(10.0)

RssiKeys = tuple[int, ...]  # (X, L, A) or (X, L, A, N) per reading; (L, A) or (L, A, N) per chunk


def _keys(keys: RssiKeys, sizes: tuple[int, int], what: str) -> tuple[int, ...]:
    k = tuple(int(x) for x in keys)
    if len(k) not in sizes:
        raise MeasurementError(f"{what} needs {sizes[0]} keys (or {sizes[1]} with n), got {len(k)}")
    return k


def _sensor_range(
    world_T_ee: gtsam.Pose3, ee_T_sensor: gtsam.Pose3, lm: np.ndarray, jacobians: bool
) -> tuple[float, np.ndarray | None, np.ndarray | None]:
    """Range [m] from the sensor on the fingertip pose world_T_ee to the landmark lm, with
    its Jacobians (1, 6) in the pose and (1, 3) in the landmark when asked (else None)."""
    if not jacobians:
        return world_T_ee.compose(ee_T_sensor).range(lm), None, None
    Hc = np.zeros((6, 6), order="F")
    w_T_s = world_T_ee.compose(ee_T_sensor, Hc, None)
    Hs = np.zeros((1, 6), order="F")
    Hl = np.zeros((1, 3), order="F")
    d = w_T_s.range(lm, Hs, Hl)
    return d, Hs @ Hc, Hl


def _check_kernel(kernel: str, kernel_k: float) -> None:
    if kernel not in ROBUST_KERNELS:
        raise ConfigError(f"robust kernel must be one of {ROBUST_KERNELS}, got {kernel!r}")
    if not (math.isfinite(kernel_k) and kernel_k > 0.0):
        raise ConfigError(f"the robust kernel width must be finite and > 0, got {kernel_k}")


class _LastEvals:
    """The last two evaluations of one factor's error function: their inputs (the values of
    its variables), residuals and Jacobians (None: evaluated without). GTSAM's dogleg step
    evaluates the whole graph's error at the linearisation point and at the trial point on
    every iSAM2 update; a factor's inputs at the linearisation point repeat from its
    linearisation or the previous update. The error functions are pure, so a repeat returns
    the stored result."""

    __slots__ = ("entries",)

    def __init__(self) -> None:
        # (inputs, residual, jacobians or None), the most recent first
        self.entries: list[tuple[tuple, np.ndarray, list[np.ndarray] | None]] = []

    def lookup(self, inputs: tuple, H: list | None) -> np.ndarray | None:
        """The stored residual for inputs (with Jacobians when H asks for them, filling H),
        or None."""
        for got, residual, jacobians in self.entries:
            if got == inputs:
                if H is None:
                    return residual
                if jacobians is None:
                    return None
                for i, h in enumerate(jacobians):
                    H[i] = h
                return residual
        return None

    def store(
        self, inputs: tuple, residual: np.ndarray, H: list | None, jacobians: list[np.ndarray]
    ) -> np.ndarray:
        """Keep this evaluation (jacobians: the ones computed, when H asked for them) and fill
        H from it; returns residual. The arrays are our own: GTSAM's H holds its matrices."""
        if H is not None:
            for i, h in enumerate(jacobians):
                H[i] = h
        entry = (inputs, residual, None if H is None else jacobians)
        self.entries = [entry] + [e for e in self.entries[:2] if e[0] != inputs][:1]
        return residual


def _pose3_sensor_range(
    world_T_ee: np.ndarray, ee_t_sensor: tuple[float, float, float], lm: np.ndarray
) -> tuple[float, tuple[float, ...], tuple[float, ...]]:
    """Range d [m] from the sensor at ee_t_sensor (3,) [m] on the fingertip pose (its 4x4
    matrix) to the landmark lm (3,) [m], with the unit direction u = (lm - sensor) / d in the
    world frame and R^T u in the fingertip frame (zeros at d = 0). In floats: a handful of
    products cost less than GTSAM's compose and range calls. With GTSAM's right perturbation
    of the pose (rotation then translation), d range / d pose = [(R^T u) x ee_t_sensor,
    -(R^T u)] and d range / d lm = u."""
    return _range_terms(world_T_ee.ravel()[:12].tolist(), ee_t_sensor, lm.tolist())


def _rssi_error(
    model: RssiModel,
    z: float,
    ee_T_sensor: gtsam.Pose3 | None,
    ee_t_sensor: tuple[float, float, float] | None,
    keys: tuple[int, ...],
    last: _LastEvals,
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    """Residual (1,) [dB] of one reading z on keys (X, L, A[, N]) and its Jacobians
    (ee_t_sensor: the translation of ee_T_sensor, as floats)."""
    A = float(v.atVector(keys[2])[0])
    n = float(v.atVector(keys[3])[0]) if len(keys) == 4 else None
    if ee_T_sensor is None:  # planar: Pose2 / Point2
        pose2 = v.atPose2(keys[0])
        lm = v.atPoint2(keys[1])
        inputs: tuple = (pose2.x(), pose2.y(), pose2.theta(), lm.tobytes(), A, n)
    else:
        world_T_ee = v.atPose3(keys[0]).matrix()
        lm = v.atPoint3(keys[1])
        inputs = (world_T_ee.tobytes(), lm.tobytes(), A, n)
    stored = last.lookup(inputs, H)
    if stored is not None:
        return stored
    Hx: np.ndarray | None = None
    Hl: np.ndarray | None = None
    if ee_T_sensor is None:
        if H is None:
            d = pose2.range(lm)
        else:
            Hx = np.zeros((1, 3), order="F")
            Hl = np.zeros((1, 2), order="F")
            d = pose2.range(lm, Hx, Hl)
    else:
        assert ee_t_sensor is not None  # rssi_factor sets both
        d, u, ub = _pose3_sensor_range(world_T_ee, ee_t_sensor, lm)
    e, de_dpred = model.residual(model.predict(float(d), A, n=n), z)
    J: list[np.ndarray] = []
    if H is not None:
        dims = (3, 2, 1, 1) if ee_T_sensor is None else (6, 3, 1, 1)  # tangent dims of X, L, A, N
        if de_dpred == 0.0:  # a non-detection where none is predicted: no information
            J = [np.zeros((1, dim)) for dim in dims[: len(keys)]]
            return last.store(inputs, np.zeros(1), H, J)
        dedd = model.slope(float(d), n=n)
        if ee_T_sensor is None:
            assert Hx is not None and Hl is not None
            J = [dedd * Hx, dedd * Hl, np.ones((1, 1))]
        else:
            assert ee_t_sensor is not None  # rssi_factor sets both
            m0, m1, m2 = ee_t_sensor
            J = [
                np.array(
                    [
                        [
                            dedd * (ub[1] * m2 - ub[2] * m1),
                            dedd * (ub[2] * m0 - ub[0] * m2),
                            dedd * (ub[0] * m1 - ub[1] * m0),
                            -dedd * ub[0],
                            -dedd * ub[1],
                            -dedd * ub[2],
                        ]
                    ]
                ),
                np.array([[dedd * u[0], dedd * u[1], dedd * u[2]]]),
                np.ones((1, 1)),
            ]
        if len(keys) == 4:
            J.append(np.array([[-10.0 * model.log10_d_eff(float(d))]]))
    elif de_dpred == 0.0:
        return last.store(inputs, np.zeros(1), H, J)
    return last.store(inputs, np.array([e]), H, J)


def rssi_factor(
    keys: RssiKeys,
    rssi_db: float,
    model: RssiModel,
    noise: gtsam.noiseModel.Base,
    ee_T_sensor: gtsam.Pose3 | None = None,
) -> gtsam.CustomFactor:
    """A CustomFactor for one RSSI reading rssi_db [dB] on keys (X, L, A) or (X, L, A, N).

    model: the RSSI model (n unless N is a key, near field, clamp, detection level: a reading
    at or below model.censor_db is a non-detection with the one-sided residual).
    noise: its noise model (e.g. robust_noise(model.factor_sigma_db, ...); with a
    heteroscedastic model, the reading's sigma as fixed on arrival,
    oio_slam.estimation.common.reading_sigma_db).
    ee_T_sensor: sensor mount on the fingertip (Pose3 poses); None for Pose2/Point2 graphs.
    """
    k = _keys(keys, (3, 4), "rssi_factor")
    if not math.isfinite(rssi_db):
        raise MeasurementError(f"rssi must be finite, got {rssi_db}; drop this observation")
    mount_t: tuple[float, float, float] | None = None
    if ee_T_sensor is not None:
        tx, ty, tz = (float(x) for x in ee_T_sensor.translation())
        mount_t = (tx, ty, tz)
    error = partial(_rssi_error, model, float(rssi_db), ee_T_sensor, mount_t, k, _LastEvals())
    return gtsam.CustomFactor(noise, list(k), error)


def _rssi_batch_error(
    model: RssiModel,
    p: np.ndarray,
    pT: np.ndarray,
    z: np.ndarray,
    kernel: str,
    kernel_k: float,
    sigma: np.ndarray | None,
    keys: tuple[int, ...],
    last: _LastEvals,
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    """Whitened residuals (M,) of M readings z at sensor positions p (M, 3) on keys (L, A[, N]),
    each whitened by its sigma (M,) [dB] (None: model.factor_sigma_db). pT: p.T, contiguous
    (3, M): the squared ranges by columns (a sum along the rows' axis of length 3 costs an
    order of magnitude more; the sum is the same, term by term)."""
    lm = v.atPoint3(keys[0])
    A_ = float(v.atVector(keys[1])[0])
    n = float(v.atVector(keys[2])[0]) if len(keys) == 3 else None
    inputs = (lm.tobytes(), A_, n)
    stored = last.lookup(inputs, H)
    if stored is not None:
        return stored
    sigma_db = model.factor_sigma_db if sigma is None else sigma
    dx, dy, dz = lm[0] - pT[0], lm[1] - pT[1], lm[2] - pT[2]
    d_sq = dx * dx + dy * dy + dz * dz
    r, dr = model.residual(model.predict_sq(d_sq, A_, n=n), z)
    e = r / sigma_db
    # rows a non-detection explains (dr = 0): no residual, no gradient
    sw = np.where(dr > 0.0, np.sqrt(kernel_weight(e, kernel, kernel_k)), 0.0)
    J: list[np.ndarray] = []
    if H is not None:
        m = len(z)
        J = [
            (sw / sigma_db)[:, None] * model.gradient(lm - p, n=n),
            (sw / sigma_db).reshape(m, 1),
        ]
        if len(keys) == 3:
            J.append((sw * (-10.0 * model.log10_d_eff_sq(d_sq)) / sigma_db).reshape(m, 1))
    return last.store(inputs, sw * e, H, J)


def rssi_batch_factor(
    keys: RssiKeys,
    sensor_positions_m: np.ndarray,
    rssi_db: np.ndarray,
    model: RssiModel,
    kernel: str = "huber",
    kernel_k: float = 2.0,
    sigma_db: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """M RSSI readings from known sensor positions (M, 3) [m] as one factor on keys (L, A) or
    (L, A, N); residual (M,) whitened by model.factor_sigma_db, or row by row by sigma_db
    (M,) [dB] (a heteroscedastic model: each reading's sigma as fixed when it arrived).

    Used for observations whose fingertip pose has left the online window: the pose is then
    known to ~1 mm, far below the range noise, so its reading keeps informing the landmark
    nonlinearly (relinearised at the current landmark estimate) instead of being frozen into
    a linear marginal. Robust kernels (huber, tukey, gaussian; width kernel_k in each row's
    factor sigma) act per row (IRLS weights, as GTSAM's Robust model). Rows at or below
    model.censor_db are non-detections with the one-sided residual (zero row, zero Jacobian
    while the model predicts no detection; the kernel weights the positive part).
    """
    k = _keys(keys, (2, 3), "rssi_batch_factor")
    p = np.array(sensor_positions_m, dtype=np.float64).reshape(-1, 3)
    z = np.array(rssi_db, dtype=np.float64).reshape(-1)
    if len(p) != len(z) or len(z) == 0:
        raise MeasurementError("rssi_batch_factor needs one position per reading, at least one")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(z))):
        raise MeasurementError("rssi_batch_factor: positions and readings must be finite")
    sig = None
    if sigma_db is not None:
        sig = np.array(sigma_db, dtype=np.float64).reshape(-1)
        if sig.shape != z.shape or not np.all(np.isfinite(sig) & (sig > 0.0)):
            raise MeasurementError("rssi_batch_factor: one finite sigma > 0 per reading")
    pT = np.ascontiguousarray(p.T)
    error = partial(
        _rssi_batch_error, model, p, pT, z, kernel, float(kernel_k), sig, k, _LastEvals()
    )
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(z)), list(k), error)


@dataclass(frozen=True, slots=True)
class _ChunkEval:
    """An evaluation of a chunk's first m rows at inputs (the values of its variables): the sum
    of their squared whitened residuals, and with Jacobians their Gram matrix
    gram = B^T B (D + 1, D + 1) of the rows B = [J | r] and its root (D + 1, D + 1)."""

    inputs: tuple
    m: int
    sumsq: float
    gram: np.ndarray | None = None
    root: np.ndarray | None = None


def _gram_root(gram: np.ndarray) -> np.ndarray:
    """A square matrix R with R^T R = gram (symmetric positive semi-definite): the Cholesky
    factor, or from the eigen-decomposition when gram is singular (fewer independent rows than
    columns)."""
    try:
        return np.linalg.cholesky(gram).T
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(gram)
        return np.sqrt(np.maximum(w, 0.0))[:, None] * V.T


class RssiChunk:
    """One landmark's RSSI readings at fixed sensor positions, growing over a trial, and the
    compressed factor over all of them so far on keys (L, A) or (L, A, N).

    The rows are those of :func:`rssi_batch_factor` (each reading whitened by its own sigma,
    the robust kernel per row, the one-sided residual of a non-detection). The factor's
    residual is not one row per reading but their exact square root of dimension D + 1 (D = 4,
    or 5 with N): with B = [J | r] the (M, D + 1) whitened rows at the linearisation point and
    R^T R = B^T B, the factor returns r_c = R[:, D] with Jacobian J_c = R[:, :D], so
    J_c^T J_c = J^T J, J_c^T r_c = J^T r and |r_c|^2 = |r|^2: the same Gaussian factor, the
    same error, at a size independent of M (GTSAM eliminates and copies D + 1 rows, not M).
    Without Jacobians the factor returns (|r|, 0, ...).

    Readings are appended (:meth:`extend`) and :meth:`factor` makes the factor over every row
    so far; the factors of one chunk share its evaluations: a longer factor evaluated where a
    shorter one was adds only the new rows' sums (the rows are independent given the
    variables), and a repeat of the same factor at the same inputs is free (the error
    functions are pure). The last few evaluations of each kind (with and without Jacobians)
    are kept.
    """

    _KEEP = 2  # evaluations kept of each kind (with and without Jacobians)

    def __init__(
        self,
        keys: RssiKeys,
        model: RssiModel,
        kernel: str = "huber",
        kernel_k: float = 2.0,
    ) -> None:
        self.keys = _keys(keys, (2, 3), "RssiChunk")
        _check_kernel(kernel, kernel_k)
        self.model = model
        self.kernel = kernel
        self.kernel_k = float(kernel_k)
        self.dim = 4 + (len(self.keys) == 3)  # tangent dimension of (L, A[, N])
        self.n_rows = 0
        self._pT = np.empty((3, 64))  # sensor positions by columns [m]
        self._z = np.empty(64)  # readings [dB]
        self._sigma = np.empty(64)  # factor sigmas [dB]
        self._evals: list[_ChunkEval] = []  # the most recent first

    def extend(
        self,
        sensor_positions_m: np.ndarray,
        rssi_db: np.ndarray,
        sigma_db: np.ndarray | None = None,
    ) -> None:
        """Append M readings: sensor positions (M, 3) [m], readings (M,) [dB], factor sigmas
        (M,) [dB] (None: model.factor_sigma_db)."""
        p = np.array(sensor_positions_m, dtype=np.float64).reshape(-1, 3)
        z = np.array(rssi_db, dtype=np.float64).reshape(-1)
        if len(p) != len(z) or len(z) == 0:
            raise MeasurementError("RssiChunk.extend needs one position per reading, at least one")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(z))):
            raise MeasurementError("RssiChunk.extend: positions and readings must be finite")
        if sigma_db is None:
            sig = np.full(len(z), self.model.factor_sigma_db)
        else:
            sig = np.array(sigma_db, dtype=np.float64).reshape(-1)
            if sig.shape != z.shape or not np.all(np.isfinite(sig) & (sig > 0.0)):
                raise MeasurementError("RssiChunk.extend: one finite sigma > 0 per reading")
        m0, m1 = self.n_rows, self.n_rows + len(z)
        if m1 > len(self._z):
            cap = max(2 * len(self._z), m1)
            self._pT = np.concatenate([self._pT[:, :m0], np.empty((3, cap - m0))], axis=1)
            self._z = np.concatenate([self._z[:m0], np.empty(cap - m0)])
            self._sigma = np.concatenate([self._sigma[:m0], np.empty(cap - m0)])
        self._pT[:, m0:m1] = p.T
        self._z[m0:m1] = z
        self._sigma[m0:m1] = sig
        self.n_rows = m1

    def factor(self) -> gtsam.CustomFactor:
        """The compressed factor over the rows so far (later rows do not change it)."""
        if self.n_rows == 0:
            raise MeasurementError("RssiChunk.factor: extend the chunk with readings first")
        error = partial(_rssi_chunk_error, self, self.n_rows)
        noise = gtsam.noiseModel.Unit.Create(self.dim + 1)
        return gtsam.CustomFactor(noise, list(self.keys), error)

    def evaluate(
        self, inputs: tuple, lm: np.ndarray, a: float, n: float | None, m: int, jacobians: bool
    ) -> _ChunkEval:
        """The evaluation of the first m rows at landmark lm (3,) [m], strength a [dB] and n
        (None: the model's), inputs their exact values; from a kept one where it can."""
        base: _ChunkEval | None = None
        for ev in self._evals:
            usable = ev.inputs == inputs and ev.m <= m and (ev.gram is not None or not jacobians)
            if usable and (base is None or ev.m > base.m):
                base = ev
        if base is not None and base.m == m:
            return base
        m0 = 0 if base is None else base.m
        sumsq, gram = self._rows(m0, m, lm, a, n, jacobians)
        if base is not None:
            sumsq += base.sumsq
            if gram is not None:
                gram += base.gram
        ev = _ChunkEval(inputs, m, sumsq, gram, None if gram is None else _gram_root(gram))
        self._keep(ev)
        return ev

    def _keep(self, ev: _ChunkEval) -> None:
        """Keep ev and the most recent others: _KEEP of each kind (with and without
        Jacobians), so the trial points of dogleg steps do not push out the evaluation at the
        linearisation point that the next, longer factor extends."""
        rest = [e for e in self._evals if not (e.inputs == ev.inputs and e.m <= ev.m)]
        with_j = [e for e in rest if e.gram is not None][: self._KEEP - (ev.gram is not None)]
        without = [e for e in rest if e.gram is None][: self._KEEP - (ev.gram is None)]
        self._evals = [ev] + with_j + without

    def _rows(
        self, m0: int, m1: int, lm: np.ndarray, a: float, n: float | None, jacobians: bool
    ) -> tuple[float, np.ndarray | None]:
        """Rows m0..m1: the sum of their squared whitened residuals, and with Jacobians their
        Gram matrix (D + 1, D + 1)."""
        model = self.model
        pT, z, sig = self._pT[:, m0:m1], self._z[m0:m1], self._sigma[m0:m1]
        diff = lm[:, None] - pT  # (3, M): landmark - sensor
        sq = diff * diff
        d_sq = sq[0] + sq[1]
        d_sq += sq[2]
        d2 = d_sq + model.near_field_m**2 if model.near_field_m > 0.0 else d_sq
        # log10(d_eff) through the natural log (twice as fast here; equal up to rounding)
        lg = np.maximum(d2, model.min_range_m**2)
        np.log(lg, out=lg)
        lg *= _HALF_OVER_LN10
        n_ = model.n if n is None else n
        pred = lg * (10.0 * n_)
        np.subtract(a, pred, out=pred)
        if model.censor_db is None:
            e = pred - z
            e /= sig
            if not jacobians and self.kernel == "huber":
                # sum of w e^2, w = min(1, k / |e|): e^2 within the kernel, k |e| beyond it
                np.abs(e, out=e)
                return float(e @ np.minimum(e, self.kernel_k)), None
            sw = np.sqrt(kernel_weight(e, self.kernel, self.kernel_k))
        else:
            r, dr = model.residual(pred, z)
            e = r / sig
            # rows a non-detection explains: no residual, no gradient
            sw = np.sqrt(kernel_weight(e, self.kernel, self.kernel_k)) * (dr > 0.0)
        rw = sw * e
        sumsq = float(rw @ rw)
        if not jacobians:
            return sumsq, None
        c = sw / sig
        B = np.empty((self.dim + 1, m1 - m0))
        clamped = d2 < model.min_range_m**2
        g = c * (-n_ * _TEN_OVER_LN10) / np.maximum(d2, model.min_range_m**2)
        if np.any(clamped):  # the direction to a coincident source is undefined
            g = g * ~clamped
        np.multiply(g, diff, out=B[0:3])
        B[3] = c
        if self.dim == 5:
            B[4] = c * (-10.0 * lg)
        B[self.dim] = rw
        return sumsq, B @ B.T


def _rssi_chunk_error(
    chunk: RssiChunk, m: int, this: gtsam.CustomFactor, v: gtsam.Values, H: list | None
) -> np.ndarray:
    """The compressed residual (D + 1,) of the chunk's first m rows and its Jacobians."""
    keys = chunk.keys
    lm = v.atPoint3(keys[0])
    a = float(v.atVector(keys[1])[0])
    n = float(v.atVector(keys[2])[0]) if len(keys) == 3 else None
    ev = chunk.evaluate((lm.tobytes(), a, n), lm, a, n, m, H is not None)
    if H is None:
        out = np.zeros(chunk.dim + 1)
        out[0] = math.sqrt(ev.sumsq)
        return out
    R = ev.root
    assert R is not None  # evaluate() computes it when Jacobians are asked for
    H[0] = R[:, 0:3]
    H[1] = R[:, 3:4]
    if chunk.dim == 5:
        H[2] = R[:, 4:5]
    return R[:, chunk.dim].copy()


def _fixed_range(lm: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
    """|lm - p| [m] and its Jacobian (3,) in lm (0 at a coincident point)."""
    diff = np.asarray(lm, dtype=np.float64) - p
    d = float(math.sqrt(float(diff @ diff)))
    return d, (diff / d if d > 0.0 else np.zeros(3))


def _rssi_ar1_error(
    model: RssiModel,
    z: float,
    ee_T_sensor: gtsam.Pose3,
    prev_p: np.ndarray,
    prev_z: float,
    c: float,
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    """Residual (1,) [dB] r(z) - c r(prev_z) on (X, L, A[, N]) and its Jacobians."""
    keys = this.keys()
    A_ = v.atVector(keys[2])[0]
    n = v.atVector(keys[3])[0] if len(keys) == 4 else None
    lm = v.atPoint3(keys[1])
    d, Hx, Hl = _sensor_range(v.atPose3(keys[0]), ee_T_sensor, lm, H is not None)
    dp, Hlp = _fixed_range(lm, prev_p)
    e = (model.predict(float(d), A_, n=n) - z) - c * (model.predict(dp, A_, n=n) - prev_z)
    if H is not None:
        s, sp = model.slope(float(d), n=n), model.slope(dp, n=n)
        assert Hx is not None and Hl is not None
        H[0] = s * Hx
        H[1] = s * Hl - c * sp * Hlp.reshape(1, 3)
        H[2] = np.array([[1.0 - c]])
        if len(keys) == 4:
            H[3] = np.array([[-10.0 * (model.log10_d_eff(float(d)) - c * model.log10_d_eff(dp))]])
    return np.array([e])


def rssi_ar1_factor(
    keys: RssiKeys,
    rssi_db: float,
    model: RssiModel,
    noise: gtsam.noiseModel.Base,
    ee_T_sensor: gtsam.Pose3,
    prev: tuple[np.ndarray, float, float],
) -> gtsam.CustomFactor:
    """A CustomFactor for one detected reading rssi_db [dB] chained to an earlier one, on keys
    (X, L, A) or (X, L, A, N) (Pose3 poses only): residual r - c r_prev [dB], r = predict -
    measured.

    prev: (the earlier reading's sensor position (3,) [m], fixed; its rssi [dB]; the AR(1)
    coefficient c in (0, 1), RssiModel.ar1_coefficient). noise: the link's noise model, 1-sigma
    model.ar1_sigma_db(c) (robust kernels act on the whitened innovation). Both readings
    must be detections (above model.censor_db): a non-detection is not in a chain.
    """
    k = _keys(keys, (3, 4), "rssi_ar1_factor")
    p, prev_z, c = prev
    pp = np.asarray(p, dtype=np.float64).reshape(3)
    if not (math.isfinite(rssi_db) and math.isfinite(prev_z) and np.all(np.isfinite(pp))):
        raise MeasurementError("rssi_ar1_factor: readings and the previous position must be finite")
    if not (0.0 < c < 1.0):
        raise MeasurementError(f"rssi_ar1_factor: the AR(1) coefficient must be in (0, 1), got {c}")
    if model.is_censored(float(rssi_db)) or model.is_censored(float(prev_z)):
        raise MeasurementError(
            "rssi_ar1_factor: a non-detection is not chained; give it an rssi_factor"
        )
    error = partial(
        _rssi_ar1_error, model, float(rssi_db), ee_T_sensor, pp, float(prev_z), float(c)
    )
    return gtsam.CustomFactor(noise, list(k), error)


@dataclass(frozen=True, slots=True)
class Ar1Rows:
    """M readings of a chunk under the AR(1) residual model, with their sensor positions fixed.

    Row q's residual is (r(positions_m[q], rssi_db[q]) - coefficient[q] r(prev_positions_m[q],
    prev_rssi_db[q])) / sigma_db[q], r = predict - measured (the one-sided residual for a
    non-detection, which has coefficient 0), under a robust kernel of width kernel_k[q] in
    those sigmas. positions_m, prev_positions_m (M, 3) [m]; the rest (M,).
    """

    positions_m: np.ndarray
    rssi_db: np.ndarray
    prev_positions_m: np.ndarray
    prev_rssi_db: np.ndarray
    coefficient: np.ndarray
    sigma_db: np.ndarray
    kernel_k: np.ndarray

    def __post_init__(self) -> None:
        m = len(self.rssi_db)
        shapes = {
            "positions_m": (m, 3),
            "prev_positions_m": (m, 3),
            "prev_rssi_db": (m,),
            "coefficient": (m,),
            "sigma_db": (m,),
            "kernel_k": (m,),
        }
        if m == 0:
            raise MeasurementError("Ar1Rows needs at least one reading")
        for name, shape in shapes.items():
            a = getattr(self, name)
            if np.shape(a) != shape or not np.all(np.isfinite(a)):
                raise MeasurementError(f"Ar1Rows.{name} must be finite with shape {shape}")
        if not np.all(np.isfinite(self.rssi_db)):
            raise MeasurementError("Ar1Rows.rssi_db must be finite")
        c, s = np.asarray(self.coefficient), np.asarray(self.sigma_db)
        if np.any(c < 0.0) or np.any(c >= 1.0) or np.any(s <= 0.0) or np.any(self.kernel_k <= 0):
            raise MeasurementError("Ar1Rows: coefficients in [0, 1), sigmas and kernel widths > 0")


def _rssi_ar1_batch_error(
    model: RssiModel,
    rows: Ar1Rows,
    kernel: str,
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    """Whitened residuals (M,) of rows on (L, A[, N])."""
    keys = this.keys()
    lm = v.atPoint3(keys[0])
    A_ = v.atVector(keys[1])[0]
    n = v.atVector(keys[2])[0] if len(keys) == 3 else None
    c, s = rows.coefficient, rows.sigma_db
    diff = lm - rows.positions_m
    diffp = lm - rows.prev_positions_m
    d_sq = np.sum(diff * diff, axis=1)
    dp_sq = np.sum(diffp * diffp, axis=1)
    r, dr = model.residual(model.predict_sq(d_sq, A_, n=n), rows.rssi_db)
    rp = model.predict_sq(dp_sq, A_, n=n) - rows.prev_rssi_db  # chained rows: detections
    e = (r - c * rp) / s
    sw = np.where(dr > 0.0, np.sqrt(kernel_weight(e, kernel, rows.kernel_k)), 0.0) / s
    if H is not None:
        m = len(e)
        gl = model.gradient(diff, n=n) - c[:, None] * model.gradient(diffp, n=n)
        H[0] = sw[:, None] * gl
        H[1] = (sw * (1.0 - c)).reshape(m, 1)
        if len(keys) == 3:
            dn = model.log10_d_eff_sq(d_sq) - c * model.log10_d_eff_sq(dp_sq)
            H[2] = (sw * (-10.0 * dn)).reshape(m, 1)
    return sw * s * e


def rssi_ar1_batch_factor(
    keys: RssiKeys, rows: Ar1Rows, model: RssiModel, kernel: str = "huber"
) -> gtsam.CustomFactor:
    """The chunk factor of :func:`rssi_batch_factor` under the AR(1) residual model: M rows
    (:class:`Ar1Rows`) on keys (L, A) or (L, A, N), residual (M,) whitened row by row."""
    k = _keys(keys, (2, 3), "rssi_ar1_batch_factor")
    error = partial(_rssi_ar1_batch_error, model, rows, kernel)
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(rows.rssi_db)), list(k), error)


# -- one factor for a pose's readings --------------------------------------------------------


def _robust_row(u: float, kernel: str, k: float) -> tuple[float, float]:
    """(sqrt of the IRLS weight, robust loss) of one whitened residual u, as GTSAM's Robust
    noise model on a 1-dimensional factor (its whitening, mEstimator weight and loss; the
    "gaussian" kernel is the plain Gaussian: weight 1, loss u^2 / 2)."""
    a = abs(u)
    if kernel == "huber":
        if a <= k:
            return 1.0, u * u / 2.0
        return math.sqrt(k / a), k * (a - k / 2.0)
    if kernel == "tukey":
        if a <= k:
            t = 1.0 - u * u / (k * k)
            return math.sqrt(t * t), k * k * (1.0 - t * t * t) / 6.0
        return 0.0, k * k / 6.0
    return 1.0, 0.5 * (u * u)


class _PoseEval(NamedTuple):
    """One evaluation of a pose's readings: inputs, the sum of their robust losses, the
    error-only residual (sqrt(2 loss), 0, ...), and with Jacobians the whitened residuals (R,)
    and the Jacobian blocks in the factor's key order (pose (R, 6), then each landmark's
    (R, 3) and (R, 1), then n's (R, 1))."""

    inputs: tuple
    loss: float
    out: np.ndarray
    r: np.ndarray | None = None
    blocks: list[np.ndarray] | None = None


class _PoseRows:
    """What the readings of one fingertip pose keep for a per-pose factor
    (:class:`PoseReadings`, :class:`SumPoseReadings`): the pose key, the range model, the
    robust kernel of width kernel_k sigmas, and the distinct (L, A) landmark keys the rows
    name, in order of arrival."""

    __slots__ = ("pose_key", "model", "kernel", "kernel_k", "landmarks")

    def __init__(self, pose_key: int, model: RssiModel, kernel: str, kernel_k: float) -> None:
        _check_kernel(kernel, kernel_k)
        self.pose_key = int(pose_key)
        self.model = model
        self.kernel = kernel
        self.kernel_k = float(kernel_k)
        self.landmarks: list[tuple[int, int]] = []

    @staticmethod
    def _check_reading(rssi_db: float, sigma_db: float) -> None:
        if not math.isfinite(rssi_db):
            raise MeasurementError(f"rssi must be finite, got {rssi_db}; drop this observation")
        if not (math.isfinite(sigma_db) and sigma_db > 0.0):
            raise MeasurementError(f"a reading's factor sigma must be finite and > 0: {sigma_db}")

    def _landmark_index(self, lm_key: int, a_key: int) -> int:
        """The number of landmark (lm_key, a_key) in self.landmarks, appended if new."""
        pair = (int(lm_key), int(a_key))
        if pair not in self.landmarks:
            self.landmarks.append(pair)
        return self.landmarks.index(pair)


class PoseReadings(_PoseRows):
    """The independent RSSI readings taken at one fingertip pose, on keys (X, L_j, A_j[, N])
    per reading, for :func:`rssi_pose_factor`: the rows of :func:`rssi_factor` (each whitened
    by its own factor sigma, its robust kernel of width kernel_k sigmas, the one-sided
    residual of a non-detection). The error functions are pure: the last evaluations (with
    and without Jacobians) are kept and a repeat at the same inputs is free."""

    __slots__ = ("rows", "_evals")

    def __init__(self, pose_key: int, model: RssiModel, kernel: str, kernel_k: float) -> None:
        super().__init__(pose_key, model, kernel, kernel_k)
        # (landmark number in self.landmarks, ee_t_sensor (x, y, z) [m], rssi [dB],
        # 1 / factor sigma [1/dB])
        self.rows: list[tuple[int, tuple[float, float, float], float, float]] = []
        self._evals: list[_PoseEval] = []

    def add(
        self, lm_key: int, a_key: int, ee_T_sensor: gtsam.Pose3, rssi_db: float, sigma_db: float
    ) -> None:
        """Append reading rssi_db [dB] of the sensor at ee_T_sensor on landmark (lm_key,
        a_key), weighed with factor sigma sigma_db [dB]."""
        self._check_reading(rssi_db, sigma_db)
        tx, ty, tz = (float(x) for x in ee_T_sensor.translation())
        j = self._landmark_index(lm_key, a_key)
        # GTSAM's isotropic noise whitens by its stored 1 / sigma
        self.rows.append((j, (tx, ty, tz), float(rssi_db), 1.0 / sigma_db))
        self._evals = []

    def evaluate(
        self,
        world_T_ee: np.ndarray,
        inputs: tuple,
        lms: list[np.ndarray],
        strengths: list[float],
        n: float | None,
        jacobians: bool,
    ) -> _PoseEval:
        """The readings at the pose with matrix world_T_ee (4, 4), landmark positions lms
        ((3,) [m] each) and strengths [dB] in the order of self.landmarks, and n (None: the
        model's); inputs: their exact values (the cache key)."""
        for ev in self._evals:
            if ev.inputs == inputs and (ev.r is not None or not jacobians):
                return ev
        m12 = world_T_ee.ravel()[:12].tolist()
        lm_pts = [p.tolist() for p in lms]
        if jacobians:
            ev = self._linearized(inputs, m12, lm_pts, strengths, n)
        else:
            ev = self._loss(inputs, m12, lm_pts, strengths, n)
        # keep the last two of each kind (the linearisation point and a dogleg trial point)
        with_j = [e for e in self._evals if e.r is not None and e.inputs != inputs]
        without = [e for e in self._evals if e.r is None and e.inputs != inputs]
        self._evals = [ev] + with_j[: 2 - jacobians] + without[: 1 + jacobians]
        return ev

    def _loss(
        self,
        inputs: tuple,
        m12: list[float],
        lm_pts: list[list[float]],
        strengths: list[float],
        n: float | None,
    ) -> _PoseEval:
        """The sum of the readings' robust losses (see :meth:`evaluate`)."""
        model, kernel, kk = self.model, self.kernel, self.kernel_k
        loss = 0.0
        for jq, mount, z, inv in self.rows:
            d, _, _ = _range_terms(m12, mount, lm_pts[jq])
            e, de_dpred = model.residual(model.predict(d, strengths[jq], n=n), z)
            if de_dpred != 0.0:  # else a non-detection where none is predicted: no information
                loss += _robust_row(e * inv, kernel, kk)[1]
        out = np.zeros(len(self.rows))
        out[0] = math.sqrt(2.0 * loss)
        return _PoseEval(inputs, loss, out)

    def _linearized(
        self,
        inputs: tuple,
        m12: list[float],
        lm_pts: list[list[float]],
        strengths: list[float],
        n: float | None,
    ) -> _PoseEval:
        """The readings' losses, whitened residuals and Jacobian blocks (see
        :meth:`evaluate`)."""
        model, kernel, kk = self.model, self.kernel, self.kernel_k
        n_rows = len(self.rows)
        loss = 0.0
        r = np.zeros(n_rows)
        jx = np.zeros((n_rows, 6))
        jl = np.zeros((n_rows, 3))
        ja = np.zeros((n_rows, 1))
        jn = np.zeros((n_rows, 1))
        for q, (jq, mount, z, inv) in enumerate(self.rows):
            d, u, ub = _range_terms(m12, mount, lm_pts[jq])
            e, de_dpred = model.residual(model.predict(d, strengths[jq], n=n), z)
            if de_dpred == 0.0:  # a non-detection where none is predicted: no information
                continue
            uw = e * inv
            sw, rho = _robust_row(uw, kernel, kk)
            loss += rho
            r[q] = uw * sw
            dedd = model.slope(d, n=n)
            m0, m1, m2 = mount
            # the rows of rssi_factor's Jacobians, whitened as GTSAM does: by 1 / sigma, then
            # by the square root of the kernel's weight
            jx[q] = (
                (dedd * (ub[1] * m2 - ub[2] * m1)) * inv * sw,
                (dedd * (ub[2] * m0 - ub[0] * m2)) * inv * sw,
                (dedd * (ub[0] * m1 - ub[1] * m0)) * inv * sw,
                (-dedd * ub[0]) * inv * sw,
                (-dedd * ub[1]) * inv * sw,
                (-dedd * ub[2]) * inv * sw,
            )
            jl[q] = ((dedd * u[0]) * inv * sw, (dedd * u[1]) * inv * sw, (dedd * u[2]) * inv * sw)
            ja[q, 0] = inv * sw
            if n is not None:
                jn[q, 0] = (-10.0 * model.log10_d_eff(d)) * inv * sw
        out = np.zeros(n_rows)
        out[0] = math.sqrt(2.0 * loss)
        blocks = [jx]
        if len(self.landmarks) == 1:
            blocks += [jl, ja]
        else:  # each landmark's columns hold only its own readings' rows
            on = np.array([row[0] for row in self.rows])
            for jq in range(len(self.landmarks)):
                mask = (on == jq)[:, None]
                blocks += [jl * mask, ja * mask]
        if n is not None:
            blocks.append(jn)
        return _PoseEval(inputs, loss, out, r, blocks)


def _range_terms(
    m12: list[float], ee_t_sensor: tuple[float, float, float], lm: list[float]
) -> tuple[float, tuple[float, ...], tuple[float, ...]]:
    """:func:`_pose3_sensor_range` (the formula, for it and the pose factor) from the first 12
    entries of the pose matrix, row by row, and the landmark as floats."""
    r00, r01, r02, t0, r10, r11, r12, t1, r20, r21, r22, t2 = m12
    m0, m1, m2 = ee_t_sensor
    lx, ly, lz = lm
    dx = lx - (r00 * m0 + r01 * m1 + r02 * m2 + t0)
    dy = ly - (r10 * m0 + r11 * m1 + r12 * m2 + t1)
    dz = lz - (r20 * m0 + r21 * m1 + r22 * m2 + t2)
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    if d == 0.0:
        return 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    u = (dx / d, dy / d, dz / d)
    ub = (
        r00 * u[0] + r10 * u[1] + r20 * u[2],
        r01 * u[0] + r11 * u[1] + r21 * u[2],
        r02 * u[0] + r12 * u[1] + r22 * u[2],
    )
    return d, u, ub


def _pose_error(
    pr: PoseReadings, n_key: int | None, this: gtsam.CustomFactor, v: gtsam.Values, H: list | None
) -> np.ndarray:
    """The pose factor's residual and Jacobians. Without Jacobians the residual is
    (sqrt(2 E), 0, ...), E the sum of the readings' robust losses (the errors of their
    rssi_factor's), so the factor's error is E."""
    n = float(v.atVector(n_key)[0]) if n_key is not None else None
    world_T_ee = v.atPose3(pr.pose_key).matrix()
    lms: list[np.ndarray] = []
    strengths: list[float] = []
    lm_in: list = [world_T_ee.tobytes(), n]
    for lk, ak in pr.landmarks:
        p = v.atPoint3(lk)
        a = float(v.atVector(ak)[0])
        lms.append(p)
        strengths.append(a)
        lm_in += [p.tobytes(), a]
    ev = pr.evaluate(world_T_ee, tuple(lm_in), lms, strengths, n, H is not None)
    if H is None:
        return ev.out
    assert ev.r is not None and ev.blocks is not None  # evaluated with Jacobians
    for i, h in enumerate(ev.blocks):
        H[i] = h
    return ev.r


def rssi_pose_factor(readings: PoseReadings, n_key: int | None = None) -> gtsam.CustomFactor:
    """One factor for every reading of one pose (:class:`PoseReadings`), on the pose, each
    landmark's (L, A) in order of arrival, and n_key (the path-loss exponent) when it is
    estimated. Its Gaussian factor at a linearisation point is the stack of those of the
    readings' :func:`rssi_factor`'s, its error the sum of theirs: one Python call per
    evaluation instead of one per reading (GTSAM copies the Values into each)."""
    if not readings.rows:
        raise MeasurementError("rssi_pose_factor needs at least one reading")
    keys = [readings.pose_key] + [k for pair in readings.landmarks for k in pair]
    if n_key is not None:
        keys.append(int(n_key))
    noise = gtsam.noiseModel.Unit.Create(len(readings.rows))
    return gtsam.CustomFactor(noise, keys, partial(_pose_error, readings, n_key))


# -- the summed measurement: one reading of several sources ----------------------------------


def _sum_keys(keys: RssiKeys, first: int, what: str) -> tuple[int, ...]:
    """keys: first keys (the pose, or none), then (L_j, A_j) pairs, at least one."""
    k = tuple(int(x) for x in keys)
    if len(k) < first + 2 or (len(k) - first) % 2:
        raise MeasurementError(
            f"{what} needs {'a pose key and ' if first else ''}(L, A) key pairs, got {len(k)} keys"
        )
    return k


def _rssi_sum_error(
    model: RssiModel,
    z: float,
    mount: tuple[float, float, float],
    background_db: np.ndarray | None,
    keys: tuple[int, ...],
    last: _LastEvals,
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    """Residual (1,) [dB] of one reading z under the summed model on keys (X, L_1, A_1, ...)
    and its Jacobians (mount: the sensor's translation on the fingertip (3,) [m])."""
    world_T_ee = v.atPose3(keys[0]).matrix()
    lms = np.array([v.atPoint3(keys[q]) for q in range(1, len(keys), 2)])
    a = np.array([float(v.atVector(keys[q])[0]) for q in range(2, len(keys), 2)])
    inputs = (world_T_ee.tobytes(), lms.tobytes(), a.tobytes())
    stored = last.lookup(inputs, H)
    if stored is not None:
        return stored
    R, t = world_T_ee[:3, :3], world_T_ee[:3, 3]
    sensor = R @ np.array(mount) + t
    r, d_src, d_a, d_x = model.residual_sum(
        sensor[None, :], lms, a, np.array([z]), background_db=background_db
    )
    J: list[np.ndarray] = []
    if H is not None:
        # GTSAM's right perturbation of the pose (rotation w, then translation v): d sensor =
        # R (w x mount) + R v, so d r / d w = mount x (R^T g) and d r / d v = R^T g
        u0, u1, u2 = (R.T @ d_x[0]).tolist()
        m0, m1, m2 = mount
        J = [np.array([[m1 * u2 - m2 * u1, m2 * u0 - m0 * u2, m0 * u1 - m1 * u0, u0, u1, u2]])]
        for q in range(len(a)):
            J += [d_src[0, q].reshape(1, 3).copy(), np.array([[d_a[0, q]]])]
    return last.store(inputs, np.array([float(r[0])]), H, J)


def rssi_sum_factor(
    keys: RssiKeys,
    rssi_db: float,
    model: RssiModel,
    noise: gtsam.noiseModel.Base,
    ee_T_sensor: gtsam.Pose3,
    background_db: float | None = None,
) -> gtsam.CustomFactor:
    """A CustomFactor for one RSSI reading rssi_db [dB] under the summed model
    (RssiModel.residual_sum) of several landmarks, on keys (X, L_1, A_1, ..., L_J, A_J):
    pred = 10 log10(sum_j 10^(p_j / 10) + 10^(background_db / 10)), background_db [dB] a
    contribution held fixed (None: none), each p_j the one-source prediction (near field,
    clamp). Residual (1,) [dB] = pred - measured, the one-sided residual of a non-detection;
    exact Jacobians (the pose's by GTSAM's right perturbation). With one landmark and no
    background it is :func:`rssi_factor` (Pose3 poses, the calibrated n). noise: as
    :func:`rssi_factor`'s. ee_T_sensor: the sensor's mount on the fingertip."""
    k = _sum_keys(keys, 1, "rssi_sum_factor")
    if not math.isfinite(rssi_db):
        raise MeasurementError(f"rssi must be finite, got {rssi_db}; drop this observation")
    bg = None
    if background_db is not None:
        if not (math.isfinite(background_db) or background_db == -math.inf):
            raise MeasurementError(f"background must be finite or -inf, got {background_db}")
        bg = np.array([float(background_db)])
    tx, ty, tz = (float(x) for x in ee_T_sensor.translation())
    error = partial(_rssi_sum_error, model, float(rssi_db), (tx, ty, tz), bg, k, _LastEvals())
    return gtsam.CustomFactor(noise, list(k), error)


def _rssi_sum_batch_error(
    model: RssiModel,
    p: np.ndarray,
    z: np.ndarray,
    sigma: np.ndarray,
    background_db: np.ndarray | None,
    kernel: str,
    kernel_k: float,
    keys: tuple[int, ...],
    last: _LastEvals,
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    """Whitened residuals (M,) of M summed readings on keys (L_1, A_1, ..., L_J, A_J)."""
    lms = np.array([v.atPoint3(keys[q]) for q in range(0, len(keys), 2)])
    a = np.array([float(v.atVector(keys[q])[0]) for q in range(1, len(keys), 2)])
    inputs = (lms.tobytes(), a.tobytes())
    stored = last.lookup(inputs, H)
    if stored is not None:
        return stored
    r, d_src, d_a, _ = model.residual_sum(p, lms, a, z, background_db=background_db)
    e = r / sigma
    # rows a non-detection explains (no share: d r / d A = 0): no residual, no gradient
    informative = np.any(d_a > 0.0, axis=1)
    sw = np.where(informative, np.sqrt(kernel_weight(e, kernel, kernel_k)), 0.0)
    J: list[np.ndarray] = []
    if H is not None:
        w = sw / sigma
        for q in range(len(a)):
            J += [w[:, None] * d_src[:, q, :], (w * d_a[:, q]).reshape(-1, 1)]
    return last.store(inputs, sw * e, H, J)


def rssi_sum_batch_factor(
    keys: RssiKeys,
    sensor_positions_m: np.ndarray,
    rssi_db: np.ndarray,
    model: RssiModel,
    kernel: str = "huber",
    kernel_k: float = 2.0,
    sigma_db: np.ndarray | None = None,
    background_db: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """M RSSI readings from known sensor positions (M, 3) [m] under the summed model of the
    landmarks on keys (L_1, A_1, ..., L_J, A_J), each with its fixed background (M,) [dB]
    (None: none; -inf: none for that row), as one factor: :func:`rssi_batch_factor`'s rows
    (whitened by sigma_db (M,) [dB], None: model.factor_sigma_db; the robust kernel per row;
    the one-sided residual of a non-detection) with :func:`rssi_sum_factor`'s prediction.
    The online window's chunk of readings whose poses have left it."""
    k = _sum_keys(keys, 0, "rssi_sum_batch_factor")
    p = np.array(sensor_positions_m, dtype=np.float64).reshape(-1, 3)
    z = np.array(rssi_db, dtype=np.float64).reshape(-1)
    if len(p) != len(z) or len(z) == 0:
        raise MeasurementError("rssi_sum_batch_factor needs one position per reading, at least one")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(z))):
        raise MeasurementError("rssi_sum_batch_factor: positions and readings must be finite")
    sig = np.full(len(z), model.factor_sigma_db)
    if sigma_db is not None:
        sig = np.array(sigma_db, dtype=np.float64).reshape(-1)
        if sig.shape != z.shape or not np.all(np.isfinite(sig) & (sig > 0.0)):
            raise MeasurementError("rssi_sum_batch_factor: one finite sigma > 0 per reading")
    bg = None
    if background_db is not None:
        bg = np.array(background_db, dtype=np.float64).reshape(-1)
        if bg.shape != z.shape or np.any(np.isnan(bg) | (bg == math.inf)):
            raise MeasurementError("rssi_sum_batch_factor: one background per reading, or -inf")
        if np.all(bg == -math.inf):
            bg = None
    if kernel not in ROBUST_KERNELS:
        raise ConfigError(f"robust kernel must be one of {ROBUST_KERNELS}, got {kernel!r}")
    error = partial(
        _rssi_sum_batch_error, model, p, z, sig, bg, kernel, float(kernel_k), k, _LastEvals()
    )
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(z)), list(k), error)


class SumPoseReadings(_PoseRows):
    """The summed readings taken at one fingertip pose, for :func:`rssi_sum_pose_factor`: each
    the row of :func:`rssi_sum_factor` on its own landmarks (a subset of the factor's, in
    order of arrival) with its fixed background, whitened by its own factor sigma, under a
    robust kernel of width kernel_k sigmas (the one-sided residual of a non-detection).
    Readings on the same landmarks share one RssiModel.residual_sum call."""

    __slots__ = ("rows", "_last")

    def __init__(self, pose_key: int, model: RssiModel, kernel: str, kernel_k: float) -> None:
        super().__init__(pose_key, model, kernel, kernel_k)
        # (landmark numbers in self.landmarks, ee_t_sensor (3,) [m], rssi [dB], sigma [dB],
        # background [dB] or -inf)
        self.rows: list[tuple[tuple[int, ...], np.ndarray, float, float, float]] = []
        self._last = _LastEvals()

    def add(
        self,
        pairs: list[tuple[int, int]],
        ee_T_sensor: gtsam.Pose3,
        rssi_db: float,
        sigma_db: float,
        background_db: float | None = None,
    ) -> None:
        """Append reading rssi_db [dB] of the sensor at ee_T_sensor on the landmarks pairs
        ((L, A) keys, at least one), weighed with factor sigma sigma_db [dB], with the fixed
        background background_db [dB] (None: none)."""
        self._check_reading(rssi_db, sigma_db)
        bg = -math.inf if background_db is None else float(background_db)
        if not (math.isfinite(bg) or bg == -math.inf) or not pairs:
            raise MeasurementError("a summed reading needs a landmark and a background < inf")
        idx = [self._landmark_index(lk, ak) for lk, ak in pairs]
        mount = np.array(ee_T_sensor.translation(), dtype=np.float64)
        self.rows.append((tuple(idx), mount, float(rssi_db), float(sigma_db), bg))
        self._last = _LastEvals()

    def error(self, v: gtsam.Values, H: list | None) -> np.ndarray:
        """The factor's residual: with Jacobians the whitened rows (R,) (and H's blocks: the
        pose (R, 6), then each landmark's (R, 3) and (R, 1)); without, (sqrt(2 E), 0, ...),
        E the sum of the rows' robust losses (the errors of their rssi_sum_factor's)."""
        world_T_ee = v.atPose3(self.pose_key).matrix()
        lms = np.array([v.atPoint3(lk) for lk, _ in self.landmarks])
        a = np.array([float(v.atVector(ak)[0]) for _, ak in self.landmarks])
        inputs = (world_T_ee.tobytes(), lms.tobytes(), a.tobytes())
        stored = self._last.lookup(inputs, H)
        if stored is not None:
            return stored
        R, t = world_T_ee[:3, :3], world_T_ee[:3, 3]
        n_rows = len(self.rows)
        e = np.zeros(n_rows)
        informative = np.zeros(n_rows, dtype=bool)
        jx = np.zeros((n_rows, 6))
        jl = np.zeros((n_rows, len(self.landmarks), 4))
        sets: dict[tuple[int, ...], list[int]] = {}
        for q, row in enumerate(self.rows):
            sets.setdefault(row[0], []).append(q)
        for idx, qs in sets.items():
            rows = [self.rows[q] for q in qs]
            mounts = np.array([row[1] for row in rows])
            sensors = mounts @ R.T + t
            bg = np.array([row[4] for row in rows])
            r, d_src, d_a, d_x = self.model.residual_sum(
                sensors,
                lms[list(idx)],
                a[list(idx)],
                np.array([row[2] for row in rows]),
                background_db=None if np.all(bg == -math.inf) else bg,
            )
            inv = 1.0 / np.array([row[3] for row in rows])
            e[qs] = r * inv
            informative[qs] = np.any(d_a > 0.0, axis=1)
            if H is not None:
                ub = (d_x @ R) * inv[:, None]  # R^T g per row, whitened
                jx[qs, :3] = np.cross(mounts, ub)
                jx[qs, 3:] = ub
                for c, jq in enumerate(idx):
                    jl[qs, jq, :3] = d_src[:, c, :] * inv[:, None]
                    jl[qs, jq, 3] = d_a[:, c] * inv
        if H is None:
            loss = float(np.sum(kernel_loss(e[informative], self.kernel, self.kernel_k)))
            out = np.zeros(n_rows)
            out[0] = math.sqrt(2.0 * loss)
            return self._last.store(inputs, out, None, [])
        sw = np.where(informative, np.sqrt(kernel_weight(e, self.kernel, self.kernel_k)), 0.0)
        blocks = [sw[:, None] * jx]
        for jq in range(len(self.landmarks)):
            blocks += [sw[:, None] * jl[:, jq, :3], (sw * jl[:, jq, 3]).reshape(-1, 1)]
        return self._last.store(inputs, sw * e, H, blocks)


def _sum_pose_error(
    pr: SumPoseReadings, this: gtsam.CustomFactor, v: gtsam.Values, H: list | None
) -> np.ndarray:
    return pr.error(v, H)


def rssi_sum_pose_factor(readings: SumPoseReadings) -> gtsam.CustomFactor:
    """One factor for every summed reading of one pose (:class:`SumPoseReadings`), on the pose
    and each landmark's (L, A) in order of arrival: the stacked Gaussian factor and the summed
    error of the readings' :func:`rssi_sum_factor`'s (under their robust noise), in one
    Python call per evaluation."""
    if not readings.rows:
        raise MeasurementError("rssi_sum_pose_factor needs at least one reading")
    keys = [readings.pose_key] + [k for pair in readings.landmarks for k in pair]
    noise = gtsam.noiseModel.Unit.Create(len(readings.rows))
    return gtsam.CustomFactor(noise, keys, partial(_sum_pose_error, readings))
