"""The Arm contract (oio_slam.devices.Arm), run against every implementation.

A subclass provides the ``arm`` fixture (an open arm at rest inside its joint limits), and
:meth:`ArmContract.let_time_pass`, which lets the arm move for a while (the simulator is
advanced, a serial arm is polled in wall time).
"""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.devices import Arm
from oio_slam.errors import DeviceError, KinematicsError
from oio_slam.types import JointState

N_JOINTS = 5

#: Commands every Arm refuses with KinematicsError: wrong shapes, NaN and infinite angles.
MALFORMED = {
    "four_joints": np.zeros(4),
    "six_joints": np.zeros(6),
    "scalar": np.float64(0.0),
    "row_matrix": np.zeros((1, 5)),
    "nan": np.array([0.0, 0.0, np.nan, 0.0, 0.0]),
    "inf": np.array([0.0, -np.inf, 0.0, 0.0, 0.0]),
}


class ArmContract:
    """Base class of the Arm contract tests; subclasses name themselves ``Test...``."""

    #: a small joint move [rad] every arm can make from its rest pose inside its limits
    step_rad = np.array([0.08, -0.06, 0.06, 0.05, -0.08])
    #: how long the arm is given to make that move [s of its own time]
    move_time_s = 1.5

    @pytest.fixture
    def arm(self) -> Arm:
        raise NotImplementedError("a contract subclass provides the arm fixture")

    def let_time_pass(self, arm: Arm, seconds: float) -> None:
        """Let the arm move for ``seconds`` of its own time."""
        raise NotImplementedError

    def joint_limits(self, arm: Arm) -> tuple[np.ndarray, np.ndarray]:
        """(5,) lower and (5,) upper joint limits [rad] of this arm."""
        raise NotImplementedError

    def test_is_an_arm(self, arm):
        assert isinstance(arm, Arm)
        assert len(arm.joint_names) == N_JOINTS
        assert all(isinstance(n, str) and n for n in arm.joint_names)

    def test_read_is_a_finite_joint_state_with_time_not_going_back(self, arm):
        states = []
        for _ in range(3):
            states.append(arm.read())
            self.let_time_pass(arm, 0.02)
        for s in states:
            assert isinstance(s, JointState)
            q = np.asarray(s.q_rad)
            assert q.shape == (N_JOINTS,) and q.dtype == np.float64
            assert np.all(np.isfinite(q))
            assert np.isfinite(s.t_s)
        t = [s.t_s for s in states]
        assert all(b >= a for a, b in zip(t, t[1:], strict=False)), t

    def test_valid_command_moves_toward_target(self, arm):
        q0 = arm.read().q_rad
        target = q0 + self.step_rad
        arm.command(target)
        self.let_time_pass(arm, self.move_time_s)
        q1 = arm.read().q_rad
        before = float(np.linalg.norm(target - q0))
        after = float(np.linalg.norm(target - q1))
        assert after < 0.5 * before, f"moved from {q0} to {q1}, target {target}"

    @pytest.mark.parametrize("name", sorted(MALFORMED))
    def test_malformed_command_raises_kinematics_error(self, arm, name):
        with pytest.raises(KinematicsError, match="finite") as info:
            arm.command(MALFORMED[name])
        assert not isinstance(info.value, DeviceError)
        # the refused command changed nothing: the arm still reads and takes a valid target
        q0 = arm.read().q_rad
        arm.command(q0)

    def test_finite_target_beyond_the_limits_is_clipped_not_refused(self, arm):
        lo, hi = self.joint_limits(arm)
        q0 = arm.read().q_rad
        arm.command(q0 + np.array([10.0, 0.0, 0.0, 0.0, -10.0]))
        self.let_time_pass(arm, 0.3)
        q = arm.read().q_rad
        tol = 0.01
        assert np.all(q >= lo - tol) and np.all(q <= hi + tol), (q, lo, hi)
        assert q[0] > q0[0] and q[4] < q0[4], "the arm did not head for the clipped target"

    def test_close_is_idempotent_and_final(self, arm):
        arm.close()
        arm.close()
        with pytest.raises(DeviceError):
            arm.read()
        with pytest.raises(DeviceError):
            arm.command(np.zeros(N_JOINTS))
