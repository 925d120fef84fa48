"""EstimatorConfig: one frozen, keyword-only config shared by the iSAM2, batch and EKF estimators."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import gtsam
import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.factors.noise import ROBUST_KERNELS


def _default_mounts() -> tuple[gtsam.Pose3, ...]:
    return (
        gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.10])),
        gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.02, 0.10])),
    )


def _positive(name: str, value: float, allow_inf: bool = False) -> None:
    ok = value > 0.0 and (math.isfinite(value) or (allow_inf and value == math.inf))
    if not ok:
        raise ConfigError(f"estimator config: {name} must be > 0, got {value}")


@dataclass(frozen=True, kw_only=True, slots=True)
class EstimatorConfig:
    """Configuration of every estimator.

    ee_T_sensor: mount of sensor channel i on the fingertip (index = Observation.sensor_id).
    path_loss_n: log-distance exponent n; estimate_n adds one shared n variable (iSAM2/batch).
    rssi_sigma_db: RSSI 1-sigma of one reading [dB]; robust_kernel/robust_k: kernel and width
      [per-reading sigmas].
    rssi_correlation_readings: integrated autocorrelation time of the RSSI residuals
      [readings] (the calibration measures it; 1 = independent). Readings of a moving nose in
      a plume are strongly correlated (MOX lag, puff persistence): every information-bearing
      use of the readings (the RSSI factors, the EKF update, multilateration covariances,
      hypothesis chi-square) carries rssi_factor_sigma_db = rssi_sigma_db * sqrt(tau), so N
      readings inform as N / tau independent ones; the per-reading gates (association,
      initialisation RMS, robust kernel width) stay in per-reading sigmas.
    rssi_censor_db: detection level [dB] of the RSSI (e.g. just above the sensor floor,
      10 log10(floor_ppm) plus a margin). A reading with rssi <= rssi_censor_db is a
      non-detection (censored, Tobit-like): it only says "the predicted RSSI here is at most
      rssi_censor_db", so everywhere the model is used (RSSI factors per reading and chunked,
      EKF update, association, pruning) its residual is one-sided, max(0, pred -
      rssi_censor_db): zero (no information) where the landmark predicts no detection, the
      usual residual against the level where it predicts a detectable signal. Non-detections
      give no sphere, so they never enter the initialisation pool (unassociated ones are
      counted in InputCounters.n_censored_unassociated and dropped). None (default) = off:
      every reading is an exact RSSI value.
    prior_rot_sigma_rad / prior_trans_sigma_m: prior on the first fingertip pose.
    fk_prior_*: if set, every pose also gets a prior at Step.world_T_ee with these sigmas: right
      for an arm whose forward kinematics is absolute (encoders do not drift), and needed for
      long trials (>> window_s), where odometry alone lets the window's poses wander and the
      readings frozen at them make the landmark overconfident (measured, see the report).
    strength_prior_sigma_db: prior on each source strength A around its initial value.
    strength_prior_db: a calibrated source strength A0 [dB]; when set, landmark
      initialisation fits A with the prior (A0, strength_prior_sigma_db), which breaks the
      range-scale / sphere-inversion ambiguity of sweeps on one arc. None: A free.
    landmark_prior_sigma_m: loose prior on each landmark around its multilateration.
    window_s: fixed-lag smoother window of the online iSAM2 [s]; math.inf = full iSAM2.
    relinearize_threshold / relinearize_strength_db / extra_updates: iSAM2 relinearisation
      thresholds (poses and landmarks [rad, m]; source strengths [dB]) and the number of
      extra (data-free) iSAM2 iterations per step.
    optimizer: iSAM2's step, "gauss_newton" (GTSAM's default) or "dogleg" (Powell's trust
      region, initial radius dogleg_initial_delta): the trials use dogleg, because Gauss-Newton
      oscillates along a plume landmark's range ridge.
    init_*: landmark initialisation by multilateration over the recent unexplained spheres;
      a landmark enters once its fit is observable (sigma below init_max_sigma_m) and is at
      least init_min_separation_m from every live landmark.
    association_gate_sigma: an observation joins the landmark group that predicts its RSSI
      best, if within this many sigmas; otherwise it goes to the initialisation pool.
    min_range_m: ranges below this are clamped in the RSSI model [m] (finite residuals).
    near_field_m: near-field radius d0 of the RSSI model [m]: every estimator (factors, EKF,
      multilateration fit, association, pruning) uses rssi = A - 10 n log10(sqrt(d^2 + d0^2)),
      so readings taken on a source (finite size, saturating core) carry bounded position
      information (gradient <= 10 n / (ln10 * 2 d0)) instead of 10 n / (ln10 d). 0 = off
      (the plain log-distance model).
    prune_delta_chi2: a mirror hypothesis is pruned once its RSSI chi-square exceeds its
      sibling's by this much; hypotheses closer than merge_distance_m are merged.
    """

    ee_T_sensor: tuple[gtsam.Pose3, ...] = field(default_factory=_default_mounts)
    path_loss_n: float = 1.5
    estimate_n: bool = False
    n_prior_sigma: float = 0.5
    rssi_sigma_db: float = 2.0
    rssi_correlation_readings: float = 1.0
    rssi_censor_db: float | None = None
    robust_kernel: str = "huber"
    robust_k: float = 2.0
    prior_rot_sigma_rad: float = 1e-3
    prior_trans_sigma_m: float = 1e-3
    fk_prior_trans_sigma_m: float | None = None
    fk_prior_rot_sigma_rad: float | None = None
    strength_prior_sigma_db: float = 10.0
    strength_prior_db: float | None = None
    landmark_prior_sigma_m: float = 1.0
    window_s: float = 10.0
    init_min_observations: int = 12
    init_pool_size: int = 30
    init_min_baseline_m: float = 0.10
    init_gate_sigma: float = 2.0
    init_max_sigma_m: float = 0.10
    init_min_separation_m: float = 0.15
    association_gate_sigma: float = 3.0
    prune_delta_chi2: float = 9.0
    merge_distance_m: float = 0.02
    max_landmarks: int = 8
    min_range_m: float = 1e-3
    near_field_m: float = 0.0
    relinearize_threshold: float = 0.01
    relinearize_strength_db: float = 0.05
    extra_updates: int = 0
    factorization: str = "CHOLESKY"
    optimizer: str = "gauss_newton"
    dogleg_initial_delta: float = 1.0
    batch_max_iterations: int = 50
    ekf_process_sigma_m: float = 1e-4

    def __post_init__(self) -> None:
        if len(self.ee_T_sensor) == 0:
            raise ConfigError("estimator config: ee_T_sensor needs at least one sensor mount")
        for i, m in enumerate(self.ee_T_sensor):
            if not isinstance(m, gtsam.Pose3):
                raise ConfigError(f"estimator config: ee_T_sensor[{i}] must be a gtsam.Pose3")
        for name in (
            "path_loss_n", "n_prior_sigma", "rssi_sigma_db", "robust_k", "prior_rot_sigma_rad",
            "prior_trans_sigma_m", "strength_prior_sigma_db", "landmark_prior_sigma_m",
            "init_min_baseline_m", "init_gate_sigma", "init_max_sigma_m", "init_min_separation_m", "association_gate_sigma",
            "prune_delta_chi2", "merge_distance_m", "min_range_m", "relinearize_threshold",
            "relinearize_strength_db",
            "ekf_process_sigma_m",
        ):
            _positive(name, float(getattr(self, name)))
        _positive("window_s", float(self.window_s), allow_inf=True)
        d0 = float(self.near_field_m)
        if not (math.isfinite(d0) and d0 >= 0.0):
            raise ConfigError(f"estimator config: near_field_m must be finite and >= 0, got {d0}")
        tau = float(self.rssi_correlation_readings)
        if not (math.isfinite(tau) and tau >= 1.0):
            raise ConfigError(f"estimator config: rssi_correlation_readings must be >= 1, got {tau}")
        c = self.rssi_censor_db
        if c is not None and not (isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c)):
            raise ConfigError(f"estimator config: rssi_censor_db must be a finite number or None, got {c!r}")
        if self.strength_prior_db is not None and not math.isfinite(float(self.strength_prior_db)):
            raise ConfigError("estimator config: strength_prior_db must be finite or None")
        if (self.fk_prior_trans_sigma_m is None) != (self.fk_prior_rot_sigma_rad is None):
            raise ConfigError("estimator config: set both fk_prior sigmas or neither")
        if self.fk_prior_trans_sigma_m is not None:
            _positive("fk_prior_trans_sigma_m", float(self.fk_prior_trans_sigma_m))
            _positive("fk_prior_rot_sigma_rad", float(self.fk_prior_rot_sigma_rad))
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ConfigError(
                f"estimator config: robust_kernel must be one of {ROBUST_KERNELS}, "
                f"got {self.robust_kernel!r}"
            )
        if self.optimizer not in ("gauss_newton", "dogleg"):
            raise ConfigError(f"estimator config: optimizer must be 'gauss_newton' or 'dogleg', got {self.optimizer!r}")
        _positive("dogleg_initial_delta", float(self.dogleg_initial_delta))
        if self.factorization not in ("CHOLESKY", "QR"):
            raise ConfigError("estimator config: factorization must be 'CHOLESKY' or 'QR'")
        if self.init_min_observations < 4:
            raise ConfigError("estimator config: init_min_observations must be >= 4")
        if self.init_pool_size < self.init_min_observations:
            raise ConfigError("estimator config: init_pool_size must be >= init_min_observations")
        if self.extra_updates < 0:
            raise ConfigError("estimator config: extra_updates must be >= 0")
        if self.max_landmarks < 1 or self.batch_max_iterations < 1:
            raise ConfigError("estimator config: max_landmarks, batch_max_iterations must be >= 1")

    @property
    def rssi_factor_sigma_db(self) -> float:
        """The sigma [dB] each RSSI reading carries in factors and filters:
        rssi_sigma_db * sqrt(rssi_correlation_readings)."""
        return self.rssi_sigma_db * math.sqrt(self.rssi_correlation_readings)

    @property
    def robust_factor_k(self) -> float:
        """The robust kernel width in units of rssi_factor_sigma_db that keeps it at robust_k
        per-reading sigmas."""
        return self.robust_k / math.sqrt(self.rssi_correlation_readings)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> EstimatorConfig:
        """Build from a mapping (e.g. a TOML table). ee_T_sensor may be a list of [x, y, z]
        translations [m] or of 4x4 matrices."""
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ConfigError(f"estimator config: unknown keys {sorted(unknown)}")
        kw = dict(values)
        if "ee_T_sensor" in kw:
            kw["ee_T_sensor"] = tuple(_to_pose(m) for m in kw["ee_T_sensor"])
        try:
            return cls(**kw)
        except TypeError as e:
            raise ConfigError(f"estimator config: {e}") from e

    @classmethod
    def from_toml(cls, text: str, table: str = "estimator") -> EstimatorConfig:
        """Parse TOML text; the values live under [table] if present, else at top level."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"estimator config: invalid TOML: {e}") from e
        return cls.from_dict(data.get(table, data))


def _to_pose(m: Any) -> gtsam.Pose3:
    if isinstance(m, gtsam.Pose3):
        return m
    a = np.asarray(m, dtype=np.float64)
    if a.shape == (3,):
        return gtsam.Pose3(gtsam.Rot3(), a)
    if a.shape == (4, 4):
        return gtsam.Pose3(a)
    raise ConfigError(f"estimator config: a sensor mount must be [x, y, z] or 4x4, got {a.shape}")
