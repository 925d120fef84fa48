"""ReachMap: table IK against the arm's own IK, yaw against facing_angle, travel times
against the trajectory generator (Ruckig)."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.control.reach import ReachConfig, ReachMap, rest_to_rest_time_s
from oio_slam.errors import ConfigError
from oio_slam.kinematics import ArmModel, JointTrajectory, MotionLimits


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.default()


@pytest.fixture(scope="module")
def reach(arm) -> ReachMap:
    return ReachMap(arm)


@pytest.mark.parametrize(
    "limits",
    [MotionLimits(), MotionLimits(v_rad_s=2.0, a_rad_s2=1.0, j_rad_s3=5.0)],  # paper; a-limited
)
def test_travel_time_is_the_trajectory_generators(limits):
    rng = np.random.default_rng(3)
    moves = [rng.uniform(-1, 1, 5) * s for s in (1e-3, 0.02, 0.2, 1.0, 3.0) for _ in range(3)]
    got = rest_to_rest_time_s(np.array(moves), limits)
    for dq, t in zip(moves, got, strict=True):
        want = JointTrajectory(limits, np.zeros(5)).duration_to(dq)
        assert t == pytest.approx(want, rel=1e-6, abs=1e-9)


def test_the_table_agrees_with_the_arms_ik(arm, reach):
    rng = np.random.default_rng(0)
    home = arm.home_q_rad
    pts = arm.point(home, "nose") + rng.normal(0.0, 0.15, (30, 3))
    ok, q = reach.solve(pts)
    assert 5 < ok.sum() < len(pts)  # some in reach, some not
    for p, reachable, qq in zip(pts, ok, q, strict=True):
        ik = arm.ik(p, home, frame="nose", restarts=2)
        assert reachable == (ik.error_m < 0.01), (p, ik.error_m)
        if reachable:  # the table's joints put the nose within a bin or so of the target
            assert np.all(arm.lower_rad <= qq) and np.all(qq <= arm.upper_rad)
            assert np.linalg.norm(arm.point(qq, "nose") - p) < 0.015
            assert qq[0] == pytest.approx(arm.facing_angle(p), abs=1e-12)
        else:
            assert np.all(np.isnan(qq))


def test_travel_times_from_the_current_joints(arm, reach):
    home = arm.home_q_rad
    here = arm.point(home, "nose")
    pts = np.array([here, here + [0.0, 0.0, 0.05], here + [0.0, 0.0, 2.0]])
    ok, q = reach.solve(pts)
    t = reach.travel_time_s(home, q, pts)
    assert ok.tolist() == [True, True, False]
    assert t[0] == pytest.approx(0.0, abs=1e-6) and t[1] < 1.5 and t[2] == np.inf
    # the table alone times the table's configuration of that bin, not the current one
    assert reach.travel_time_s(home, q)[0] > t[0]


def test_config_and_arm_checks(arm):
    with pytest.raises(ConfigError):
        ReachConfig(bin_m=0.0)
    with pytest.raises(ConfigError):
        ReachConfig(samples=2)
