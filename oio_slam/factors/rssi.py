"""Our RSSI factor: the log-distance model with the source strength as a variable.

    rssi = A - 10 n log10(d),   d = |world_T_ee * ee_t_sensor - world_t_source|  [m]

Variables: pose X(k) (Pose3, or Pose2 for planar datasets), landmark L(j) (Point3 / Point2),
source strength A(j) (a 1-vector [dB]) and optionally the path-loss exponent n (a 1-vector).
Residual (1,) [dB] = predicted - measured. Jacobians are analytic, chained from GTSAM's own
compose/range H-argument overloads.

An unknown multiplicative range bias s (r = s d) is the same model with n = 1:
-10 log10(r) = -10 log10(s) - 10 log10(d), so A = -10 log10(s); see oio_slam.io.plaza.

Near field (optional, near_field_m = d0 > 0): a real plume source has a finite size and the
concentration saturates in its core, so the model uses d_eff = sqrt(d^2 + d0^2) in place of d,

    rssi = A - 10 n log10(d_eff),   d rssi / d d = -10 n / ln10 * d / d_eff^2,

which bounds the geometric gradient by 10 n / (ln10 * 2 d0) (at d = d0) instead of letting
10 n / (ln10 d) explode when the nose sits on the source. d0 = 0 (default) is the plain model.

Non-detections (optional, censor_db = c): a reading at or below the sensor's detection level
(no odour: the RSSI sits at the floor) says only "the predicted RSSI here is at most c", not
"the source is far". Such a censored reading (z <= c, decided from the factor's own measured
value) gets the one-sided (Tobit-like hinge) residual

    e = max(0, pred - c),   pred = A - 10 n log10(d_eff),

zero with zero Jacobians while the model predicts no detection there, and the usual residual
pred - c with the usual Jacobians when the landmark predicts a detectable signal. Robust
kernels act on it like on any residual. censor_db = None (default): every reading is exact.

Degenerate case: below min_range_m the (effective) range is clamped and the geometric Jacobians
are zero (the direction to a coincident source is undefined); the residual stays finite. With
d0 >= min_range_m the clamp never acts and d = 0 gives a finite residual and zero Jacobians.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from oio_slam.errors import MeasurementError

_TEN_OVER_LN10 = 10.0 / math.log(10.0)


def effective_range(d_m: float, near_field_m: float = 0.0) -> float:
    """d_eff = sqrt(d^2 + d0^2) [m]; exactly d_m when near_field_m = 0."""
    return math.hypot(d_m, near_field_m)


def check_near_field(near_field_m: float) -> float:
    """near_field_m as a float; MeasurementError unless finite and >= 0."""
    d0 = float(near_field_m)
    if not (math.isfinite(d0) and d0 >= 0.0):
        raise MeasurementError(f"near_field_m must be finite and >= 0, got {near_field_m}")
    return d0


def rssi_prediction(A_db: float, n: float, d_m: float, near_field_m: float = 0.0) -> float:
    """Predicted RSSI [dB] at distance d_m [m] for source strength A_db and exponent n
    (near_field_m: the near-field radius d0 [m], see the module docstring)."""
    return A_db - 10.0 * n * math.log10(effective_range(d_m, near_field_m))


def rssi_residual(pred_db, rssi_db, censor_db: float | None = None):
    """Model residual pred - rssi [dB] (float or array); for a non-detection (rssi <= censor_db)
    the one-sided max(0, pred - censor_db). censor_db None: pred - rssi for every reading."""
    if censor_db is None:
        return pred_db - rssi_db
    cen = np.asarray(rssi_db) <= censor_db
    out = np.where(cen, np.maximum(np.asarray(pred_db) - censor_db, 0.0), np.asarray(pred_db) - rssi_db)
    return float(out) if out.ndim == 0 else out


def range_from_rssi(rssi_db: float, A_db: float, n: float) -> float:
    """Inverse log-distance model: range [m] at which a source of strength A gives rssi."""
    return 10.0 ** ((A_db - rssi_db) / (10.0 * n))


def rssi_sigma_to_range_sigma(sigma_db: float, range_m: float, n: float) -> float:
    """First-order range 1-sigma [m] of an RSSI 1-sigma [dB] at range_m."""
    return range_m * sigma_db / (_TEN_OVER_LN10 * n)


def check_censor(censor_db: float | None) -> float | None:
    """censor_db as a float (or None); MeasurementError unless finite."""
    if censor_db is None:
        return None
    c = float(censor_db)
    if not math.isfinite(c):
        raise MeasurementError(f"censor_db must be finite or None, got {censor_db}")
    return c


def _check(rssi_db: float, n: float | None) -> None:
    if not math.isfinite(rssi_db):
        raise MeasurementError(f"rssi must be finite, got {rssi_db}; drop this observation")
    if n is not None and not (math.isfinite(n) and n > 0.0):
        raise MeasurementError(f"path-loss exponent n must be finite and > 0, got {n}")


def rssi_factor(
    pose_key: int,
    landmark_key: int,
    strength_key: int,
    rssi_db: float,
    noise: gtsam.noiseModel.Base,
    ee_T_sensor: gtsam.Pose3 | None = None,
    n: float | None = 1.5,
    n_key: int | None = None,
    min_range_m: float = 1e-3,
    near_field_m: float = 0.0,
    censor_db: float | None = None,
) -> gtsam.CustomFactor:
    """A CustomFactor on (X, L, A) or (X, L, A, N) for one RSSI reading [dB].

    ee_T_sensor: sensor mount on the fingertip (Pose3 poses); None for Pose2/Point2 graphs.
    n: fixed path-loss exponent, used when n_key is None.
    near_field_m: near-field radius d0 [m] (d -> sqrt(d^2 + d0^2)); 0 = plain model.
    censor_db: detection level c [dB]; if rssi_db <= c the reading is a non-detection and the
      residual is one-sided, max(0, pred - c) (see the module docstring). None = exact reading.
    """
    _check(rssi_db, None if n_key is not None else n)
    if not (math.isfinite(min_range_m) and min_range_m > 0.0):
        raise MeasurementError(f"min_range_m must be > 0, got {min_range_m}")
    d0 = check_near_field(near_field_m)
    c = check_censor(censor_db)
    censored = c is not None and float(rssi_db) <= c
    z = c if censored else float(rssi_db)
    n_fixed = float(n) if n is not None else 1.0
    planar = ee_T_sensor is None
    dims = (3, 2, 1, 1) if planar else (6, 3, 1, 1)  # tangent dimensions of X, L, A, N

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        keys = this.keys()
        A = v.atVector(keys[2])[0]
        n_ = v.atVector(keys[3])[0] if n_key is not None else n_fixed
        if planar:
            pose = v.atPose2(keys[0])
            lm = v.atPoint2(keys[1])
            if H is None:
                d = pose.range(lm)
            else:
                Hx = np.zeros((1, 3), order="F")
                Hl = np.zeros((1, 2), order="F")
                d = pose.range(lm, Hx, Hl)
        else:
            pose = v.atPose3(keys[0])
            lm = v.atPoint3(keys[1])
            if H is None:
                d = pose.compose(ee_T_sensor).range(lm)
            else:
                Hc = np.zeros((6, 6), order="F")
                w_T_s = pose.compose(ee_T_sensor, Hc, None)
                Hs = np.zeros((1, 6), order="F")
                Hl = np.zeros((1, 3), order="F")
                d = w_T_s.range(lm, Hs, Hl)
                Hx = Hs @ Hc
        d_eff = effective_range(d, d0)  # == d when d0 = 0
        degenerate = d_eff < min_range_m
        if degenerate:
            d_eff = min_range_m
        log_d = math.log10(d_eff)
        e = A - 10.0 * n_ * log_d - z
        if censored and e <= 0.0:
            # a non-detection where none is predicted: explained, no information
            if H is not None:
                for i, dim in enumerate(dims[: len(keys)]):
                    H[i] = np.zeros((1, dim))
            return np.zeros(1)
        if H is not None:
            # d e / d d = -10 n / ln10 * d / d_eff^2 (d / d_eff = 1 exactly when d0 = 0)
            dedd = 0.0 if degenerate else -n_ * _TEN_OVER_LN10 / d_eff * (d / d_eff)
            H[0] = dedd * Hx
            H[1] = dedd * Hl
            H[2] = np.ones((1, 1))
            if n_key is not None:
                H[3] = np.array([[-10.0 * log_d]])
        return np.array([e])

    keys = [pose_key, landmark_key, strength_key] + ([n_key] if n_key is not None else [])
    return gtsam.CustomFactor(noise, keys, error)


def _row_weights(e: np.ndarray, kernel: str, k: float) -> np.ndarray:
    """IRLS weights of whitened residuals, as GTSAM's Robust noise model applies them."""
    a = np.abs(e)
    if kernel == "huber":
        return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
    if kernel == "tukey":
        return np.where(a <= k, (1.0 - (e / k) ** 2) ** 2, 0.0)
    return np.ones_like(e)


