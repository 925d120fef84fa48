"""EstimatorConfig: the frozen, keyword-only configuration shared by the iSAM2, batch and EKF
estimators, in parts: the RSSI model, the sensor mounts, priors, landmark initialisation,
robustness, and one part per estimator.

The defaults are what a simulated trial runs (dogleg, a 0.5 m initialisation gate, FK pose
priors on, the arm's sensor mounts); only the RSSI model comes from the trial's calibration.

The RSSI model (:class:`oio_slam.models.rssi.RssiModel`) is used whole by every estimator.
Readings of a moving nose in a plume are strongly correlated (MOX lag, puff persistence): every
information-bearing use of the readings (the RSSI factors, the EKF update, multilateration
covariances, hypothesis chi-square) carries ``rssi.factor_sigma_db`` = sigma_db * sqrt(tau), so
N readings inform as N / tau independent ones; the per-reading gates (association,
initialisation RMS, robust kernel width) stay in per-reading sigmas (``rssi.sigma_db``).
That is ``rssi.residual_model = "inflated"`` (the default; in a trial TOML
``[estimator.rssi] residual_model = ...``). ``"ar1"`` chains each landmark's detected readings
as a first-order Gauss-Markov residual instead (oio_slam.estimation.ar1: the iSAM2 graph's
prewhitened factors and the EKF's differenced updates; robust kernel width robust.k
innovation sigmas); exact on AR(1) data, overconfident in the simulated plumes, whose error
is dominated by the sensors' response and the plume's shape (docs/results/ar1-residuals.md).
A residual sigma that grows with distance (``rssi.sigma_near_db`` > 0, RssiModel.sigma_at)
makes each reading's weight its own: the estimators fix it when the reading arrives, from the
landmark estimate of that moment (``RssiModel.factor_sigma_at`` at the sensor-landmark distance
and the trace of the landmark's position covariance; oio_slam.estimation.common.reading_sigma_db);
the gates and the kernel width then count in that reading's sigma. It is not combined with
``"ar1"`` (a ConfigError says so).
Non-detections (``rssi.censor_db`` set, a reading at or below it) carry the one-sided residual
max(0, pred - censor_db) everywhere the model is used; they give no sphere, so they never
enter the initialisation pool (unassociated ones are counted in
InputCounters.n_censored_unassociated and dropped).

The two fingertip sensors' simultaneous pair (``pair.mode = "pair"``, off by default; in a
trial TOML ``[estimator.pair] mode = "pair"`` with the calibrated noise in
``[estimator.pair.noise]``, oio_slam.models.pair.PairNoise): an action's two detections enter
the EKF as one two-row update, their mean and their difference (oio_slam.models.pair), with
the difference's per-trial offset a state of each landmark filter (in the iSAM2 graph a
variable B(j) per landmark). It needs a nose that reads
both sensors in every action (``[nose] read_mode = "all"``: the simulated trial refuses it
otherwise), the inflated residual model, an isotropic mean, the calibrated n and
``ekf.measurement = isam2.measurement = "one"``; the iSAM2 graph takes the same rows as factors
(oio_slam.factors.pair), the batch estimator does not take them.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import gtsam
import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.factors.noise import ROBUST_KERNELS
from oio_slam.models.pair import PairNoise
from oio_slam.models.rssi import RssiModel


def default_mounts() -> tuple[gtsam.Pose3, ...]:
    """The sensor mounts of the default fingertip tool (kinematics.ToolConfig): the one source
    of truth for where the sensors sit (imported here only: it loads the arm model's stack)."""
    from oio_slam.kinematics.model import ToolConfig

    return ToolConfig().ee_T_sensor


def default_rssi_model() -> RssiModel:
    """The estimators' uncalibrated fallback model (n = 1.5, sigma 2 dB, 1 mm clamp); a trial
    uses its calibration instead."""
    return RssiModel(n=1.5, sigma_db=2.0, min_range_m=1e-3)


def _positive(where: str, name: str, value: float, allow_inf: bool = False) -> None:
    ok = value > 0.0 and (math.isfinite(value) or (allow_inf and value == math.inf))
    if not ok:
        raise ConfigError(f"estimator config: {where}.{name} must be > 0, got {value}")


def _check_positive(part: Any, where: str, names: tuple[str, ...]) -> None:
    for name in names:
        _positive(where, name, float(getattr(part, name)))


@dataclass(frozen=True, kw_only=True, slots=True)
class PriorConfig:
    """Priors on poses, landmarks, source strengths and n."""

    rot_sigma_rad: float = 1e-3  # prior on the first fingertip pose, rotation [rad]
    trans_sigma_m: float = 1e-3  # prior on the first fingertip pose, translation [m]
    # every later pose also gets a prior at its FK pose (Step.world_T_ee) with these sigmas
    # (both or neither; None: off): right for an arm whose encoders are absolute, and needed
    # for trials much longer than the window. The SO-101's: about 7 mm of base encoder bias
    # after a 60 s trial, with margin.
    fk_trans_sigma_m: float | None = 0.01
    fk_rot_sigma_rad: float | None = 0.02
    strength_sigma_db: float = 10.0  # prior on each source strength A around its initial value
    # a calibrated source strength A0 [dB]: initialisation fits A with the prior (A0,
    # strength_sigma_db), which breaks the sphere-inversion ambiguity of sweeps on one arc
    strength_db: float | None = None
    landmark_sigma_m: float = 1.0  # loose prior on each landmark around its multilateration [m]
    n_sigma: float = 0.5  # prior on the estimated path-loss exponent (Isam2Config.estimate_n)

    def __post_init__(self) -> None:
        _check_positive(
            self,
            "priors",
            ("rot_sigma_rad", "trans_sigma_m", "strength_sigma_db", "landmark_sigma_m", "n_sigma"),
        )
        if (self.fk_trans_sigma_m is None) != (self.fk_rot_sigma_rad is None):
            raise ConfigError("estimator config: set both priors.fk_* sigmas or neither")
        if self.fk_trans_sigma_m is not None:
            _check_positive(self, "priors", ("fk_trans_sigma_m", "fk_rot_sigma_rad"))
        if self.strength_db is not None and not math.isfinite(float(self.strength_db)):
            raise ConfigError("estimator config: priors.strength_db must be finite or None")


@dataclass(frozen=True, kw_only=True, slots=True)
class LandmarkInitConfig:
    """Landmark initialisation by multilateration over the recent unexplained spheres, and
    mirror pruning (see oio_slam.estimation.landmarks)."""

    min_observations: int = 12  # spheres in the pool before a fit is tried
    pool_size: int = 30  # the pool keeps this many recent unexplained observations
    min_baseline_m: float = 0.10  # the pool's sensor positions must span this [m]
    gate_sigma: float = 2.0  # the best fit's RMS residual gate [per-reading sigmas]
    # a landmark enters once its fit is observable: sigma below this [m]; loose, because the
    # covariances are honest and the seeker approaches only below its own approach_sigma_m
    max_sigma_m: float = 0.5
    min_separation_m: float = 0.15  # ... and this far from every live landmark [m]
    max_landmarks: int = 8  # live hypotheses at most
    prune_delta_chi2: float = 9.0  # a mirror dies once its chi-square exceeds its sibling's by this
    merge_distance_m: float = 0.02  # hypotheses closer than this are merged [m]

    def __post_init__(self) -> None:
        _check_positive(
            self,
            "init",
            (
                "min_baseline_m",
                "gate_sigma",
                "max_sigma_m",
                "min_separation_m",
                "prune_delta_chi2",
                "merge_distance_m",
            ),
        )
        if self.min_observations < 4:
            raise ConfigError("estimator config: init.min_observations must be >= 4")
        if self.pool_size < self.min_observations:
            raise ConfigError("estimator config: init.pool_size must be >= init.min_observations")
        if self.max_landmarks < 1:
            raise ConfigError("estimator config: init.max_landmarks must be >= 1")


@dataclass(frozen=True, kw_only=True, slots=True)
class RobustConfig:
    """Outlier handling of the RSSI readings."""

    kernel: str = "huber"  # robust kernel of the RSSI factors: huber, tukey or gaussian
    k: float = 2.0  # its width [per-reading sigmas]
    # an observation joins the landmark group that predicts its RSSI best, if within this
    # many per-reading sigmas; otherwise it goes to the initialisation pool
    association_gate_sigma: float = 3.0

    def __post_init__(self) -> None:
        _check_positive(self, "robust", ("k", "association_gate_sigma"))
        if self.kernel not in ROBUST_KERNELS:
            raise ConfigError(
                f"estimator config: robust.kernel must be one of {ROBUST_KERNELS}, "
                f"got {self.kernel!r}"
            )


#: Isam2Config.measurement: what predicts a reading (see Isam2Config)
ISAM2_MEASUREMENTS: tuple[str, ...] = ("one", "sum")


@dataclass(frozen=True, kw_only=True, slots=True)
class Isam2Config:
    """The online smoother (iSAM2 in a fixed-lag window; the batch estimator shares
    estimate_n and the window's freezing rule for its graph)."""

    window_s: float = 10.0  # fixed-lag window [s]; math.inf = full iSAM2
    relinearize_threshold: float = 0.01  # poses and landmarks [rad, m]; also n
    relinearize_strength_db: float = 0.05  # source strengths [dB]
    extra_updates: int = 0  # extra (data-free) iSAM2 iterations per step
    factorization: str = "CHOLESKY"  # CHOLESKY or QR
    # iSAM2's step: "dogleg" (Powell's trust region) or "gauss_newton" (GTSAM's default);
    # Gauss-Newton oscillates along a plume landmark's range ridge
    optimizer: str = "dogleg"
    dogleg_initial_delta: float = 1.0  # dogleg's initial trust radius
    estimate_n: bool = False  # one shared path-loss exponent variable (iSAM2 and batch)
    # what predicts a reading: "one" (the landmark group it is associated with) or "sum" (the
    # sum in concentration of every group's first-ranked landmark that contributes, the
    # thresholds ekf.sum_contribute_db and ekf.sum_unexplained_sigma shared with the joint
    # EKF: oio_slam.estimation.graph); "sum" not with estimate_n, the AR(1) residual model or
    # the batch estimator's recording
    measurement: str = "one"

    def __post_init__(self) -> None:
        if self.measurement not in ISAM2_MEASUREMENTS:
            raise ConfigError(
                f"estimator config: isam2.measurement must be one of {ISAM2_MEASUREMENTS}, "
                f"got {self.measurement!r}"
            )
        if self.measurement == "sum" and self.estimate_n:
            raise ConfigError(
                "estimator config: isam2.measurement = 'sum' uses the calibrated path-loss "
                "exponent; set isam2.estimate_n = false"
            )
        _positive("isam2", "window_s", float(self.window_s), allow_inf=True)
        _check_positive(
            self,
            "isam2",
            ("relinearize_threshold", "relinearize_strength_db", "dogleg_initial_delta"),
        )
        if self.optimizer not in ("gauss_newton", "dogleg"):
            raise ConfigError(
                "estimator config: isam2.optimizer must be 'gauss_newton' or 'dogleg', "
                f"got {self.optimizer!r}"
            )
        if self.factorization not in ("CHOLESKY", "QR"):
            raise ConfigError("estimator config: isam2.factorization must be 'CHOLESKY' or 'QR'")
        if self.extra_updates < 0:
            raise ConfigError("estimator config: isam2.extra_updates must be >= 0")


#: EkfConfig.measurement: what predicts a reading (see EkfConfig)
EKF_MEASUREMENTS: tuple[str, ...] = ("one", "sum")


@dataclass(frozen=True, kw_only=True, slots=True)
class EkfConfig:
    """The reference EKF."""

    process_sigma_m: float = 1e-4  # random-walk sigma of a landmark per step [m]
    # what predicts a reading: "one" (one filter per landmark, each reading on the landmark
    # group it is associated with) or "sum" (one joint filter over every landmark group's
    # first-ranked hypothesis, each reading the sum in concentration of their contributions:
    # oio_slam.estimation.ekf_sum; not with the AR(1) residual model or reweight_settled)
    measurement: str = "one"
    # "sum": a landmark takes a reading's update when its own prediction lies within this
    # many dB of the summed prediction (its share of the concentration >= 10^(-x / 10)) [dB]
    sum_contribute_db: float = 20.0
    # "sum": a detection above the summed prediction by more than this many per-reading
    # sigmas is unexplained: its excess over the prediction goes to the initialisation pool
    sum_unexplained_sigma: float = 3.0
    # "sum": the landmark-count test looks back over this many usable readings: a group's
    # first-ranked landmark whose removal raises their chi-square by less than the penalty,
    # judged once it contributes to init.min_observations of them, is pruned; a spawn beside
    # landmarks already there must lower it by the penalty
    sum_window_readings: int = 200
    # "sum": the penalty per source in units of the BIC's 4 ln(N_eff), N_eff = the window's
    # readings / rssi.correlation_readings (1: plain BIC)
    sum_count_penalty: float = 1.0
    # "sum": every this many steps (0: never) a scan looks for one more source: the point of
    # a grid over the window's sensor positions, sum_scan_grid_m apart [m], and strength that
    # lower the window's chi-square most (oio_slam.estimation.ekf_sum)
    sum_scan_every: int = 10
    sum_scan_grid_m: float = 0.10
    # re-weigh settled readings (a heteroscedastic model only): when a filter's position or
    # the root of its position variance has moved by reweight_move_m [m] since their sigmas
    # were last taken, each settled reading it holds is weighed again at the new estimate
    # (oio_slam.estimation.ekf, Re-weighting); False: a reading keeps its sigma of arrival
    reweight_settled: bool = False
    reweight_move_m: float = 0.01

    def __post_init__(self) -> None:
        _check_positive(
            self,
            "ekf",
            (
                "process_sigma_m",
                "reweight_move_m",
                "sum_contribute_db",
                "sum_unexplained_sigma",
                "sum_count_penalty",
                "sum_scan_grid_m",
            ),
        )
        if self.measurement not in EKF_MEASUREMENTS:
            raise ConfigError(
                f"estimator config: ekf.measurement must be one of {EKF_MEASUREMENTS}, "
                f"got {self.measurement!r}"
            )
        if self.sum_window_readings < 1:
            raise ConfigError("estimator config: ekf.sum_window_readings must be >= 1")
        if self.sum_scan_every < 0:
            raise ConfigError("estimator config: ekf.sum_scan_every must be >= 0 (0: no scan)")
        if self.measurement == "sum" and self.reweight_settled:
            raise ConfigError(
                "estimator config: ekf.reweight_settled re-takes readings one filter at a "
                "time; with ekf.measurement = 'sum' set reweight_settled = false"
            )
        if not isinstance(self.reweight_settled, bool):
            raise ConfigError(
                f"estimator config: ekf.reweight_settled must be true or false, "
                f"got {self.reweight_settled!r}"
            )


#: PairConfig.mode: "off" (each reading on its own) or "pair" (an action's two detections as
#: one observation, oio_slam.models.pair)
PAIR_MODES: tuple[str, ...] = ("off", "pair")


@dataclass(frozen=True, kw_only=True, slots=True)
class PairConfig:
    """The two fingertip sensors' simultaneous pair (module docstring).

    mode: one of PAIR_MODES. sensors: the two sensor channels paired (Observation.sensor_id;
    each must have a mount). noise: the pair's calibrated noise (a PairNoise or its table;
    needed with mode "pair"). iterations: linearisations of the EKF's pair update at most
    (1: the plain EKF update; more: the iterated EKF, oio_slam.estimation.ekf: the
    difference row is precise and its Jacobian turns within centimetres of the source, so
    one linearisation at a prior a few centimetres off overshoots)."""

    mode: str = "off"
    sensors: tuple[int, int] = (0, 1)
    noise: PairNoise | None = None
    iterations: int = 5

    def __post_init__(self) -> None:
        if self.mode not in PAIR_MODES:
            raise ConfigError(
                f"estimator config: pair.mode must be one of {PAIR_MODES}, got {self.mode!r}"
            )
        if isinstance(self.noise, Mapping):
            object.__setattr__(self, "noise", PairNoise.from_dict(self.noise))
        if self.noise is not None and not isinstance(self.noise, PairNoise):
            raise ConfigError("estimator config: pair.noise must be a PairNoise table")
        if self.mode == "pair" and self.noise is None:
            raise ConfigError(
                "estimator config: pair.mode = 'pair' needs the pair's noise in "
                "[estimator.pair.noise] (scripts/two_sensor.py calibrate measures it)"
            )
        try:
            a, b = (int(v) for v in self.sensors)
        except (TypeError, ValueError) as e:
            raise ConfigError(
                f"estimator config: pair.sensors must be two sensor channels, got {self.sensors!r}"
            ) from e
        if a == b or min(a, b) < 0:
            raise ConfigError(
                f"estimator config: pair.sensors must be two different channels >= 0, got {(a, b)}"
            )
        object.__setattr__(self, "sensors", (a, b))
        if not (
            isinstance(self.iterations, int)
            and not isinstance(self.iterations, bool)
            and self.iterations >= 1
        ):
            raise ConfigError(
                f"estimator config: pair.iterations must be an integer >= 1, "
                f"got {self.iterations!r}"
            )

    @property
    def on(self) -> bool:
        """The pair observation is used (mode "pair")."""
        return self.mode == "pair"


BATCH_ENGINES: tuple[str, ...] = ("gtsam", "vectorized")
#: BatchConfig.measurement: what predicts a reading (see BatchConfig)
BATCH_MEASUREMENTS: tuple[str, ...] = ("one", "sum")
BATCH_COUNTS: tuple[str, ...] = ("fixed", "bic")


@dataclass(frozen=True, kw_only=True, slots=True)
class BatchConfig:
    """The whole-trial re-optimisation."""

    max_iterations: int = 50  # linearisations at most
    # "gtsam": per-reading RSSI CustomFactors under oio_slam.estimation.lm (Levenberg-
    # Marquardt); "vectorized": oio_slam.estimation.batch_solver (all readings linearised in
    # one numpy pass, dogleg: the same optimum, n included with isam2.estimate_n; speed
    # against both in benchmarks/bench_batch.py).
    engine: str = "vectorized"
    # solves at most with a heteroscedastic RSSI model: each reweights the readings at the
    # last solution (iteratively reweighted least squares); 1 keeps the arrival weights
    weight_rounds: int = 3
    # what predicts a reading: "one" (the landmark it was associated with, as in the online
    # graph) or "sum" (the sum in concentration of every landmark's contribution, as a
    # sensor reads several sources: RssiModel.residual_sum; each group's first-ranked hypothesis
    # only, every reading once; the vectorized engine only)
    measurement: str = "one"
    # how many sources: "fixed" (the landmarks the association formed) or "bic" (the summed
    # fit chooses the count: spawn, prune and merge landmarks while the Bayesian information
    # criterion falls, oio_slam.estimation.batch_count; needs measurement = "sum")
    count: str = "fixed"
    count_max_sources: int = 4  # the most sources a "bic" count may choose
    # scale of the criterion's penalty per source (1: plain BIC; larger: fewer sources)
    count_penalty: float = 1.0

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ConfigError("estimator config: batch.max_iterations must be >= 1")
        if self.count not in BATCH_COUNTS:
            raise ConfigError(
                f"estimator config: batch.count must be one of {BATCH_COUNTS}, got {self.count!r}"
            )
        if self.count == "bic" and self.measurement != "sum":
            raise ConfigError(
                "estimator config: batch.count = 'bic' needs batch.measurement = 'sum' (the "
                "count is chosen under the summed measurement)"
            )
        if self.count_max_sources < 1:
            raise ConfigError("estimator config: batch.count_max_sources must be >= 1")
        if not (math.isfinite(self.count_penalty) and self.count_penalty > 0.0):
            raise ConfigError(
                f"estimator config: batch.count_penalty must be > 0, got {self.count_penalty}"
            )
        if self.weight_rounds < 1:
            raise ConfigError("estimator config: batch.weight_rounds must be >= 1")
        if self.engine not in BATCH_ENGINES:
            raise ConfigError(
                f"estimator config: batch.engine must be one of {BATCH_ENGINES}, "
                f"got {self.engine!r}"
            )
        if self.measurement not in BATCH_MEASUREMENTS:
            raise ConfigError(
                f"estimator config: batch.measurement must be one of {BATCH_MEASUREMENTS}, "
                f"got {self.measurement!r}"
            )
        if self.measurement == "sum" and self.engine != "vectorized":
            raise ConfigError(
                "estimator config: batch.measurement = 'sum' needs batch.engine = "
                "'vectorized' (the gtsam engine has one RSSI factor per landmark)"
            )


_PARTS: dict[str, type] = {
    "priors": PriorConfig,
    "init": LandmarkInitConfig,
    "robust": RobustConfig,
    "isam2": Isam2Config,
    "ekf": EkfConfig,
    "batch": BatchConfig,
    "pair": PairConfig,
}


@dataclass(frozen=True, kw_only=True, slots=True)
class EstimatorConfig:
    """Configuration of every estimator (see the module docstring)."""

    rssi: RssiModel = field(default_factory=default_rssi_model)  # the RSSI model, whole
    # mount of sensor channel i on the fingertip (index = Observation.sensor_id)
    mounts: tuple[gtsam.Pose3, ...] = field(default_factory=default_mounts)
    priors: PriorConfig = field(default_factory=PriorConfig)
    init: LandmarkInitConfig = field(default_factory=LandmarkInitConfig)
    robust: RobustConfig = field(default_factory=RobustConfig)
    isam2: Isam2Config = field(default_factory=Isam2Config)
    ekf: EkfConfig = field(default_factory=EkfConfig)
    batch: BatchConfig = field(default_factory=BatchConfig)
    pair: PairConfig = field(default_factory=PairConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.rssi, RssiModel):
            raise ConfigError("estimator config: rssi must be an RssiModel")
        if self.rssi.ar1 and self.rssi.heteroscedastic:
            raise ConfigError(
                "estimator config: the AR(1) residual model (rssi.residual_model = 'ar1') "
                "assumes one stationary sigma; with a sigma that grows with distance "
                "(rssi.sigma_near_db > 0) set residual_model = 'inflated', or sigma_near_db = 0"
            )
        if len(self.mounts) == 0:
            raise ConfigError("estimator config: mounts needs at least one sensor mount")
        for i, m in enumerate(self.mounts):
            if not isinstance(m, gtsam.Pose3):
                raise ConfigError(f"estimator config: mounts[{i}] must be a gtsam.Pose3")
        for name, cls in _PARTS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"estimator config: {name} must be a {cls.__name__}")
        if self.isam2.measurement == "sum" and self.rssi.ar1:
            raise ConfigError(
                "estimator config: isam2.measurement = 'sum' weighs readings as independent; "
                "set rssi.residual_model = 'inflated', or isam2.measurement = 'one'"
            )
        if self.ekf.measurement == "sum" and self.rssi.ar1:
            raise ConfigError(
                "estimator config: ekf.measurement = 'sum' weighs readings as independent; "
                "set rssi.residual_model = 'inflated', or ekf.measurement = 'one'"
            )
        if self.pair.on:
            self._check_pair()

    def _check_pair(self) -> None:
        """The pair observation's requirements (module docstring)."""
        if max(self.pair.sensors) >= len(self.mounts):
            raise ConfigError(
                f"estimator config: pair.sensors {self.pair.sensors} needs a mount for each "
                f"({len(self.mounts)} mounts)"
            )
        if self.rssi.ar1:
            raise ConfigError(
                "estimator config: pair.mode = 'pair' weighs the pair's rows as independent "
                "actions; set rssi.residual_model = 'inflated'"
            )
        if self.rssi.has_drift:
            raise ConfigError(
                "estimator config: pair.mode = 'pair' takes an isotropic range model "
                "(rssi.drift_per_m = 0)"
            )
        if self.isam2.estimate_n:
            raise ConfigError(
                "estimator config: pair.mode = 'pair' takes the calibrated n; set "
                "isam2.estimate_n = false"
            )
        if self.ekf.measurement != "one" or self.isam2.measurement != "one":
            raise ConfigError(
                "estimator config: pair.mode = 'pair' is an observation of one landmark; "
                "set ekf.measurement = 'one' and isam2.measurement = 'one'"
            )

    @property
    def robust_factor_k(self) -> float:
        """The robust kernel width in units of rssi.factor_sigma_db that keeps it at robust.k
        per-reading sigmas."""
        return self.robust.k / math.sqrt(self.rssi.correlation_readings)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> EstimatorConfig:
        """Build from a mapping (e.g. a TOML table) with one sub-table per part: ``rssi`` (the
        RssiModel's fields), ``priors``, ``init``, ``robust``, ``isam2``, ``ekf``, ``batch``,
        ``pair``;
        ``mounts`` a list of [x, y, z] translations [m] or of 4x4 matrices. An unknown key is
        a ConfigError that names it."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"estimator config: unknown keys {unknown}; known: {sorted(known)}")
        kw: dict[str, Any] = {}
        for name, value in values.items():
            if name == "mounts":
                kw[name] = tuple(_to_pose(m) for m in value)
            elif name == "rssi":
                kw[name] = value if isinstance(value, RssiModel) else _part(RssiModel, value, name)
            else:
                part = _PARTS[name]
                kw[name] = value if isinstance(value, part) else _part(part, value, name)
        return cls(**kw)

    @classmethod
    def from_toml(cls, text: str, table: str = "estimator") -> EstimatorConfig:
        """Parse TOML text; the values live under [table] if present, else at top level."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"estimator config: invalid TOML: {e}") from e
        return cls.from_dict(data.get(table, data))


def _part(cls: type, value: Any, where: str) -> Any:
    if not isinstance(value, Mapping):
        raise ConfigError(f"estimator config: {where} must be a table, got {type(value).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ConfigError(
            f"estimator config: unknown keys {[f'{where}.{k}' for k in unknown]}; "
            f"known: {sorted(known)}"
        )
    try:
        return cls(**value)
    except TypeError as e:
        raise ConfigError(f"estimator config: {where}: {e}") from e


def _to_pose(m: Any) -> gtsam.Pose3:
    if isinstance(m, gtsam.Pose3):
        return m
    a = np.asarray(m, dtype=np.float64)
    if a.shape == (3,):
        return gtsam.Pose3(gtsam.Rot3(), a)
    if a.shape == (4, 4):
        return gtsam.Pose3(a)
    raise ConfigError(f"estimator config: a sensor mount must be [x, y, z] or 4x4, got {a.shape}")
