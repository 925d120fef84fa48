"""Frozen dataclasses that cross stage boundaries (the data flow of README.md).

Arrays inside these records are never mutated after construction. Units are SI (seconds,
metres, radians, volts, amperes) unless a field name says otherwise.
Indices: k time step / pose, j landmark, i sensor channel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np

SensorKind = Literal["mox", "ec"]


@dataclass(frozen=True, slots=True)
class JointState:
    """One reading of the arm's joint encoders.

    t_s: host time since trial start [s].
    q_rad: (5,) arm joint angles [rad] in ArmModel.joint_names order.
    ticks: (5,) raw encoder ticks when the reading came from an encoder, else None.
    """

    t_s: float
    q_rad: np.ndarray
    ticks: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class SensorSample:
    """One raw reading of one fingertip odour sensor with its temperature/humidity neighbour.

    kind "mox": value is the load-resistor voltage V_RL [V].
    kind "ec": value is the chronoamperometric current [A], t_step_s the time since the
    potential step [s] and step_id the index of that step (samples of one step share it).
    temperature_c / humidity_pct are nan when the T/RH sample is missing.
    """

    t_s: float
    sensor_id: int
    kind: SensorKind
    value: float
    temperature_c: float = math.nan
    humidity_pct: float = math.nan
    t_step_s: float = math.nan
    step_id: int = -1


@dataclass(frozen=True, slots=True)
class Observation:
    """Range evidence from one sensing action, ready for an estimator.

    rssi: the olfactory RSSI [dB-like, larger = closer], from the log-distance model's view.
    range_m / range_sigma_m: range to the source implied by rssi at the calibrated source
    strength, and its 1-sigma.
    value: the compensated olfactory value (resistance or current ratio) rssi came from.
    bout: the bout detector fired on this sample (moving toward the source / odour hit).
    warm: False when taken before the sensor's configured warm-up finished.
    still_s: how long the sensor had held still when the action's samples began [s]
    (forward kinematics of the encoders; 0 = moving or unknown). A settled reading near a
    source is far less noisy than a moving one (RssiModel.sigma_at); the estimators' step
    builder sets it.
    """

    t_s: float
    sensor_id: int
    rssi: float
    range_m: float
    range_sigma_m: float
    bout: bool
    value: float
    warm: bool = True
    still_s: float = 0.0


@dataclass(frozen=True, slots=True)
class Odometry:
    """Relative fingertip motion between two encoder readings.

    ee0_T_ee1: pose of the later fingertip frame in the earlier one.
    covariance: (6, 6) in GTSAM's Pose3 tangent order [rotation, translation] [rad^2, m^2].
    """

    t0_s: float
    t1_s: float
    ee0_T_ee1: gtsam.Pose3
    covariance: np.ndarray


@dataclass(frozen=True, slots=True)
class Step:
    """What an estimator receives at time step k.

    world_T_ee: fingertip pose from forward kinematics of this step's encoder reading. The
    encoders are absolute, so this is a measurement whose error is the encoder's (quantisation
    and the slowly drifting bias); estimators may use it as a pose prior (EstimatorConfig
    fk_prior_*) as well as for initial values.
    odometry: from step k-1 to k; None at k = 0.
    observations: the frontend observations taken at this step (possibly none).
    """

    k: int
    t_s: float
    world_T_ee: gtsam.Pose3
    odometry: Odometry | None
    observations: tuple[Observation, ...] = ()


@dataclass(frozen=True, slots=True)
class Landmark:
    """A candidate odour source.

    position_m: (3,) world frame [m]; covariance_m2: (3, 3) marginal covariance [m^2].
    source_strength: the log-distance model's A for this source (estimated or fixed).
    rank: 0 is the best (least uncertain) landmark.
    strength_sigma_db: the 1-sigma of source_strength from the estimator's marginal [dB]
    (nan: not given; what tells P(target) how sure the strength ranking is).
    """

    j: int
    position_m: np.ndarray
    covariance_m2: np.ndarray
    source_strength: float
    n_observations: int
    rank: int = 0
    strength_sigma_db: float = math.nan

    @property
    def sigma_m(self) -> float:
        """sqrt of the largest eigenvalue of the marginal covariance [m] (inf if not finite)."""
        if not np.all(np.isfinite(self.covariance_m2)):
            return math.inf
        return float(math.sqrt(max(float(np.linalg.eigvalsh(self.covariance_m2)[-1]), 0.0)))


@dataclass(frozen=True, slots=True)
class LandmarkProposal:
    """A landmark hypothesis offered to an estimator from evidence outside its own factors
    (e.g. the mode of a grid belief over the same readings).

    position_m: (3,) prior mean [m]; covariance_m2: (3, 3) its Gaussian covariance [m^2].
    strength_db / strength_sigma_db: the prior on the source strength A [dB]. The proposer's
    posterior already holds the readings it was built from, so an estimator that accepts it
    takes this prior in place of those readings (it never adds them again): the landmark's
    covariance stays honest.
    """

    position_m: np.ndarray
    covariance_m2: np.ndarray
    strength_db: float
    strength_sigma_db: float

    @property
    def sigma_m(self) -> float:
        """sqrt of the largest eigenvalue of covariance_m2 [m] (inf if not finite)."""
        if not np.all(np.isfinite(self.covariance_m2)):
            return math.inf
        return float(math.sqrt(max(float(np.linalg.eigvalsh(self.covariance_m2)[-1]), 0.0)))


@dataclass(frozen=True, slots=True)
class LandmarkBank:
    """The estimator's candidate sources at one time, sorted best first (rank 0)."""

    t_s: float
    landmarks: tuple[Landmark, ...] = field(default_factory=tuple)

    def best(self) -> Landmark | None:
        return self.landmarks[0] if self.landmarks else None
