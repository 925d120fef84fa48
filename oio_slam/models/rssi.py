"""Olfactory RSSI: the paper's conversion and the log-distance path-loss model in the log domain.

The paper turns an olfactory value v (a resistance or current ratio, larger = closer) into a
dBm-like number by inverting and negating it: ``rssi_paper = -1 / v``. That keeps the radio
convention (less negative = stronger) but has no distance model.

For range evidence we use the radio log-distance model on the concentration estimate::

    rssi = 10 * log10(c_ppm + floor_ppm) = A - 10 * n * log10(d_eff)        [dB re 1 ppm]

A is the source strength (rssi at 1 m), n the path-loss exponent and sigma the rssi noise
[dB]; d_eff is the distance with the near field and the clamp (:meth:`RssiModel.d_eff`).
:class:`RssiModel` is the one implementation of this model: its prediction, slope, gradient
and censor-aware residual are what every estimator and the seeker use, so an estimator can keep
A as an unknown; :meth:`RssiModel.range_from_rssi` gives a range and its 1-sigma at the
calibrated A by first-order propagation. :func:`fit_log_distance` fits A, n and sigma, with
their covariance, from a calibration sweep at known distances.

Pure functions and frozen dataclasses; no I/O (TOML is produced and parsed as text).
"""

from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import dataclass, replace

import numpy as np
import tomli_w

from oio_slam.errors import ConfigError, MeasurementError

logger = logging.getLogger(__name__)

_LN10 = math.log(10.0)
_TEN_OVER_LN10 = 10.0 / _LN10

#: RssiModel.residual_model: "inflated" (independent readings, sigma * sqrt(tau)) or "ar1"
RESIDUAL_MODELS: tuple[str, ...] = ("inflated", "ar1")
#: an AR(1) chain link whose coefficient phi^gap falls below this is dropped: the reading
#: starts a new chain (the link would change its information by less than 0.1 %)
AR1_MIN_COEFFICIENT = 1e-3
#: a sensor within this distance of where it is now has held still [m] (encoder quantisation
#: and drift move forward kinematics by a millimetre or two at rest)
STILL_RADIUS_M = 0.005
#: the largest near-field radius a calibration fit may return [m]
_MAX_NEAR_FIELD_M = 0.1
#: the smallest near sigma a calibration fit may return, as a fraction of the far sigma: the
#: sigma at the source is extrapolated from readings a centimetre or more away, and a 10:1
#: range (100:1 in weight) is as far as such readings support
_MIN_NEAR_SIGMA_RATIO = 0.1


def paper_rssi(value):
    """The paper's RSSI: ``-1 / value`` for an olfactory value > 0 (ratio >= 1 in gas).

    Returns a number in [-1, 0) for ratios >= 1; larger (closer to 0) means closer to the source.
    Raises MeasurementError for a value that is not finite and positive.
    """
    v = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(v) & (v > 0)):
        raise MeasurementError(
            "paper_rssi needs finite positive olfactory values; drop NaN/zero readings first"
        )
    out = -1.0 / v
    return float(out) if out.ndim == 0 else out


def ar1_phi(correlation_readings: float) -> float:
    """phi of the AR(1) sequence whose integrated autocorrelation time
    1 + 2 sum_k phi^k = (1 + phi) / (1 - phi) is correlation_readings [readings] (>= 1):
    phi = (tau - 1) / (tau + 1), 0 for independent readings (see RssiModel.ar1_phi)."""
    tau = float(correlation_readings)
    if not (math.isfinite(tau) and tau >= 1.0):
        raise ConfigError(f"correlation_readings must be a finite number >= 1, got {tau!r}")
    return (tau - 1.0) / (tau + 1.0)


def still_time_s(times_s, positions_m, radius_m: float) -> float:
    """How long [s] a sensor has held still at its latest position: the time from the last
    sample farther than radius_m [m] from the latest position (or from the first sample) to
    the latest one. times_s (N,) increasing [s], positions_m (N, 3) [m], oldest first; 0.0
    for fewer than two samples (nothing says it was still)."""
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    p = np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
    if t.size != p.shape[0]:
        raise MeasurementError(f"still_time_s: {t.size} times for {p.shape[0]} positions")
    if t.size < 2:
        return 0.0
    far = np.flatnonzero(np.linalg.norm(p - p[-1], axis=1) > radius_m)
    start = t[far[-1] + 1] if far.size else t[0]
    return float(t[-1] - start)


class StillTracker:
    """Each sensor's still time from its recent positions: feed it one (t_s, (S, 3)
    positions) per sensing action, ask :meth:`still_s` for a reading that arrived with the
    latest one. The still time of a reading is its sensor's still time (:func:`still_time_s`)
    less one action: the time the sensor had held still when the action that produced the
    reading began."""

    def __init__(self, radius_m: float = STILL_RADIUS_M, history: int = 60) -> None:
        from collections import deque

        self.radius_m = float(radius_m)
        self._t: deque[float] = deque(maxlen=history)
        self._p: deque[np.ndarray] = deque(maxlen=history)

    def clear(self) -> None:
        self._t.clear()
        self._p.clear()

    def add(self, t_s: float, sensors_m: np.ndarray) -> None:
        self._t.append(float(t_s))
        self._p.append(np.asarray(sensors_m, dtype=np.float64).reshape(-1, 3).copy())

    def still_s(self, sensor_id: int) -> float:
        """[s] for a reading of sensor_id arriving with the latest positions (0.0 before two
        actions or for an unknown sensor)."""
        if len(self._t) < 2 or not 0 <= sensor_id < self._p[-1].shape[0]:
            return 0.0
        t = list(self._t)
        held = still_time_s(t, [p[sensor_id] for p in self._p], self.radius_m)
        return max(0.0, held - (t[-1] - t[-2]))


@dataclass(frozen=True, slots=True)
class RangeEstimate:
    """A range implied by one rssi reading.

    range_m: range [m], clipped to [min_range_m, max_range_m]. sigma_m: its 1-sigma [m] (first
    order; capped at max_range_m). capped: the uncapped range exceeded max_range_m (no or weak
    odour: treat as weak "far away" evidence).
    """

    range_m: float
    sigma_m: float
    capped: bool


@dataclass(frozen=True, slots=True)
class RssiJacobians:
    """A prediction and its Jacobians at M offsets (:meth:`RssiModel.predict_jacobians`).

    pred_db: (M,) predicted rssi [dB]. d_source: (M, 3) d pred / d source position [dB/m].
    d_a: (M,) d pred / d A [-] (ones). d_n: (M,) d pred / d n [dB]. d_drift: (M, 3) d pred /
    d w [dB m] for the drift w [1/m]."""

    pred_db: np.ndarray
    d_source: np.ndarray
    d_a: np.ndarray
    d_n: np.ndarray
    d_drift: np.ndarray


