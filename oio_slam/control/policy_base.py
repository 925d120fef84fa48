"""The Policy protocol: every source-seeking controller takes the same input each step."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.types import LandmarkBank, LandmarkProposal, Observation


@dataclass(frozen=True, slots=True, kw_only=True)
class Workspace:
    """Where the fingertip may be sent: a cylindrical shell about the base z axis [m, rad].

    The closed loop runs IK on every target, so this is a planning aid, not a safety limit.
    """

    r_min_m: float = 0.12
    r_max_m: float = 0.42
    z_min_m: float = 0.03
    z_max_m: float = 0.40
    azimuth_min_rad: float = -1.91986
    azimuth_max_rad: float = 1.91986

    def __post_init__(self) -> None:
        if not (0 <= self.r_min_m < self.r_max_m):
            raise ConfigError("workspace needs 0 <= r_min_m < r_max_m")
        if not (self.z_min_m < self.z_max_m):
            raise ConfigError("workspace needs z_min_m < z_max_m")
        if not (self.azimuth_min_rad < self.azimuth_max_rad):
            raise ConfigError("workspace needs azimuth_min_rad < azimuth_max_rad")

    def clip(self, p_m: np.ndarray) -> np.ndarray:
        """The point of the workspace nearest (in cylindrical coordinates) to p_m (3,)."""
        return self.clip_many(np.asarray(p_m, dtype=float).reshape(1, 3))[0]

    def clip_many(self, points_m: np.ndarray) -> np.ndarray:
        """(P, 3) :meth:`clip` of each row of points_m (P, 3) [m]."""
        p = np.asarray(points_m, dtype=float).reshape(-1, 3)
        r = np.clip(np.hypot(p[:, 0], p[:, 1]), self.r_min_m, self.r_max_m)
        az = np.clip(np.arctan2(p[:, 1], p[:, 0]), self.azimuth_min_rad, self.azimuth_max_rad)
        z = np.clip(p[:, 2], self.z_min_m, self.z_max_m)
        return np.column_stack([r * np.cos(az), r * np.sin(az), z])


@dataclass(frozen=True, slots=True)
class PolicyInput:
    """What a policy sees at step k.

    world_t_ee: (3,) fingertip position from forward kinematics of the encoders [m].
    world_t_sensors: (S, 3) sensor positions [m].
    observations: frontend observations new at this step.
    bank: the estimator's landmark bank (None for policies that run without an estimator).
    q_rad: (J,) the arm's joint angles from the encoders [rad] (None where unknown).
    refused_target_m: (3,) the world_t_target [m] of the previous command (in that command's
    frame) when the arm refused it (a safety check held the arm instead of moving it), else
    None. A policy may ignore it; one that does not may keep choosing a target it cannot have.
    """

    k: int
    t_s: float
    world_t_ee: np.ndarray
    world_t_sensors: np.ndarray
    observations: tuple[Observation, ...] = ()
    bank: LandmarkBank | None = None
    q_rad: np.ndarray | None = None
    refused_target_m: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class Command:
    """A policy's decision: where the fingertip should go next, or a declaration.

    world_t_target: (3,) target position [m] of the tool point ``frame`` (the loop solves IK):
    "ee" the fingertip (default), "nose" the midpoint of the sensors, or a sensor index.
    done: the policy **declares** the source found and ends its search; the loop stops the arm
    there and scores the declaration (the trial ends at the declaration or the time limit).
    declared_position_m: (3,) where the policy says the source is [m]; None declares the nose
    (sensor midpoint) position at the moment of the declaration.
    declared_covariance_m2: (3, 3) the policy's covariance of that position [m^2], or None
    for policies without one.
    phase: which part of the policy chose this action (e.g. "explore", "approach"), for logs.
    expected_gain: what the policy expected the action to gain (its own criterion, e.g.
    nats of information per second), or None.
    propose: a landmark hypothesis the loop offers the estimator (one that has ``propose``)
    before the next step, or None.
    """

    world_t_target: np.ndarray
    done: bool = False
    note: str = field(default="")
    frame: str | int = "ee"
    declared_position_m: np.ndarray | None = None
    declared_covariance_m2: np.ndarray | None = None
    phase: str = ""
    expected_gain: float | None = None
    propose: LandmarkProposal | None = None


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        """Start a new trial from fingertip position world_t_ee0 (3,) [m]."""
        ...

    def act(self, inp: PolicyInput) -> Command: ...
