"""The two fingertip sensors' simultaneous readings as one observation: the pair model.

Read at the same instants, the two sensors see the same puffs: their residuals about the
log-distance model are nearly the same number (the plume's common mode), and their
difference is nearly free of it and of the source strength. The pair model writes an
action's two detections z0, z1 as two rows, each a linear combination of the two sensors'
log-distance predictions::

    row = w0 h(sensor 0) + w1 h(sensor 1) + cA A + cB B

h(sensor i) = :meth:`RssiModel.predict` at that sensor's distance with A = 0 (the A-free part
of the prediction), A the source strength, B the per-trial offset of the difference (the two
units' calibrations differing; common to every pair of a trial, so a state with the prior
sigma :attr:`PairNoise.difference_offset_sigma_db`, not per-row noise). The rows
(:data:`PAIR_ROWS`):

- the mean, (w0, w1, cA, cB) = (0.5, 0.5, 1, 0), 1-sigma :attr:`PairNoise.common_factor_sigma_db`;
- the difference, (1, -1, 0, 1): the strength cancels; 1-sigma
  :attr:`PairNoise.difference_factor_sigma_db`;

and one reading on its own is the row (1, 0, 1, 0) (:data:`SINGLE_ROW`) at the range
model's sigma. The observed rows are the same combinations of z0, z1 (without A and B).
Each row's sigma is its calibrated sigma times sqrt of its correlation time, as the
inflated model weighs one reading; the two rows are independent. The pair model is
isotropic (no drift) and has constant sigmas: the RSSI model's sigma profile and drift do
not enter its rows.

Censoring: the rows hold for a pair of detections only. When either reading of an action is
a non-detection, the estimators take that action's readings one by one under the range
model as before (its censor-aware residual).

Pure numpy; no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.models.rssi import RssiModel

#: the pair's rows, one per row: (w0, w1, cA, cB) of row = w0 h0 + w1 h1 + cA A + cB B
PAIR_ROWS = np.array([[0.5, 0.5, 1.0, 0.0], [1.0, -1.0, 0.0, 1.0]])
PAIR_ROWS.setflags(write=False)
#: one reading on its own, in the same form
SINGLE_ROW = np.array([1.0, 0.0, 1.0, 0.0])
SINGLE_ROW.setflags(write=False)


@dataclass(frozen=True, slots=True, kw_only=True)
class PairNoise:
    """The residual noise of the two fingertip sensors' simultaneous readings, split into
    their common mode (mean) and their difference (calibrated by
    :func:`oio_slam.app.ideal_posterior.calibrate_pair_noise`).

    common_sigma_db / difference_sigma_db: 1-sigma of one action's mean (r0 + r1) / 2 and
    difference r0 - r1 of the two residuals [dB]. common_correlation_readings /
    difference_correlation_readings: their integrated autocorrelation times [actions] (>= 1;
    each is weighed at sigma sqrt(tau), as the inflated model weighs one reading).
    difference_mean_db: the difference residuals' mean [dB] (reported, not used).
    difference_offset_sigma_db: the spread of a per-trial offset B of the difference [dB]
    (the two units' calibration differing): a state with this prior sigma in the
    estimators, marginalised over difference_offset_steps values within +-3 sigma by the
    grid posterior; 0: no offset (difference_sigma_db then holds it). n_pairs: the pairs of
    detections the calibration used."""

    common_sigma_db: float
    common_correlation_readings: float = 1.0
    difference_sigma_db: float
    difference_correlation_readings: float = 1.0
    difference_mean_db: float = 0.0
    difference_offset_sigma_db: float = 0.0
    difference_offset_steps: int = 13
    n_pairs: int = 0

    def __post_init__(self) -> None:
        for name in ("common_sigma_db", "difference_sigma_db"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"PairNoise.{name} must be positive [dB], got {v!r}")
        for name in ("common_correlation_readings", "difference_correlation_readings"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 1.0):
                raise ConfigError(f"PairNoise.{name} must be >= 1 [actions], got {v!r}")
        v = self.difference_offset_sigma_db
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise ConfigError(f"PairNoise.difference_offset_sigma_db must be >= 0, got {v!r}")
        if not (
            isinstance(self.difference_offset_steps, int) and self.difference_offset_steps >= 3
        ):
            raise ConfigError(
                "PairNoise.difference_offset_steps must be an integer >= 3, "
                f"got {self.difference_offset_steps!r}"
            )

    @property
    def offsets_db(self) -> np.ndarray:
        """(B,) the difference offsets marginalised [dB] ([0] without an offset)."""
        if self.difference_offset_sigma_db == 0.0:
            return np.zeros(1)
        return (
            np.linspace(-3.0, 3.0, self.difference_offset_steps) * self.difference_offset_sigma_db
        )

    @property
    def offset_log_prior(self) -> np.ndarray:
        """(B,) the normalised log prior of :attr:`offsets_db`."""
        if self.difference_offset_sigma_db == 0.0:
            return np.zeros(1)
        lp = -0.5 * (self.offsets_db / self.difference_offset_sigma_db) ** 2
        return lp - math.log(float(np.exp(lp).sum()))

    @property
    def common_factor_sigma_db(self) -> float:
        """common_sigma_db sqrt(common_correlation_readings) [dB]."""
        return self.common_sigma_db * math.sqrt(self.common_correlation_readings)

    @property
    def difference_factor_sigma_db(self) -> float:
        """difference_sigma_db sqrt(difference_correlation_readings) [dB]."""
        return self.difference_sigma_db * math.sqrt(self.difference_correlation_readings)

    @property
    def row_sigmas_db(self) -> np.ndarray:
        """(2,) the 1-sigma [dB] of the rows of :data:`PAIR_ROWS`: (common, difference)
        factor sigmas."""
        return np.array([self.common_factor_sigma_db, self.difference_factor_sigma_db])

    @property
    def reading_covariance(self) -> tuple[float, float]:
        """(variance [dB^2], correlation) of each reading's residual r_i = m +- e / 2 that the
        two independent rows imply (m the common mode, e the difference, factor sigmas)."""
        sc, sd = self.common_factor_sigma_db, self.difference_factor_sigma_db
        var = sc * sc + 0.25 * sd * sd
        return var, (sc * sc - 0.25 * sd * sd) / var

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping) -> PairNoise:
        """The noise of :meth:`to_dict` (ConfigError for unknown or missing keys)."""
        try:
            return cls(**dict(data))
        except TypeError as e:
            raise ConfigError(f"not a PairNoise table: {e}") from e


def pair_rows(h0_db, h1_db, a_db=0.0, b_db=0.0):
    """(mean row, difference row) of :data:`PAIR_ROWS` at the two sensors' values h0_db,
    h1_db [dB], strength a_db and difference offset b_db [dB]; arrays broadcast. With the
    readings z0, z1 (and A = B = 0): the observed rows; with the A-free predictions
    h(sensor i): the predicted rows."""
    return tuple(w0 * h0_db + w1 * h1_db + ca * a_db + cb * b_db for w0, w1, ca, cb in PAIR_ROWS)


@dataclass(frozen=True, slots=True)
class PairPrediction:
    """The predicted rows of one pair and their Jacobians (:meth:`PairModel.predict`).

    pred_db: (2,) predicted (mean, difference) [dB]. d_source: (2, 3) d pred / d source
    position [dB/m]. d_sensors: (2, 2, 3) d pred / d position of sensor i (axis 1) [dB/m].
    d_a: (2,) d pred / d A (cA). d_b: (2,) d pred / d B (cB)."""

    pred_db: np.ndarray
    d_source: np.ndarray
    d_sensors: np.ndarray
    d_a: np.ndarray
    d_b: np.ndarray


@dataclass(frozen=True, slots=True)
class PairModel:
    """The range model and the pair noise: the pair's rows, sigmas and exact Jacobians (module
    docstring). ConfigError for a range model with a drift (the rows are isotropic)."""

    model: RssiModel
    noise: PairNoise

    def __post_init__(self) -> None:
        if self.model.has_drift:
            raise ConfigError(
                "the pair observation takes an isotropic range model (drift_per_m = 0)"
            )

    def both_detected(self, z0_db: float, z1_db: float) -> bool:
        """Both readings are detections (the rows hold; else each reading on its own)."""
        return not (self.model.is_censored(float(z0_db)) or self.model.is_censored(float(z1_db)))

    def observe(self, z0_db: float, z1_db: float) -> np.ndarray:
        """(2,) the observed rows (mean, difference) of readings z0, z1 [dB]."""
        return np.array(pair_rows(float(z0_db), float(z1_db)))

    def predict(
        self, source_m: np.ndarray, sensors_m: np.ndarray, a_db: float, b_db: float = 0.0
    ) -> PairPrediction:
        """The predicted rows at source position source_m (3,) [m], sensor positions sensors_m
        (2, 3) [m], strength a_db and difference offset b_db [dB], with their Jacobians (the
        clamped d_eff's gradient, never zeroed, as the EKF's single reading)."""
        src = np.asarray(source_m, dtype=np.float64).reshape(3)
        sens = np.asarray(sensors_m, dtype=np.float64).reshape(2, 3)
        if not (np.all(np.isfinite(src)) and np.all(np.isfinite(sens))):
            raise MeasurementError("pair prediction needs finite source and sensor positions")
        diff = src[None, :] - sens  # (2, 3) source - sensor
        h = np.empty(2)
        g = np.empty((2, 3))
        for i in range(2):
            d = float(np.linalg.norm(diff[i]))
            h[i] = self.model.predict(d, 0.0)
            g[i] = self.model.gradient_at(diff[i], d)
        w = PAIR_ROWS[:, :2]
        pred = np.array(pair_rows(h[0], h[1], float(a_db), float(b_db)))
        # d / d sensor i = -(d / d source) of that sensor's prediction
        d_sensors = -w[:, :, None] * g[None, :, :]
        return PairPrediction(
            pred_db=pred,
            d_source=w @ g,
            d_sensors=d_sensors,
            d_a=PAIR_ROWS[:, 2].copy(),
            d_b=PAIR_ROWS[:, 3].copy(),
        )