@dataclass(frozen=True, slots=True, kw_only=True)
class RssiModel:
    """The calibrated log-distance model, the one place its formula is written::

        rssi = 10 log10(c_ppm + floor_ppm) = a_db - 10 n log10(d_eff / 1 m),
        d_eff = max(sqrt(d^2 + near_field_m^2), min_range_m)

    and, for a plume carried by a mean flow, the advection-diffusion drift term
    (10 / ln 10) (w . delta - |w| d), delta = sensor - source (:meth:`drift_db`; zero by
    default).

    Every stage (frontend, factors, landmark manager, EKF, multilateration fit, seeker) takes
    this object whole. Methods are vectorised: array inputs broadcast and give arrays; a
    Python float (or 0-d input) gives a float. Residuals are predicted - measured [dB].
    """

    a_db: float = 0.0  # rssi at 1 m [dB re 1 ppm]: the calibrated source strength
    n: float = 2.0  # path-loss exponent (> 0)
    sigma_db: float = 3.0  # rssi noise 1-sigma of one reading [dB]
    # integrated autocorrelation time of the rssi residuals [readings] at the calibrated
    # sampling rate (1 = independent; see residual_correlation_time and factor_sigma_db)
    correlation_readings: float = 1.0
    floor_ppm: float = 0.01  # added before the log so zero concentration is finite [ppm]
    min_range_m: float = 0.005  # d_eff is clamped below at this [m]; ranges are clipped to it
    max_range_m: float = 2.0  # inverted ranges are clipped to this [m] (capped: weak evidence)
    # near-field radius d0 [m]: a source has a finite size and its core saturates; 0 = plain
    near_field_m: float = 0.0
    # detection level above the floor [ppm]: a reading at or below censor_db is a
    # non-detection (censored); 0 = every reading is exact
    detect_ppm: float = 0.0
    # how the estimators weigh correlated residuals: "inflated" (each reading independent
    # with factor_sigma_db) or "ar1" (a first-order Gauss-Markov residual, see ar1_phi)
    residual_model: str = "inflated"
    # the residual sigma's growth with distance (see sigma_at): the sigma [dB] of a reading at
    # the source (0 = off: sigma_db at every distance) and the length over which it grows to
    # sigma_db [m]
    sigma_near_db: float = 0.0
    sigma_length_m: float = 0.1
    # how long the sensor must have held still [s] (within still_radius_m [m]) for a reading to
    # take the distance-dependent sigma; a reading taken sooner or while moving keeps sigma_db
    # (the sensor's lag makes it report air it passed: see sigma_at)
    settle_s: float = 4.0
    still_radius_m: float = STILL_RADIUS_M
    # the plume's drift w = V / (2 D) [1/m], world frame: the mean air velocity V [m/s] over
    # twice the eddy diffusivity D [m^2/s]. It adds (10 / ln 10) (w . delta - |w| d) [dB] to
    # the prediction at offset delta = sensor - source, d = |delta| (see drift_db); (0, 0, 0)
    # is the isotropic model. Only the methods that take offsets see it (drift_db,
    # predict_offsets, predict_jacobians); the distance-only ones stay isotropic.
    drift_per_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # smoothing of |w| at w = 0 [1/m]: |w| is taken as sqrt(|w|^2 + eps^2) - eps, which is 0
    # with a zero gradient at w = 0 (|w| itself has no derivative there)
    drift_eps_per_m: float = 0.1

    def __post_init__(self) -> None:
        try:
            drift = tuple(float(v) for v in self.drift_per_m)
        except (TypeError, ValueError) as e:
            raise ConfigError(
                f"drift_per_m must be three numbers [1/m], got {self.drift_per_m!r}"
            ) from e
        if len(drift) != 3 or not all(math.isfinite(v) for v in drift):
            raise ConfigError(f"drift_per_m must be three finite numbers [1/m], got {drift!r}")
        object.__setattr__(self, "drift_per_m", drift)
        if not (math.isfinite(self.drift_eps_per_m) and self.drift_eps_per_m > 0):
            raise ConfigError(
                f"drift_eps_per_m must be a positive finite number, got {self.drift_eps_per_m!r}"
            )
        if not math.isfinite(self.a_db):
            raise ConfigError(f"a_db must be finite, got {self.a_db!r}")
        for name in ("n", "sigma_db", "floor_ppm", "min_range_m", "max_range_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
        for name in ("near_field_m", "detect_ppm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")
        if not (math.isfinite(self.correlation_readings) and self.correlation_readings >= 1.0):
            raise ConfigError(
                "correlation_readings must be a finite number >= 1, "
                f"got {self.correlation_readings!r}"
            )
        if self.min_range_m >= self.max_range_m:
            raise ConfigError(
                f"min_range_m ({self.min_range_m}) must be below max_range_m ({self.max_range_m})"
            )
        if self.residual_model not in RESIDUAL_MODELS:
            raise ConfigError(
                f"residual_model must be one of {RESIDUAL_MODELS}, got {self.residual_model!r}"
            )
        if not (math.isfinite(self.sigma_near_db) and 0.0 <= self.sigma_near_db <= self.sigma_db):
            raise ConfigError(
                f"sigma_near_db must be in [0, sigma_db = {self.sigma_db}], "
                f"got {self.sigma_near_db!r}"
            )
        if not (math.isfinite(self.sigma_length_m) and self.sigma_length_m > 0):
            raise ConfigError(
                f"sigma_length_m must be a positive finite number, got {self.sigma_length_m!r}"
            )
        for name in ("settle_s", "still_radius_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")

    # -- loading ---------------------------------------------------------------------------
    @classmethod
    def from_toml(cls, text: str, **overrides) -> RssiModel:
        """The model of a calibration TOML (its ``[log_distance_fit]`` table, as written by
        scripts/calibrate_sim.py); other fields from overrides. Raises ConfigError."""
        return LogDistanceFit.from_toml(text).to_model(**overrides)

    # -- sigmas and detection ---------------------------------------------------------------
    @property
    def factor_sigma_db(self) -> float:
        """sigma_db * sqrt(correlation_readings) [dB]: the per-reading sigma under which N
        readings treated as independent carry the information of N / correlation_readings
        independent ones (the variance of a mean of correlated residuals)."""
        return self.sigma_db * math.sqrt(self.correlation_readings)

    @property
    def effective_sigma_db(self) -> float:
        """Alias of :attr:`factor_sigma_db`."""
        return self.factor_sigma_db

    # -- the residual sigma's growth with distance ------------------------------------------
    @property
    def heteroscedastic(self) -> bool:
        """The residual sigma depends on the sensor-source distance (sigma_near_db > 0)."""
        return self.sigma_near_db > 0.0

    def sigma_at(self, d_m, still_s=math.inf):
        """The 1-sigma [dB] of one reading at sensor-source distance(s) d_m [m], taken after
        the sensor had held still for still_s [s]::

            sigma(d)^2 = sigma_near^2 + (sigma_db^2 - sigma_near^2) (1 - exp(-(d / ell)^2))

        for a settled reading (still_s >= settle_s), sigma_db for one taken sooner or while
        moving; sigma_near = sigma_near_db, ell = sigma_length_m. A turbulent plume is
        intermittent: next to the source every puff passes the sensor and the log-concentration
        varies by a dB or two, farther out the sensor sees puffs and gaps and it varies by
        5-10 dB. A moving MOX or EC sensor reports the air it passed seconds ago (its rise and
        decay lag), which in the steep field near a source costs as much as the plume's own
        variation, so only a settled reading gets the near-source sigma. Without a near sigma
        (sigma_near_db = 0) this is sigma_db everywhere. Floats in, floats out; arrays
        broadcast."""
        if not self.heteroscedastic:
            if type(d_m) is float and type(still_s) is float:
                return self.sigma_db
            out = np.full(np.broadcast(np.asarray(d_m), np.asarray(still_s)).shape, self.sigma_db)
            return float(out) if out.ndim == 0 else out
        s0, s1 = self.sigma_near_db, self.sigma_db
        if type(d_m) is float and type(still_s) is float:
            if still_s < self.settle_s:
                return s1
            g = 1.0 - math.exp(-((d_m / self.sigma_length_m) ** 2))
            return math.sqrt(s0 * s0 + (s1 * s1 - s0 * s0) * g)
        d = np.asarray(d_m, dtype=np.float64)
        g = -np.expm1(-((d / self.sigma_length_m) ** 2))
        settled = np.asarray(still_s, dtype=np.float64) >= self.settle_s
        out = np.where(settled, np.sqrt(s0 * s0 + (s1 * s1 - s0 * s0) * g), s1)
        return float(out) if out.ndim == 0 else out

    def factor_sigma_at(self, d_m, var_m2=0.0, still_s=math.inf):
        """The weight-carrying sigma [dB] of a reading at distance(s) d_m [m] from a source
        whose position is known to a variance var_m2 (the trace of its 3x3 covariance [m^2]),
        taken after the sensor held still for still_s [s]: :meth:`sigma_at` at sqrt(d^2 + var)
        (the root of the expected squared distance), times sqrt(correlation_readings) as
        :attr:`factor_sigma_db`. Equal to factor_sigma_db everywhere without a near sigma.
        The estimators fix it per reading when the reading arrives, from the landmark estimate
        of that moment and the sensor's still time (:func:`still_time_s`): a weight, not a
        function of the state (a state-dependent sigma would pull the estimate toward
        distances where readings weigh less)."""
        root = math.sqrt(self.correlation_readings)
        if type(d_m) is float and type(var_m2) is float and type(still_s) is float:
            return self.sigma_at(math.sqrt(d_m * d_m + var_m2), still_s) * root
        d = np.asarray(d_m, dtype=np.float64)
        r = np.sqrt(d * d + np.asarray(var_m2, np.float64))
        out = np.asarray(self.sigma_at(r, np.asarray(still_s, np.float64))) * root
        return float(out) if out.ndim == 0 else out

    # -- the AR(1) residual model (residual_model = "ar1") ----------------------------------
    @property
    def ar1(self) -> bool:
        """The estimators chain detected readings as an AR(1) residual (residual_model)."""
        return self.residual_model == "ar1"

    @property
    def ar1_phi(self) -> float:
        """The AR(1) coefficient per reading, (tau - 1) / (tau + 1), tau =
        correlation_readings.

        The residuals r_k (predicted - measured, [dB], in the order the estimator receives the
        readings) are modelled as r_k = phi r_(k-1) + w_k, stationary 1-sigma sigma_db,
        innovation w_k ~ N(0, sigma_db^2 (1 - phi^2)). tau is the *integrated* autocorrelation
        time the calibration measures (:func:`residual_correlation_time`), and an AR(1)
        sequence has tau = (1 + phi) / (1 - phi); inverting that keeps what the inflated model
        already gets right: N readings inform a constant offset as N / tau independent ones.
        (exp(-1 / tau) would read tau as an e-folding time: twice the integrated time, so it
        halves the information on a constant and overweights differences.)"""
        return ar1_phi(self.correlation_readings)

    def ar1_coefficient(self, gap: int) -> float:
        """phi^gap: the AR(1) link between a reading and the one gap >= 1 readings before it
        (the readings in between marginalised out: still the exact AR(1) conditional); 0 (no
        link, a new chain) when that is below AR1_MIN_COEFFICIENT."""
        if gap < 1:
            raise MeasurementError(f"an AR(1) gap must be >= 1 reading, got {gap}")
        c = self.ar1_phi**gap
        return c if c >= AR1_MIN_COEFFICIENT else 0.0

    def ar1_sigma_db(self, coefficient: float) -> float:
        """The 1-sigma [dB] of r_k - c r_(k-gap) for c = :meth:`ar1_coefficient` (gap):
        sigma_db sqrt(1 - c^2) (c = 0: the stationary sigma_db, the first reading of a
        chain)."""
        return self.sigma_db * math.sqrt(1.0 - coefficient * coefficient)

    @property
    def censor_db(self) -> float | None:
        """The rssi [dB] at or below which a reading is a non-detection; None without a
        detection level."""
        return (
            None if self.detect_ppm == 0.0 else 10.0 * math.log10(self.floor_ppm + self.detect_ppm)
        )

    def with_censor_db(self, censor_db: float | None) -> RssiModel:
        """This model with its detection level at censor_db [dB] (up to rounding): detect_ppm
        set from floor_ppm, which is halved first when the level lies below the floor's rssi;
        None: no detection level."""
        if censor_db is None:
            return replace(self, detect_ppm=0.0)
        if not math.isfinite(censor_db):
            raise ConfigError(f"censor_db must be finite or None, got {censor_db!r}")
        level = 10.0 ** (censor_db / 10.0)
        floor = self.floor_ppm if self.floor_ppm < level else 0.5 * level
        return replace(self, floor_ppm=floor, detect_ppm=level - floor)

    def is_censored(self, z_db):
        """z_db [dB] is a non-detection (at or below censor_db; never without one)."""
        c = self.censor_db
        if type(z_db) is float:
            return c is not None and z_db <= c
        z = np.asarray(z_db, dtype=np.float64)
        out = np.zeros(z.shape, bool) if c is None else z <= c
        return bool(out) if out.ndim == 0 else out

    def total_sigma_db(self, meas_sigma_db: float = 0.0) -> float:
        """sqrt(sigma_db^2 + meas_sigma_db^2) [dB]."""
        return math.hypot(self.sigma_db, meas_sigma_db)

    # -- the measurement function -------------------------------------------------------------
    # Python floats take a math path (the factors' error functions call these per reading);
    # arrays (and numpy scalars) a numpy one. Both round alike except math.hypot vs np.hypot.
    def d_eff(self, d_m):
        """max(sqrt(d^2 + near_field_m^2), min_range_m) [m] at distance(s) d_m [m]."""
        if type(d_m) is float:
            de = math.hypot(d_m, self.near_field_m)
            return de if de >= self.min_range_m else self.min_range_m
        out = np.maximum(np.hypot(d_m, self.near_field_m), self.min_range_m)
        return float(out) if out.ndim == 0 else out

    def predict(self, d_m, a_db=None, *, n: float | None = None):
        """Expected rssi [dB] at distance(s) d_m [m] for source strength a_db [dB] (None: the
        calibrated a_db; arrays broadcast). n: the path-loss exponent when it is estimated
        (None: the calibrated n)."""
        a = self.a_db if a_db is None else a_db
        n_ = self.n if n is None else n
        if type(d_m) is float:
            return a - 10.0 * n_ * math.log10(self.d_eff(d_m))
        out = a - 10.0 * n_ * np.log10(self.d_eff(d_m))
        return float(out) if np.ndim(out) == 0 else out

    predict_rssi = predict  # the frontend's name; kept for one release

    def slope(self, d_m, *, n: float | None = None):
        """d predict / d d [dB/m] at distance(s) d_m [m]: -10 n / ln10 * d / d_eff^2, 0 where
        d_eff is clamped (the direction to a coincident source is undefined)."""
        n_ = self.n if n is None else n
        if type(d_m) is float:
            de_s = math.hypot(d_m, self.near_field_m)
            if de_s < self.min_range_m:
                return 0.0
            return -n_ * _TEN_OVER_LN10 / de_s * (d_m / de_s)
        d = np.asarray(d_m, dtype=np.float64)
        de = np.hypot(d, self.near_field_m)
        safe = np.maximum(de, self.min_range_m)
        out = np.where(de < self.min_range_m, 0.0, -n_ * _TEN_OVER_LN10 / safe * (d / safe))
        return float(out) if out.ndim == 0 else out

    def d_eff_sq(self, d_sq_m2):
        """d_eff^2 [m^2] from squared distance(s) [m^2]: max(d^2 + d0^2, min_range_m^2)."""
        return np.maximum(
            np.asarray(d_sq_m2, dtype=np.float64) + self.near_field_m**2, self.min_range_m**2
        )

    def predict_sq(self, d_sq_m2, a_db=None, *, n: float | None = None):
        """:meth:`predict` from squared distances (M,) [m^2] (no square root: the vectorised
        factors and fits work on squared offsets)."""
        a = self.a_db if a_db is None else a_db
        n_ = self.n if n is None else n
        return a - 10.0 * n_ * self.log10_d_eff_sq(d_sq_m2)

    def log10_d_eff_sq(self, d_sq_m2):
        """log10(d_eff) from squared distances [m^2]: -(d predict / d n) / 10."""
        return 0.5 * np.log10(self.d_eff_sq(d_sq_m2))

    def log10_d_eff(self, d_m):
        """log10(d_eff) at distance(s) d_m [m]: -(d predict / d n) / 10."""
        if type(d_m) is float:
            return math.log10(self.d_eff(d_m))
        return np.log10(self.d_eff(d_m))

    def gradient(self, diff_m, *, n: float | None = None, zero_clamped: bool = True):
        """d predict / d source position [dB/m] for offsets diff_m = source - sensor (M, 3)
        [m]: -10 n / ln10 * diff / d_eff^2 per row; rows where d_eff is clamped are 0
        (zero_clamped=False: the clamped d_eff is used instead). Returns (M, 3)."""
        n_ = self.n if n is None else n
        diff = np.asarray(diff_m, dtype=np.float64).reshape(-1, 3)
        x, y, z = diff[:, 0], diff[:, 1], diff[:, 2]  # by columns: a row sum is far slower
        d2 = (x * x + y * y + z * z) + self.near_field_m**2
        clamped = d2 < self.min_range_m**2
        d2 = np.where(clamped, self.min_range_m**2, d2)
        g = -n_ * _TEN_OVER_LN10 * diff / d2[:, None]
        return np.where(clamped[:, None], 0.0, g) if zero_clamped else g

    def profile_terms(
        self, diff_m: np.ndarray, *, n: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(predict at A = 0 (M,) [dB], gradient in source position (M, 3) [dB/m]) for offsets
        diff_m = source - sensor (M, 3) [m]: the two terms of a fit that profiles A out (the
        landmark initialisation). Computed through ln(d_eff^2) with the clamped d_eff (never
        zeroed); equal to :meth:`predict_sq` and :meth:`gradient` up to rounding."""
        k = 10.0 * (self.n if n is None else n) / np.log(10.0)
        diff = np.asarray(diff_m, dtype=np.float64).reshape(-1, 3)
        sq = diff * diff  # summed by column: np.sum(diff**2, axis=1)'s order, 2x faster
        d2 = self.d_eff_sq(sq[:, 0] + sq[:, 1] + sq[:, 2])
        return -0.5 * k * np.log(d2), -k * diff / d2[:, None]

    def gradient_at(self, diff_m: np.ndarray, d_m: float) -> np.ndarray:
        """:meth:`gradient` of one offset diff_m = source - sensor (3,) [m] whose norm d_m [m]
        is known: -10 n / ln10 * diff / d_eff(d)^2 (the clamped d_eff, never zeroed)."""
        de = self.d_eff(d_m)
        return -self.n * _TEN_OVER_LN10 * np.asarray(diff_m, dtype=np.float64) / (de * de)

    def residual(self, pred_db, z_db):
        """(r, dr_dpred) of predicted rssi pred_db against reading(s) z_db [dB], broadcast:
        r = pred - z for a detection; for a non-detection (z <= censor_db) the one-sided
        r = max(0, pred - censor_db), with dr_dpred = 1 where pred > censor_db, else 0 (the
        reading is explained: no information). Floats in, floats out."""
        c = self.censor_db
        if type(pred_db) is float and type(z_db) is float:
            if c is not None and z_db <= c:
                e = pred_db - c
                return (e, 1.0) if e > 0.0 else (0.0, 0.0)
            return pred_db - z_db, 1.0
        p = np.asarray(pred_db, dtype=np.float64)
        z = np.asarray(z_db, dtype=np.float64)
        if c is None:
            r = p - z
            dr = np.ones_like(r)
        else:
            cen = z <= c
            e = p - c
            r = np.where(cen, np.maximum(e, 0.0), p - z)
            dr = np.where(cen & (e <= 0.0), 0.0, 1.0) * np.ones_like(r)
        if r.ndim == 0:
            return float(r), float(dr)
        return r, dr

    # -- the plume's drift: the mean flow's advection-diffusion term ----------------------------
    @property
    def has_drift(self) -> bool:
        """The model has a non-zero drift (drift_per_m): its mean is not isotropic."""
        return any(v != 0.0 for v in self.drift_per_m)

    def _drift_array(self, drift_per_m) -> np.ndarray:
        w = np.asarray(self.drift_per_m if drift_per_m is None else drift_per_m, np.float64)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise MeasurementError(f"a drift is three finite numbers [1/m], got {w!r}")
        return w

    def drift_db(self, offsets_m, drift_per_m=None) -> np.ndarray:
        """The drift term [dB] at offsets delta = sensor - source (M, 3) [m]::

            (10 / ln 10) (w . delta - |w|_s d),   d = |delta|,
            |w|_s = sqrt(|w|^2 + eps^2) - eps,    eps = drift_eps_per_m

        the log of the advection-diffusion mean exp((V . delta - |V| d) / (2 D)) with
        w = V / (2 D) (drift_per_m, or the given (3,) drift_per_m [1/m]): about 0 straight
        downwind (eps d (10 / ln 10) above it), -2 |w|_s d (10 / ln 10) straight upwind, 0
        for w = 0 and at the source. Returns (M,)."""
        delta = np.asarray(offsets_m, dtype=np.float64).reshape(-1, 3)
        w = self._drift_array(drift_per_m)
        eps = self.drift_eps_per_m
        w_s = math.sqrt(float(w @ w) + eps * eps) - eps
        d = np.sqrt(np.einsum("mk,mk->m", delta, delta))
        return _TEN_OVER_LN10 * (delta @ w - w_s * d)

    def predict_offsets(self, offsets_m, a_db=None, *, n: float | None = None, drift_per_m=None):
        """Expected rssi [dB] (M,) at offsets delta = sensor - source (M, 3) [m]: the
        log-distance prediction at |delta| (:meth:`predict_sq`, near field and clamp) plus
        :meth:`drift_db`. a_db: strength(s) [dB] broadcast over M (None: calibrated); n: the
        path-loss exponent (None: calibrated); drift_per_m (3,) [1/m] (None: the model's).
        With a zero drift this equals predict_sq(|delta|^2)."""
        delta = np.asarray(offsets_m, dtype=np.float64).reshape(-1, 3)
        pred = self.predict_sq(np.einsum("mk,mk->m", delta, delta), a_db, n=n)
        w = self._drift_array(drift_per_m)
        if not np.any(w):
            return pred
        return pred + self.drift_db(delta, w)

    def predict_jacobians(
        self, offsets_m, a_db=None, *, n: float | None = None, drift_per_m=None
    ) -> RssiJacobians:
        """:meth:`predict_offsets` with its exact Jacobians in the source position, A, n and
        the drift (w, as drift_per_m) at offsets delta = sensor - source (M, 3) [m]::

            d pred / d source = 10 n / ln10 delta / d_eff^2 - (10 / ln10) (w - |w|_s delta / d)
            d pred / d A      = 1
            d pred / d n      = -10 log10(d_eff)
            d pred / d w      = (10 / ln10) (delta - d w / sqrt(|w|^2 + eps^2))

        The log-distance part's position derivative is 0 where d_eff is clamped (as in
        :meth:`gradient`); the drift part's |w|_s delta / d is 0 at d = 0 (the source: a
        subgradient of d there). d pred / d sensor = -d pred / d source."""
        delta = np.asarray(offsets_m, dtype=np.float64).reshape(-1, 3)
        w = self._drift_array(drift_per_m)
        n_ = self.n if n is None else float(n)
        d_sq = np.einsum("mk,mk->m", delta, delta)
        pred = self.predict_sq(d_sq, a_db, n=n_)
        pred = np.broadcast_to(pred, d_sq.shape).astype(np.float64, copy=True)
        # the log-distance part: gradient() takes diff = source - sensor = -delta
        d_src = self.gradient(-delta, n=n_)
        d_n = -10.0 * self.log10_d_eff_sq(d_sq)
        eps = self.drift_eps_per_m
        root = math.sqrt(float(w @ w) + eps * eps)
        w_s = root - eps
        d = np.sqrt(d_sq)
        safe = np.where(d > 0.0, d, 1.0)
        unit = np.where((d > 0.0)[:, None], delta / safe[:, None], 0.0)  # d |delta| / d delta
        pred += _TEN_OVER_LN10 * (delta @ w - w_s * d)
        d_src -= _TEN_OVER_LN10 * (w[None, :] - w_s * unit)
        d_w = _TEN_OVER_LN10 * (delta - d[:, None] * (w / root)[None, :])
        return RssiJacobians(
            pred_db=pred, d_source=d_src, d_a=np.ones(d_sq.shape), d_n=d_n, d_drift=d_w
        )

    # -- concentrations and the inverse --------------------------------------------------------
    def rssi_from_concentration(self, c_ppm):
        """rssi [dB] from concentration [ppm] (negative values are clipped to 0 first)."""
        c = np.maximum(np.asarray(c_ppm, dtype=np.float64), 0.0)
        out = 10.0 * np.log10(c + self.floor_ppm)
        return float(out) if out.ndim == 0 else out

    def rssi_sigma_from_concentration(self, c_ppm, c_se_ppm):
        """Measurement part of the rssi 1-sigma [dB] from a concentration standard error [ppm].

        First order: d rssi / d c = 10 / (ln 10 (c + floor)). The model's sigma_db is not
        included (see :meth:`total_sigma_db`).
        """
        c = np.maximum(np.asarray(c_ppm, dtype=np.float64), 0.0)
        out = _TEN_OVER_LN10 * np.abs(np.asarray(c_se_ppm, dtype=np.float64)) / (c + self.floor_ppm)
        return float(out) if out.ndim == 0 else out

    def range_from_rssi(self, z: float, meas_sigma_db: float = 0.0) -> RangeEstimate:
        """Range [m] and its first-order 1-sigma [m] from one rssi [dB] at the calibrated A.

        d_eff = 10^((A - rssi) / (10 n)), d = sqrt(d_eff^2 - d0^2) (d = d_eff without a near
        field); sigma_d = d_eff^2 ln10 / (10 n d) * sqrt(sigma_db^2 + meas^2). The range is
        clipped into [min_range_m, max_range_m] and sigma is capped at max_range_m.
        """
        if not (math.isfinite(z) and math.isfinite(meas_sigma_db)):
            raise MeasurementError(
                f"rssi and its sigma must be finite, got {z!r}, {meas_sigma_db!r}"
            )
        exponent = (self.a_db - z) / (10.0 * self.n)
        # exponent > log10(max) means capped; avoid overflow for very weak readings.
        capped = exponent > math.log10(self.max_range_m)
        d0 = self.near_field_m
        if capped:
            d = self.max_range_m
        else:
            d_eff = 10.0**exponent
            d = max(math.sqrt(max(d_eff * d_eff - d0 * d0, 0.0)), self.min_range_m)
        d_eff = math.hypot(d, d0)
        sigma_rssi = self.total_sigma_db(meas_sigma_db)
        sigma_d = min(d_eff * d_eff / d * _LN10 / (10.0 * self.n) * sigma_rssi, self.max_range_m)
        return RangeEstimate(range_m=float(d), sigma_m=float(sigma_d), capped=bool(capped))

    # -- several sources at once ------------------------------------------------------------
    def predict_sum(
        self, sensors_m, sources_m, a_db, *, n: float | None = None, background_db=None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The reading when several sources add in concentration, with its exact Jacobians.

        Each source j contributes 10^(p_j / 10) in concentration, p_j = :meth:`predict` at its
        distance (near field and clamp as for one source) and its own strength a_db[j]; the
        sum is converted to dB once::

            pred = 10 log10( sum_j 10^(p_j / 10) )       (= p_0 for a single source)

        sensors_m (M, 3) [m], sources_m (J, 3) [m], a_db (J,) [dB]; n: the path-loss exponent
        when it is estimated (None: the calibrated n). Returns (pred (M,) [dB], d pred / d
        sources_m (M, J, 3) [dB/m], d pred / d a_db (M, J) [-], d pred / d sensors_m (M, 3)
        [dB/m]). d pred / d p_j is source j's share w_j of the summed concentration (each row
        of d pred / d a_db sums to 1); a source whose d_eff is clamped contributes no position
        derivative (as in :meth:`gradient`). The sum is taken by log-sum-exp, so a source far
        below the others neither underflows nor matters.

        background_db (M,) [dB] (None: none): a contribution held fixed, added in concentration
        to each reading's sum (sources whose estimate is taken as known; -inf: none for that
        reading); the shares are then each source's of the whole sum, background included,
        and a row of d pred / d a_db sums to 1 minus the background's share."""
        x = np.asarray(sensors_m, dtype=np.float64).reshape(-1, 3)
        src = np.asarray(sources_m, dtype=np.float64).reshape(-1, 3)
        a = np.asarray(a_db, dtype=np.float64).reshape(-1)
        if a.shape != (src.shape[0],) or src.shape[0] == 0:
            raise MeasurementError(
                f"predict_sum needs one strength per source (J >= 1), got {a.size} strengths "
                f"for {src.shape[0]} sources"
            )
        diff = src[None, :, :] - x[:, None, :]  # (M, J, 3) source - sensor
        d_sq = np.einsum("mjk,mjk->mj", diff, diff)
        p = self.predict_sq(d_sq, a[None, :], n=n)  # (M, J)
        if background_db is not None:  # one more column, held fixed: no derivatives
            bg = np.asarray(background_db, dtype=np.float64).reshape(-1)
            if bg.shape != (x.shape[0],) or np.any(np.isnan(bg)) or np.any(bg == math.inf):
                raise MeasurementError(
                    f"predict_sum: one background per sensor position (M = {x.shape[0]}), "
                    "finite or -inf"
                )
            p = np.concatenate([p, bg[:, None]], axis=1)
        top = np.max(p, axis=1, keepdims=True)
        lin = np.power(10.0, (p - top) / 10.0)
        total = lin.sum(axis=1, keepdims=True)
        pred = top[:, 0] + 10.0 * np.log10(total[:, 0])
        w = lin[:, : src.shape[0]] / total  # (M, J): d pred / d p_j
        g = self.gradient(diff.reshape(-1, 3), n=n).reshape(diff.shape)  # d p_j / d source_j
        d_src = w[:, :, None] * g
        return pred, d_src, w, -d_src.sum(axis=1)

    def residual_sum(
        self, sensors_m, sources_m, a_db, z_db, *, n: float | None = None, background_db=None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Residuals of readings z_db (M,) [dB] at sensors_m (M, 3) [m] under the summed model
        of :meth:`predict_sum` (background_db: its fixed contribution), with the single-source
        censoring rule of :meth:`residual` (a non-detection is one-sided: no residual while
        the prediction is at or below censor_db). Returns (r (M,) [dB], d r / d sources_m
        (M, J, 3), d r / d a_db (M, J), d r / d sensors_m (M, 3))."""
        pred, d_src, d_a, d_x = self.predict_sum(
            sensors_m, sources_m, a_db, n=n, background_db=background_db
        )
        z = np.asarray(z_db, dtype=np.float64).reshape(-1)
        if z.shape != pred.shape:
            raise MeasurementError(f"{z.size} readings for {pred.size} sensor positions")
        r, dr = self.residual(pred, z)
        r = np.asarray(r, dtype=np.float64).reshape(-1)
        dr = np.asarray(dr, dtype=np.float64).reshape(-1)
        return r, dr[:, None, None] * d_src, dr[:, None] * d_a, dr[:, None] * d_x


LogDistanceModel = RssiModel  # the name the frontend used; kept for one release


@dataclass(frozen=True, slots=True, kw_only=True)
class LogDistanceFit:
    """Least-squares fit of rssi = A - 10 n log10(d) to a calibration sweep.

    a_db, n: estimates. sigma_db: residual 1-sigma [dB] (dof-corrected).
    cov: (2, 2) covariance of (a_db, n) (readings taken as independent). n_samples: number of
    readings used. correlation_readings: integrated autocorrelation time of the residuals in
    readings (1.0 when the fit was not given run labels). near_field_m / detect_ppm: the model
    the fit was made with (see RssiModel); n_censored: readings taken as non-detections
    (fitted as censored: a Tobit maximum-likelihood fit instead of least squares).
    """

    a_db: float
    n: float
    sigma_db: float
    cov: np.ndarray
    n_samples: int
    correlation_readings: float = 1.0
    near_field_m: float = 0.0
    detect_ppm: float = 0.0
    n_censored: int = 0
    # the residual sigma's growth with distance (RssiModel.sigma_at); sigma_db is then the
    # far-field sigma; 0: a constant sigma was fitted
    sigma_near_db: float = 0.0
    sigma_length_m: float = 0.1
    settle_s: float = 4.0
    still_radius_m: float = STILL_RADIUS_M

    def to_model(self, **overrides) -> RssiModel:
        """An RssiModel with the fitted A, n, sigma (and its growth with distance),
        correlation, near field and detection level (other fields from overrides)."""
        kw = {
            "a_db": self.a_db,
            "n": self.n,
            "sigma_db": self.sigma_db,
            "correlation_readings": self.correlation_readings,
            "near_field_m": self.near_field_m,
            "detect_ppm": self.detect_ppm,
            "sigma_near_db": self.sigma_near_db,
            "sigma_length_m": self.sigma_length_m,
            "settle_s": self.settle_s,
            "still_radius_m": self.still_radius_m,
            **overrides,
        }
        return RssiModel(**kw)

    def to_toml(self) -> str:
        """TOML text of the fit, table ``[log_distance_fit]`` (cov as a 2x2 array)."""
        table = {
            "a_db": float(self.a_db),
            "n": float(self.n),
            "sigma_db": float(self.sigma_db),
            "cov": [[float(x) for x in row] for row in np.asarray(self.cov)],
            "n_samples": int(self.n_samples),
            "correlation_readings": float(self.correlation_readings),
            "near_field_m": float(self.near_field_m),
            "detect_ppm": float(self.detect_ppm),
            "n_censored": int(self.n_censored),
        }
        if self.sigma_near_db > 0.0:
            table["sigma_near_db"] = float(self.sigma_near_db)
            table["sigma_length_m"] = float(self.sigma_length_m)
            table["settle_s"] = float(self.settle_s)
            table["still_radius_m"] = float(self.still_radius_m)
        return tomli_w.dumps({"log_distance_fit": table})

    @classmethod
    def from_toml(cls, text: str) -> LogDistanceFit:
        """Parse :meth:`to_toml` output. Raises ConfigError on malformed text."""
        try:
            table = tomllib.loads(text)["log_distance_fit"]
            cov = np.asarray(table["cov"], dtype=np.float64)
            fit = cls(
                a_db=float(table["a_db"]),
                n=float(table["n"]),
                sigma_db=float(table["sigma_db"]),
                cov=cov,
                n_samples=int(table["n_samples"]),
                correlation_readings=float(table.get("correlation_readings", 1.0)),
                near_field_m=float(table.get("near_field_m", 0.0)),
                detect_ppm=float(table.get("detect_ppm", 0.0)),
                n_censored=int(table.get("n_censored", 0)),
                sigma_near_db=float(table.get("sigma_near_db", 0.0)),
                sigma_length_m=float(table.get("sigma_length_m", 0.1)),
                settle_s=float(table.get("settle_s", 4.0)),
                still_radius_m=float(table.get("still_radius_m", STILL_RADIUS_M)),
            )
        except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"not a log-distance fit TOML ([log_distance_fit] table): {e}") from e
        if fit.cov.shape != (2, 2):
            raise ConfigError(f"log_distance_fit.cov must be 2x2, got shape {fit.cov.shape}")
        return fit


def detected_residuals(
    model: RssiModel, distances_m, rssi, still_s=math.inf
) -> tuple[np.ndarray, np.ndarray]:
    """(mask of detected readings, their residuals about E[rssi | detected, d]).

    Without a detection level this is rssi - predict(d) for every reading. With one, only
    readings above censor_db count, and their expected value is the truncated-normal mean
    mu + sigma phi(a) / (1 - Phi(a)), a = (censor_db - mu) / sigma: far from the source only the
    high readings are detected, so plain residuals carry a distance-dependent offset that a
    sweep (distance changing slowly) turns into spurious correlation."""
    d = np.asarray(distances_m, dtype=np.float64).ravel()
    mu = np.asarray(model.predict(d), dtype=np.float64).reshape(-1)
    st = np.broadcast_to(np.asarray(still_s, dtype=np.float64), d.shape)
    return detected_residuals_at(model, mu, rssi, model.sigma_at(d, st))


def detected_residuals_at(
    model: RssiModel, pred_db, rssi, sigma_db
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`detected_residuals` about given predictions: pred_db (M,) [dB] the predicted
    readings (e.g. through the sensor's response, oio_slam.models.response), rssi (M,) [dB]
    the readings, sigma_db (M,) or scalar [dB] each reading's sigma (the truncated-normal
    mean's scale). Returns (mask of detected readings (M,), their residuals)."""
    from scipy.special import log_ndtr

    mu = np.asarray(pred_db, dtype=np.float64).ravel()
    y = np.asarray(rssi, dtype=np.float64).ravel()
    if mu.shape != y.shape:
        raise MeasurementError(f"{mu.size} predictions for {y.size} readings")
    c = model.censor_db
    if c is None:
        return np.ones(y.size, bool), y - mu
    det = y > c
    s = np.broadcast_to(np.asarray(sigma_db, dtype=np.float64), y.shape)[det]
    a = (c - mu[det]) / s
    mills = np.exp(-0.5 * a * a - log_ndtr(-a)) / math.sqrt(2.0 * math.pi)  # phi(a) / (1 - Phi(a))
    return det, y[det] - (mu[det] + s * mills)


def residual_correlation_time(residuals, runs) -> float:
    """Integrated autocorrelation time tau = 1 + 2 sum_k rho_k [readings] of residual
    sequences, >= 1.

    residuals: (N,) residuals in time order within each run. runs: (N,) run labels; each run
    is one contiguous recording, demeaned on its own (a per-run offset is what an estimator's
    source-strength variable absorbs, not reading-to-reading correlation). The autocovariance
    is pooled over runs and summed over its initial positive sequence (up to the first lag
    where rho_k <= 0; Geyer's truncation), which avoids the noise of the long tail. For an
    AR(1) sequence with coefficient phi, tau = (1 + phi) / (1 - phi).
    """
    r = np.asarray(residuals, dtype=np.float64).ravel()
    lab = np.asarray(runs).ravel()
    if r.shape != lab.shape:
        raise MeasurementError(f"residuals ({r.size}) and run labels ({lab.size}) differ in length")
    seqs = []
    for u in dict.fromkeys(lab.tolist()):
        x = r[lab == u]
        if x.size >= 2:
            seqs.append(x - x.mean())
    if not seqs:
        return 1.0
    var = sum(float(x @ x) for x in seqs)
    if var <= 0.0:
        return 1.0
    total = 0.0
    lags = 0
    for k in range(1, max(x.size for x in seqs)):
        rho = sum(float(x[:-k] @ x[k:]) for x in seqs if x.size > k) / var
        if rho <= 0.0:
            break
        total += rho
        lags = k
    # Demeaning each run lowers every autocovariance by about var(run mean) = sigma^2 tau / m
    # (m: run length), which biases tau low by ~20 % for runs of 100-150 readings at tau ~ 8.
    # With rho_k = rho_hat_k (1 - tau/m) + tau/m summed over the same lags:
    # tau = (1 + 2 S) / (1 + 2 (S - K) / m), S = sum of rho_hat, K = number of lags.
    m = sum(x.size**2 for x in seqs) / sum(x.size for x in seqs)
    denom = 1.0 + 2.0 * (total - lags) / m
    tau = (1.0 + 2.0 * total) / denom if denom > 0.25 else 1.0 + 2.0 * total
    return float(max(tau, 1.0))


def fit_log_distance(
    distances_m,
    rssi,
    runs=None,
    *,
    near_field_m: float = 0.0,
    floor_ppm: float = 0.01,
    detect_ppm: float = 0.0,
    heteroscedastic: bool = False,
    fit_near_field: bool = False,
    still_s=None,
    settle_s: float = 4.0,
    still_radius_m: float = STILL_RADIUS_M,
) -> LogDistanceFit:
    """Fit A, n, sigma of rssi = A - 10 n log10(d_eff), d_eff = sqrt(d^2 + near_field_m^2).

    distances_m: (N,) known source distances [m] > 0, at least two distinct values.
    rssi: (N,) readings [dB] (e.g. ``model.rssi_from_concentration(c_ppm)``). Needs N >= 3.
    runs: optional (N,) run labels, readings in time order within each run; when given, the
    residuals' correlation time is measured (:func:`residual_correlation_time` on
    :func:`detected_residuals`), else taken as 1 (independent readings).
    detect_ppm > 0: readings at or below 10 log10(floor_ppm + detect_ppm) are non-detections and
    the fit is a Tobit maximum-likelihood fit (censored Gaussian): a plain least-squares fit
    would take "nothing detected" for "the floor value was measured" and bend the curve down.
    Returns the estimates and the (2, 2) covariance of (A, n): sigma^2 (X^T X)^-1 for least
    squares, the inverse observed information for Tobit.
    heteroscedastic: also fit the residual sigma's growth with distance (RssiModel.sigma_at:
    sigma_near_db, sigma_length_m, and sigma_db as the far-field sigma) by maximum likelihood,
    censored readings included; the correlation time is then measured on the standardised
    residuals. fit_near_field (with heteroscedastic): the near-field radius is fitted too,
    starting from near_field_m (> 0), within (0, 0.1] m. still_s: (N,) how long the sensor had
    held still within still_radius_m when each reading was taken [s] (None: every reading
    settled); readings with still_s < settle_s keep sigma_db (RssiModel.sigma_at), so the
    near-source sigma is learnt from settled readings close to the source (a few cm).
    """
    d = np.asarray(distances_m, dtype=np.float64).ravel()
    y = np.asarray(rssi, dtype=np.float64).ravel()
    if d.shape != y.shape:
        raise MeasurementError(f"distances ({d.size}) and rssi ({y.size}) differ in length")
    if runs is not None and np.asarray(runs).size != d.size:
        raise MeasurementError(
            f"run labels ({np.asarray(runs).size}) and readings ({d.size}) differ in length"
        )
    if d.size < 3:
        raise MeasurementError(f"a log-distance fit needs at least 3 readings, got {d.size}")
    if not (np.all(np.isfinite(d)) and np.all(np.isfinite(y)) and np.all(d > 0)):
        raise MeasurementError("calibration distances must be finite and > 0, rssi finite")
    for name, v in (("near_field_m", near_field_m), ("detect_ppm", detect_ppm)):
        if not (math.isfinite(v) and v >= 0):
            raise MeasurementError(f"{name} must be finite and >= 0, got {v}")
    x = -10.0 * np.log10(np.hypot(d, near_field_m))
    if np.ptp(x) <= 1e-12:
        raise MeasurementError("calibration needs at least two distinct distances")
    censored = (
        (y <= 10.0 * math.log10(floor_ppm + detect_ppm))
        if detect_ppm > 0
        else np.zeros(d.size, bool)
    )
    det = ~censored
    if det.sum() < 3 or np.ptp(x[det]) <= 1e-12:
        raise MeasurementError(
            f"calibration needs at least 3 detected readings at 2+ distances, got {int(det.sum())}"
        )
    X = np.column_stack([np.ones_like(x), x])
    try:
        theta, *_ = np.linalg.lstsq(X[det], y[det], rcond=None)
        resid = y[det] - X[det] @ theta
        dof = int(det.sum()) - 2
        sigma2 = float(resid @ resid) / max(dof, 1)
        cov = sigma2 * np.linalg.inv(X[det].T @ X[det])
    except np.linalg.LinAlgError as e:
        raise MeasurementError(f"log-distance fit is degenerate: {e}") from e
    sigma = math.sqrt(sigma2)
    if censored.any():
        theta, sigma, cov = _tobit_fit(
            X, y, censored, theta, sigma, 10.0 * math.log10(floor_ppm + detect_ppm)
        )
    sigma_near, sigma_length = 0.0, 0.1
    if heteroscedastic:
        if fit_near_field and near_field_m <= 0.0:
            raise MeasurementError("fit_near_field needs a starting near_field_m > 0")
        settled = (
            np.ones(d.size, bool)
            if still_s is None
            else np.asarray(still_s, dtype=np.float64).ravel() >= settle_s
        )
        if settled.size != d.size:
            raise MeasurementError(f"still_s ({settled.size}) and readings ({d.size}) differ")
        theta, sigma, sigma_near, sigma_length, near_field_m, cov = _heteroscedastic_fit(
            d,
            y,
            censored,
            settled,
            theta,
            sigma,
            near_field_m,
            10.0 * math.log10(floor_ppm + detect_ppm) if detect_ppm > 0 else None,
            fit_near_field,
        )
    tau = 1.0
    if runs is not None:
        fitted = RssiModel(
            a_db=float(theta[0]),
            n=float(theta[1]),
            sigma_db=float(sigma),
            floor_ppm=floor_ppm,
            near_field_m=near_field_m,
            detect_ppm=detect_ppm,
            min_range_m=min(float(d.min()), 0.005),
            sigma_near_db=sigma_near,
            sigma_length_m=sigma_length,
            settle_s=settle_s,
        )
        st = np.full(d.size, math.inf) if still_s is None else np.asarray(still_s, float).ravel()
        mask, resid = detected_residuals(fitted, d, y, st)
        if fitted.heteroscedastic:
            resid = resid / np.asarray(fitted.sigma_at(d[mask], st[mask]))
        tau = residual_correlation_time(resid, np.asarray(runs).ravel()[mask])
    fit = LogDistanceFit(
        a_db=float(theta[0]),
        n=float(theta[1]),
        sigma_db=float(sigma),
        cov=cov,
        n_samples=int(d.size),
        correlation_readings=tau,
        near_field_m=float(near_field_m),
        detect_ppm=float(detect_ppm),
        n_censored=int(censored.sum()),
        sigma_near_db=float(sigma_near),
        sigma_length_m=float(sigma_length),
        settle_s=float(settle_s),
        still_radius_m=float(still_radius_m),
    )
    logger.debug(
        "log-distance fit: A=%.3f dB n=%.3f sigma=%.3f dB (N=%d, %d censored)",
        fit.a_db,
        fit.n,
        fit.sigma_db,
        fit.n_samples,
        fit.n_censored,
    )
    return fit


@dataclass(frozen=True, slots=True, kw_only=True)
class DriftFit:
    """Maximum-likelihood fit of A, n, sigma and the drift w of the drift-aware mean
    (:meth:`RssiModel.predict_offsets`) to readings at known offsets, the non-detections
    censored (:func:`fit_log_distance_drift`).

    a_db [dB], n, sigma_db [dB], drift_per_m (3,) [1/m]: the estimates. cov: (5, 5)
    covariance of (A, n, w_x, w_y, w_z) from the inverse Hessian of the negative
    log-likelihood (readings independent: scale by the correlation time for an honest one).
    n_samples, n_censored: readings used, of them non-detections."""

    a_db: float
    n: float
    sigma_db: float
    drift_per_m: tuple[float, float, float]
    cov: np.ndarray
    n_samples: int
    n_censored: int

    def to_model(self, base: RssiModel) -> RssiModel:
        """base with the fitted A, n, sigma and drift (its near field, detection level,
        correlation time and the rest kept)."""
        return replace(
            base, a_db=self.a_db, n=self.n, sigma_db=self.sigma_db, drift_per_m=self.drift_per_m
        )


def fit_log_distance_drift(
    offsets_m, rssi, model: RssiModel, *, horizontal: bool = True, fit_drift: bool = True
) -> DriftFit:
    """Fit A, n, sigma and the drift w of rssi ~ N(predict_offsets(delta), sigma^2) by
    maximum likelihood (n > 0: fitted as log n), starting from model (its A, n, sigma;
    w = 0), with model's near
    field, clamp, drift smoothing and detection level (readings at or below censor_db are
    non-detections: a Tobit term log Phi((c - pred) / sigma)).

    offsets_m: (N, 3) sensor - source at each reading [m]; rssi: (N,) [dB], N >= 6.
    horizontal: w_z is held at 0 (a horizontal mean flow). fit_drift=False holds w at 0 (the
    isotropic model fitted the same way, for comparison). Analytic gradients from
    :meth:`RssiModel.predict_jacobians`. Raises MeasurementError on bad input or a failed
    fit."""
    from scipy.optimize import minimize
    from scipy.special import log_ndtr

    delta = np.asarray(offsets_m, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(rssi, dtype=np.float64).reshape(-1)
    if delta.shape[0] != y.size:
        raise MeasurementError(f"{delta.shape[0]} offsets for {y.size} readings")
    if y.size < 6 or not (np.all(np.isfinite(delta)) and np.all(np.isfinite(y))):
        raise MeasurementError("a drift fit needs at least 6 finite readings at finite offsets")
    c = model.censor_db
    cen = np.zeros(y.size, bool) if c is None else y <= c
    det = ~cen
    if det.sum() < 4:
        raise MeasurementError(f"a drift fit needs at least 4 detections, got {int(det.sum())}")
    n_w = (2 if horizontal else 3) if fit_drift else 0

    def unpack(p):
        w = np.zeros(3)
        w[:n_w] = p[2 : 2 + n_w]
        return p[0], math.exp(p[1]), w, math.exp(p[-1])

    def nll(p):
        a, n, w, sig = unpack(p)
        jac = model.predict_jacobians(delta, a, n=n, drift_per_m=w)
        mu = jac.pred_db
        rd = (y[det] - mu[det]) / sig
        f = 0.5 * float(rd @ rd) + det.sum() * math.log(sig)
        g_mu = np.zeros(y.size)
        g_mu[det] = -rd / sig
        g_ls = -float(rd @ rd) + float(det.sum())
        if cen.any():
            zc = (c - mu[cen]) / sig
            lc = log_ndtr(zc)
            f -= float(lc.sum())
            mills = np.exp(-0.5 * zc * zc - lc) / math.sqrt(2.0 * math.pi)
            g_mu[cen] = mills / sig
            g_ls += float(mills @ zc)
        grad = np.concatenate(
            [[g_mu @ jac.d_a, n * (g_mu @ jac.d_n)], (g_mu @ jac.d_drift)[:n_w], [g_ls]]
        )
        return f, grad

    p0 = np.concatenate(
        [[model.a_db, math.log(model.n)], np.zeros(n_w), [math.log(model.sigma_db)]]
    )
    res = minimize(nll, p0, jac=True, method="BFGS")
    if not np.all(np.isfinite(res.x)):
        raise MeasurementError(f"drift fit failed: {res.message}")
    p = res.x
    k = p.size
    h = 1e-5 * np.maximum(1.0, np.abs(p))
    hess = np.empty((k, k))
    for i in range(k):
        e = np.zeros(k)
        e[i] = h[i]
        hess[:, i] = (nll(p + e)[1] - nll(p - e)[1]) / (2.0 * h[i])
    hess = 0.5 * (hess + hess.T)
    try:
        inv = np.linalg.inv(hess)
    except np.linalg.LinAlgError as e:
        raise MeasurementError(f"drift fit is degenerate: {e}") from e
    a, n, w, sig = unpack(p)
    # back from log n to n: d n = n d(log n)
    scale = np.ones(2 + n_w)
    scale[1] = n
    cov = np.zeros((5, 5))
    idx = list(range(2 + n_w))
    cov[np.ix_(idx, idx)] = inv[: 2 + n_w, : 2 + n_w] * np.outer(scale, scale)
    return DriftFit(
        a_db=float(a),
        n=float(n),
        sigma_db=float(sig),
        drift_per_m=(float(w[0]), float(w[1]), float(w[2])),
        cov=cov,
        n_samples=int(y.size),
        n_censored=int(cen.sum()),
    )


def _tobit_fit(
    X: np.ndarray,
    y: np.ndarray,
    censored: np.ndarray,
    theta0: np.ndarray,
    sigma0: float,
    level_db: float,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Maximum likelihood of y ~ N(X theta, sigma^2) with the censored rows known only to lie
    at or below level_db; parameters (A, n, log sigma), analytic gradient; covariance of
    (A, n) from the inverse of a finite-difference Hessian of the negative log-likelihood."""
    from scipy.optimize import minimize
    from scipy.special import log_ndtr

    det = ~censored
    Xd, yd, Xc = X[det], y[det], X[censored]

    def nll(p):
        th, ls = p[:2], p[2]
        s = math.exp(ls)
        rd = (yd - Xd @ th) / s
        zc = (level_db - Xc @ th) / s
        lc = log_ndtr(zc)
        f = 0.5 * float(rd @ rd) + det.sum() * ls - float(lc.sum())
        # d/dmu log Phi(z) = -phi(z)/Phi(z)/s (inverse Mills ratio)
        mills = np.exp(-0.5 * zc * zc - lc) / math.sqrt(2.0 * math.pi)
        g_th = -(Xd.T @ rd) / s + (Xc.T @ mills) / s
        g_ls = -float(rd @ rd) + det.sum() + float(mills @ zc)
        return f, np.concatenate([g_th, [g_ls]])

    p0 = np.array([theta0[0], theta0[1], math.log(max(sigma0, 1e-6))])
    res = minimize(nll, p0, jac=True, method="BFGS")
    if not np.all(np.isfinite(res.x)):
        raise MeasurementError(f"censored log-distance fit failed: {res.message}")
    p = res.x
    h = 1e-4 * np.maximum(1.0, np.abs(p))
    Hm = np.empty((3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = h[i]
        Hm[:, i] = (nll(p + e)[1] - nll(p - e)[1]) / (2.0 * h[i])
    Hm = 0.5 * (Hm + Hm.T)
    try:
        cov = np.linalg.inv(Hm)[:2, :2]
    except np.linalg.LinAlgError as e:
        raise MeasurementError(f"censored log-distance fit is degenerate: {e}") from e
    return p[:2].copy(), math.exp(p[2]), cov


def _heteroscedastic_fit(
    d: np.ndarray,
    y: np.ndarray,
    censored: np.ndarray,
    settled: np.ndarray,
    theta0: np.ndarray,
    sigma0: float,
    near_field_m: float,
    level_db: float | None,
    fit_near_field: bool,
) -> tuple[np.ndarray, float, float, float, float, np.ndarray]:
    """Maximum likelihood of rssi ~ N(A - 10 n log10(d_eff), sigma(d)^2) with sigma(d) of
    RssiModel.sigma_at and the censored rows known only to lie at or below level_db.

    Rows not settled keep sigma_far. Parameters (A, n, log sigma_far, the near sigma as a
    logit within [_MIN_NEAR_SIGMA_RATIO, 1] x sigma_far, log ell[, logit(d0 / 0.1 m)]: a near
    field beyond 10 cm is no near field);
    numerical gradients (a handful of parameters, N readings). Returns (A, n), sigma_far,
    sigma_near, ell, d0 and the covariance of (A, n) from a finite-difference Hessian of the
    negative log-likelihood."""
    from scipy.optimize import minimize
    from scipy.special import expit, log_ndtr

    det = ~censored

    def unpack(p):
        d0 = _MAX_NEAR_FIELD_M * float(expit(p[5])) if fit_near_field else near_field_m
        s_far = math.exp(p[2])
        s_near = s_far * (
            _MIN_NEAR_SIGMA_RATIO + (1.0 - _MIN_NEAR_SIGMA_RATIO) * float(expit(p[3]))
        )
        ell = math.exp(p[4])
        return p[0], p[1], s_far, s_near, ell, d0

    def nll(p):
        a, n, s_far, s_near, ell, d0 = unpack(p)
        mu = a - 10.0 * n * np.log10(np.hypot(d, d0))
        g = -np.expm1(-((d / ell) ** 2))
        s = np.where(
            settled, np.sqrt(s_near * s_near + (s_far * s_far - s_near * s_near) * g), s_far
        )
        rd = (y[det] - mu[det]) / s[det]
        f = 0.5 * float(rd @ rd) + float(np.log(s[det]).sum())
        if level_db is not None and censored.any():
            f -= float(log_ndtr((level_db - mu[censored]) / s[censored]).sum())
        return f

    start = [theta0[0], theta0[1], math.log(max(sigma0, 1e-3)), -1.0, math.log(0.1)]
    if fit_near_field:
        x = min(near_field_m / _MAX_NEAR_FIELD_M, 0.99)
        start.append(math.log(x / (1.0 - x)))
    p0 = np.asarray(start, dtype=np.float64)
    res = minimize(nll, p0, method="Nelder-Mead", options={"maxiter": 4000, "xatol": 1e-6})
    res = minimize(nll, res.x, method="BFGS")
    if not np.all(np.isfinite(res.x)):
        raise MeasurementError(f"heteroscedastic log-distance fit failed: {res.message}")
    p = res.x
    k = p.size
    h = 1e-4 * np.maximum(1.0, np.abs(p))
    hess = np.empty((k, k))
    f0 = nll(p)
    for i in range(k):
        for j in range(i, k):
            ei = np.zeros(k)
            ej = np.zeros(k)
            ei[i], ej[j] = h[i], h[j]
            if i == j:
                v = (nll(p + ei) - 2.0 * f0 + nll(p - ei)) / (h[i] * h[i])
            else:
                v = (nll(p + ei + ej) - nll(p + ei - ej) - nll(p - ei + ej) + nll(p - ei - ej)) / (
                    4.0 * h[i] * h[j]
                )
            hess[i, j] = hess[j, i] = v
    try:
        cov = np.linalg.inv(hess)[:2, :2]
    except np.linalg.LinAlgError as e:
        raise MeasurementError(f"heteroscedastic log-distance fit is degenerate: {e}") from e
    a, n, s_far, s_near, ell, d0 = unpack(p)
    return np.array([a, n]), s_far, s_near, ell, d0, cov
