"""Device interfaces the closed loop talks to: the arm, the nose (sensor board), the clock.

Each has a simulated implementation (oio_slam.sim) and a serial one (oio_slam.hardware); the
same contract tests (tests/contracts) run against both.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from oio_slam.types import JointState, SensorSample


@runtime_checkable
class Arm(Protocol):
    """A 5-joint arm: encoder readings in, joint targets out."""

    joint_names: tuple[str, ...]

    def read(self) -> JointState:
        """The latest encoder reading."""
        ...

    def command(self, q_target_rad: np.ndarray) -> None:
        """Move toward (5,) joint targets [rad]; speed/accel/jerk limits apply on the arm side.

        Error contract, the same for every implementation: a target that is not a (5,) vector
        of finite angles (wrong length or shape, NaN, inf) is a kinematics problem and raises
        :class:`~oio_slam.errors.KinematicsError` before anything moves. A finite target
        beyond the joint limits is not an error: the arm clips it to its own limits (the model's
        for the simulator, the calibrated ranges for the serial arm). Using a closed arm, or
        a device failure, raises :class:`~oio_slam.errors.DeviceError`.
        """
        ...

    def close(self) -> None:
        """Release the arm. Idempotent; read() and command() raise DeviceError afterwards."""
        ...


@runtime_checkable
class Nose(Protocol):
    """The fingertip sensor board: odour sensors with temperature/humidity beside each."""

    def read(self) -> list[SensorSample]:
        """All samples received since the previous call, oldest first (t_s non-decreasing);
        each sample is returned once. Values are finite; a missing temperature/humidity is
        NaN; "ec" samples carry t_step_s >= 0 and step_id >= 0, "mox" ones NaN and -1."""
        ...

    def close(self) -> None:
        """Stop the board. Idempotent; read() afterwards returns what was left, never raises."""
        ...


@runtime_checkable
class Clock(Protocol):
    """Trial time. The simulator's clock advances the simulated world when slept on."""

    def now(self) -> float:
        """Seconds since the trial started."""
        ...

    def sleep_until(self, t_s: float) -> None: ...
