from __future__ import annotations

import numpy as np
import pytest

from oio_slam.app.loop import LoopConfig, StepBuilder
from oio_slam.errors import ConfigError
from oio_slam.kinematics import ArmModel
from oio_slam.types import JointState, Observation


@pytest.fixture(scope="module")
def arm():
    return ArmModel.default()


def _obs(k):
    return (Observation(float(k), k % 2, -10.0 - k, 0.3, 0.1, False, 1.0),)


def _js(k):
    return JointState(float(k), np.array([-1.9 + 0.1 * k, 0.1, -0.1, 0.2, 0.0]))


def test_no_lag_is_one_step_per_reading(arm):
    b = StepBuilder(arm, 0)
    for k in range(4):
        st = b.add(_js(k), _obs(k))
        assert st.k == k and st.t_s == float(k) and st.observations == _obs(k)
        assert (st.odometry is None) == (k == 0)
        assert st.world_T_ee.equals(arm.world_T_ee(_js(k).q_rad), 1e-12)
        if k:
            expect = arm.world_T_ee(_js(k - 1).q_rad).between(arm.world_T_ee(_js(k).q_rad))
            assert st.odometry.ee0_T_ee1.equals(expect, 1e-9)


def test_lag_attaches_readings_to_earlier_poses(arm):
    b = StepBuilder(arm, 2)
    assert b.add(_js(0), _obs(0)) is None
    assert b.add(_js(1), _obs(1)) is None
    st = b.add(_js(2), _obs(2))  # pose 0 gets the readings of actions 0..2
    assert st.k == 0 and st.t_s == 0.0 and st.odometry is None
    assert [o.t_s for o in st.observations] == [0.0, 1.0, 2.0]
    st = b.add(_js(3), _obs(3))  # pose 1 gets action 3's reading
    assert st.k == 1 and st.t_s == 1.0 and [o.t_s for o in st.observations] == [3.0]
    assert st.odometry.t0_s == 0.0 and st.odometry.t1_s == 1.0
    assert st.world_T_ee.equals(arm.world_T_ee(_js(1).q_rad), 1e-12)


def test_lag_must_be_a_non_negative_integer():
    with pytest.raises(ConfigError):
        LoopConfig(sensor_lag_steps=-1)


def test_readings_carry_how_long_their_sensor_held_still(arm):
    b = StepBuilder(arm, 1)
    q_moving = [np.array([-1.9 + 0.1 * k, 0.1, -0.1, 0.2, 0.0]) for k in range(3)]
    held = q_moving[-1]
    got = []
    for k in range(8):
        q = q_moving[k] if k < 3 else held.copy()
        st = b.add(JointState(float(k), q), _obs(k))
        if st is not None:
            got.extend(o.still_s for o in st.observations)
    # held from t = 2 on: the reading at t = k began at k - 1, after k - 3 s still
    assert got == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0]