def rssi_batch_factor(
    landmark_key: int,
    strength_key: int,
    sensor_positions_m: np.ndarray,
    rssi_db: np.ndarray,
    sigma_db: float,
    n: float | None = 1.5,
    n_key: int | None = None,
    kernel: str = "huber",
    kernel_k: float = 2.0,
    min_range_m: float = 1e-3,
    near_field_m: float = 0.0,
    censor_db: float | None = None,
) -> gtsam.CustomFactor:
    """M RSSI readings from known sensor positions (M, 3) [m] as one factor on (L, A[, N]).

    Used for observations whose fingertip pose has left the online window: the pose is then
    known to ~1 mm, far below the range noise, so its reading keeps informing the landmark
    nonlinearly (relinearised at the current landmark estimate) instead of being frozen into
    a linear marginal. Robust kernels act per row (IRLS weights, as GTSAM's Robust model).
    near_field_m: near-field radius d0 [m] (d^2 -> d^2 + d0^2); 0 = plain model.
    censor_db: detection level c [dB]; rows with rssi <= c are non-detections with the
      one-sided residual max(0, pred - c) (zero row, zero Jacobian while pred <= c; the kernel
      weights the positive part as any residual). None = every row exact.
    Residual (M,) whitened.
    """
    p = np.array(sensor_positions_m, dtype=np.float64).reshape(-1, 3)
    z = np.array(rssi_db, dtype=np.float64).reshape(-1)
    if len(p) != len(z) or len(z) == 0:
        raise MeasurementError("rssi_batch_factor needs one position per reading, at least one")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(z))):
        raise MeasurementError("rssi_batch_factor: positions and readings must be finite")
    if not (math.isfinite(sigma_db) and sigma_db > 0.0):
        raise MeasurementError(f"rssi sigma must be > 0 dB, got {sigma_db}")
    _check(0.0, None if n_key is not None else n)
    d0_sq = check_near_field(near_field_m) ** 2
    c = check_censor(censor_db)
    cen = None if c is None else z <= c  # censored rows
    if cen is not None:
        if cen.any():
            z = np.where(cen, c, z)  # the one-sided residual is measured from the level
        else:
            cen = None
    n_fixed = float(n) if n is not None else 1.0
    m = len(z)
    k_s = 10.0 / math.log(10.0)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        keys = this.keys()
        lm = v.atPoint3(keys[0])
        A_ = v.atVector(keys[1])[0]
        n_ = v.atVector(keys[2])[0] if n_key is not None else n_fixed
        diff = lm - p
        d2 = np.sum(diff * diff, axis=1) + d0_sq  # d_eff^2
        degenerate = d2 < min_range_m**2
        d2 = np.where(degenerate, min_range_m**2, d2)
        log10_d = 0.5 * np.log10(d2)
        e = (A_ - 10.0 * n_ * log10_d - z) / sigma_db
        if cen is None:
            sw = np.sqrt(_row_weights(e, kernel, kernel_k))
        else:
            off = cen & (e <= 0.0)  # non-detections the model explains: no residual, no gradient
            e = np.where(off, 0.0, e)
            sw = np.where(off, 0.0, np.sqrt(_row_weights(e, kernel, kernel_k)))
        if H is not None:
            dl = np.where(degenerate[:, None], 0.0, -n_ * k_s * diff / d2[:, None])
            H[0] = (sw / sigma_db)[:, None] * dl
            H[1] = (sw / sigma_db).reshape(m, 1)
            if n_key is not None:
                H[2] = (sw * (-10.0 * log10_d) / sigma_db).reshape(m, 1)
        return sw * e

    keys = [landmark_key, strength_key] + ([n_key] if n_key is not None else [])
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, error)
