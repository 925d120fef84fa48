"""Simulated SO-101: joint servos under the trajectory limits, encoders with quantisation and drift.

Implements :class:`oio_slam.devices.Arm`. Assumptions:

* Each servo closes its position loop on its **own encoder**: the jerk-limited trajectory
  (:class:`~oio_slam.kinematics.trajectory.JointTrajectory`, the paper's 10 deg/s, 700 deg/s^2,
  300 deg/s^3) runs in encoder coordinates, and the true joint angle is that minus the
  encoder's current bias: q_true = q_servo - bias. So drift moves the real fingertip away from
  where the encoders say it is, which is exactly what odometry has to live with.
* The bias is zero at t = 0 (encoders calibrated at the trial start) and then follows the
  random walk of :meth:`EncoderModel.advance_bias` (diffusion ``drift_variance_rad2_per_s``).
* True angles are clipped to the joint limits (hard stops). Commands are clipped to the limits
  by the trajectory; a malformed command raises KinematicsError.
* A reading is EncoderModel.read(q_true, bias): the ticks, and q_rad = to_rad(ticks).
"""

from __future__ import annotations

import logging

import numpy as np

from oio_slam.errors import DeviceError, KinematicsError
from oio_slam.kinematics import ArmModel, EncoderModel, JointTrajectory, MotionLimits
from oio_slam.types import JointState

logger = logging.getLogger(__name__)


class SimArm:
    """The simulated arm. The world calls :meth:`advance`; controllers call read/command."""

    def __init__(
        self,
        model: ArmModel,
        q0_rad: np.ndarray,
        rng: np.random.Generator,
        *,
        limits: MotionLimits | None = None,
        encoder: EncoderModel | None = None,
    ) -> None:
        self.model = model
        self.joint_names = tuple(model.joint_names)
        self.encoder = encoder or model.encoder
        q0 = model.check_q(np.asarray(q0_rad, dtype=float))
        self._rng = rng
        self._traj = JointTrajectory(limits or MotionLimits(), q0, model.lower_rad, model.upper_rad)
        self._bias = np.zeros(q0.size)
        self._q_true = q0.copy()
        self._t_s = 0.0
        self._closed = False
        self._moving = False
        self.n_commands = 0

    # ---- Arm protocol ------------------------------------------------------------------------
    def read(self) -> JointState:
        """The encoder view now: JointState(t_s, q_rad from ticks, ticks)."""
        self._check_open()
        ticks = self.encoder.read(self._q_true, self._bias, self._rng)
        return JointState(t_s=self._t_s, q_rad=self.encoder.to_rad(ticks), ticks=ticks)

    def command(self, q_target_rad: np.ndarray) -> None:
        """New (5,) joint target [rad] in encoder coordinates; limits apply on the arm side."""
        self._check_open()
        q = np.asarray(q_target_rad, dtype=float)
        if q.shape != self._q_true.shape or not np.all(np.isfinite(q)):
            raise KinematicsError(
                f"joint target must be a finite {self._q_true.shape} vector [rad], got {q!r}"
            )
        self._traj.set_target(q)
        self._moving = True
        self.n_commands += 1

    def close(self) -> None:
        self._closed = True

    # ---- simulation side ---------------------------------------------------------------------
    def advance(self, dt_s: float) -> None:
        """Move the servos dt_s [s] along their trajectories and let the encoder bias drift."""
        tr = self._traj
        if self._moving:
            tr.step(dt_s)
            # Ruckig's Finished sets q = target and qd = 0 exactly; then stop stepping
            self._moving = not (np.array_equal(tr.q, tr.target) and not tr.qd.any())
        q_servo = tr.q
        self._bias = self.encoder.advance_bias(self._bias, dt_s, self._rng)
        self._q_true = np.clip(q_servo - self._bias, self.model.lower_rad, self.model.upper_rad)
        self._t_s += dt_s

    def set_time(self, t_s: float) -> None:
        """Align the arm's clock with the world grid (avoids float accumulation)."""
        self._t_s = float(t_s)

    @property
    def true_q_rad(self) -> np.ndarray:
        """(5,) true joint angles [rad] (for scoring only; controllers must use read())."""
        return self._q_true.copy()

    @property
    def bias_rad(self) -> np.ndarray:
        """(5,) current encoder bias [rad] (reading minus truth, before quantisation)."""
        return self._bias.copy()

    @property
    def target_rad(self) -> np.ndarray:
        return self._traj.target.copy()

    @property
    def at_target(self) -> bool:
        return self._traj.at_target

    def true_positions(self) -> np.ndarray:
        """(1 + S, 3) true fingertip then sensor positions, world frame [m]."""
        return self.model.positions(self._q_true)

    def _check_open(self) -> None:
        if self._closed:
            raise DeviceError("the simulated arm is closed; create a new SimWorld for a new trial")
