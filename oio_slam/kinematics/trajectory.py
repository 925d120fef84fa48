"""Joint motion under velocity, acceleration and jerk limits (Ruckig, time-synchronised).

The paper holds every joint at 10 deg/s, 700 deg/s^2 and 300 deg/s^3; those are the defaults.
The generator is online: a new target may be set at any time, and motion continues smoothly
from the current position, velocity and acceleration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from oio_slam.errors import ConfigError, KinematicsError

DEG = math.pi / 180.0


@dataclass(frozen=True, slots=True, kw_only=True)
class MotionLimits:
    """Per-joint limits, the same for every joint [rad/s, rad/s^2, rad/s^3]."""

    v_rad_s: float = 10.0 * DEG
    a_rad_s2: float = 700.0 * DEG
    j_rad_s3: float = 300.0 * DEG

    def __post_init__(self) -> None:
        for name in ("v_rad_s", "a_rad_s2", "j_rad_s3"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"MotionLimits.{name} must be positive and finite, got {v!r}")


class JointTrajectory:
    """Stateful jerk-limited tracker for J joints.

    step(dt_s) advances by dt_s (any positive value; Ruckig is re-created when dt changes) and
    returns the new joint positions (J,) [rad].
    """

    def __init__(
        self,
        limits: MotionLimits,
        q0_rad: np.ndarray,
        lower_rad: np.ndarray | None = None,
        upper_rad: np.ndarray | None = None,
    ) -> None:
        q0 = np.asarray(q0_rad, dtype=float)
        if q0.ndim != 1 or not np.all(np.isfinite(q0)):
            raise KinematicsError(f"initial joint vector must be finite (J,), got {q0!r}")
        self.limits = limits
        self.n = q0.size
        self._lower = None if lower_rad is None else np.asarray(lower_rad, dtype=float)
        self._upper = None if upper_rad is None else np.asarray(upper_rad, dtype=float)
        self.q = q0.copy()
        self.qd = np.zeros(self.n)
        self.qdd = np.zeros(self.n)
        self.target = q0.copy()
        self._dt: float | None = None
        self._otg: Ruckig | None = None
        self._inp = InputParameter(self.n)
        self._out = OutputParameter(self.n)
        self._inp.max_velocity = [limits.v_rad_s] * self.n
        self._inp.max_acceleration = [limits.a_rad_s2] * self.n
        self._inp.max_jerk = [limits.j_rad_s3] * self.n

    def set_target(self, q_target_rad: np.ndarray) -> None:
        """New joint target (J,) [rad], clipped to the joint limits when known."""
        q = np.asarray(q_target_rad, dtype=float)
        if q.shape != (self.n,) or not np.all(np.isfinite(q)):
            raise KinematicsError(f"joint target must be a finite ({self.n},) vector, got {q!r}")
        if self._lower is not None:
            q = np.clip(q, self._lower, self._upper)
        self.target = q

    @property
    def at_target(self) -> bool:
        return bool(
            np.allclose(self.q, self.target, atol=1e-9) and np.allclose(self.qd, 0.0, atol=1e-12)
        )

    def step(self, dt_s: float) -> np.ndarray:
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise KinematicsError(f"dt_s must be positive, got {dt_s!r}")
        if self.at_target:
            return self.q
        if self._otg is None or self._dt != dt_s:  # _otg is None exactly when _dt is
            self._otg = Ruckig(self.n, dt_s)
            self._dt = dt_s
        inp = self._inp
        inp.current_position = self.q.tolist()
        inp.current_velocity = self.qd.tolist()
        inp.current_acceleration = self.qdd.tolist()
        inp.target_position = self.target.tolist()
        inp.target_velocity = [0.0] * self.n
        inp.target_acceleration = [0.0] * self.n
        res = self._otg.update(inp, self._out)
        if res not in (Result.Working, Result.Finished):
            raise KinematicsError(f"trajectory generation failed ({res}); check the motion limits")
        self.q = np.array(self._out.new_position)
        self.qd = np.array(self._out.new_velocity)
        self.qdd = np.array(self._out.new_acceleration)
        if res == Result.Finished:
            self.q = self.target.copy()
            self.qd[:] = 0.0
            self.qdd[:] = 0.0
        return self.q

    def duration_to(self, q_target_rad: np.ndarray) -> float:
        """Time [s] a rest-to-rest move from the current state to q_target_rad takes."""
        from ruckig import Trajectory

        otg = Ruckig(self.n)
        inp = InputParameter(self.n)
        inp.current_position = self.q.tolist()
        inp.current_velocity = self.qd.tolist()
        inp.current_acceleration = self.qdd.tolist()
        inp.target_position = np.asarray(q_target_rad, dtype=float).tolist()
        inp.max_velocity = [self.limits.v_rad_s] * self.n
        inp.max_acceleration = [self.limits.a_rad_s2] * self.n
        inp.max_jerk = [self.limits.j_rad_s3] * self.n
        traj = Trajectory(self.n)
        otg.calculate(inp, traj)
        return float(traj.duration)
