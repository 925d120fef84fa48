from __future__ import annotations

import math

import gtsam
import numpy as np
import pinocchio as pin
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11  # noqa: F401 (API presence)
from hypothesis import given, settings
from hypothesis import strategies as st

from oio_slam.errors import KinematicsError, ModelError
from oio_slam.kinematics import ArmModel, EncoderModel, JointTrajectory, MotionLimits, ToolConfig
from oio_slam.kinematics.conversions import (
    gtsam_to_pin_tangent,
    pin_to_gtsam_tangent,
    pose3_to_se3,
    pose3_to_xyz_quat_xyzw,
    rotation_to_quat_xyzw,
    se3_to_pose3,
    xyz_quat_xyzw_to_pose3,
)
from oio_slam.kinematics.model import example_robot_data_path


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.default()


def random_q(arm, rng):
    return rng.uniform(arm.lower_rad, arm.upper_rad)


def test_so101_joints_and_reach(arm):
    assert arm.joint_names == (
        "shoulder_pan",
        "shoulder_lift",
        "elbow_flex",
        "wrist_flex",
        "wrist_roll",
    )
    assert arm.n_sensors == 2
    p = arm.positions(arm.home_q_rad)
    # the sensors sit 100 mm beyond the fingertip, away from the base
    assert np.linalg.norm(p[1] - p[0]) == pytest.approx(math.hypot(0.1, 0.015), abs=1e-9)
    assert np.linalg.norm(p[1, :2]) > np.linalg.norm(p[0, :2])


def test_fk_matches_pinocchio_directly(arm):
    rng = np.random.default_rng(0)
    full = pin.buildModelFromUrdf(str(arm.urdf_path))
    data = full.createData()
    fid = full.getFrameId("gripper_frame_link")
    for _ in range(50):
        q = random_q(arm, rng)
        qf = np.concatenate([q, [0.0]])  # gripper held at 0
        pin.framesForwardKinematics(full, data, qf)
        M = data.oMf[fid]
        fk = arm.fk(q)
        np.testing.assert_allclose(fk.world_T_ee.matrix(), M.homogeneous, atol=1e-12)
        for i, s in enumerate(fk.world_T_sensors):
            expect = M.act(np.asarray(arm.tool.ee_t_sensor_m[i]))
            np.testing.assert_allclose(s.translation(), expect, atol=1e-12)
        np.testing.assert_allclose(
            arm.positions(q)[1:], [s.translation() for s in fk.world_T_sensors], atol=1e-12
        )


def test_pose3_se3_round_trip_both_ways():
    rng = np.random.default_rng(1)
    for _ in range(20):
        M = pin.SE3.Random()
        back = pose3_to_se3(se3_to_pose3(M))
        np.testing.assert_allclose(back.homogeneous, M.homogeneous, atol=1e-12)
        T = gtsam.Pose3.Expmap(rng.normal(size=6))
        np.testing.assert_allclose(se3_to_pose3(pose3_to_se3(T)).matrix(), T.matrix(), atol=1e-12)


def test_tangent_order_conversion_matches_exponential_maps():
    rng = np.random.default_rng(2)
    xi_vw = rng.normal(size=6) * 0.3
    M = pin.exp6(pin.Motion(xi_vw))
    T = gtsam.Pose3.Expmap(pin_to_gtsam_tangent(xi_vw))
    np.testing.assert_allclose(T.matrix(), M.homogeneous, atol=1e-12)
    np.testing.assert_allclose(gtsam_to_pin_tangent(pin_to_gtsam_tangent(xi_vw)), xi_vw)


def test_quaternion_order_xyzw_with_z_rotation():
    T = gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([1.0, 2.0, 3.0]))
    v = pose3_to_xyz_quat_xyzw(T)
    np.testing.assert_allclose(v, [1, 2, 3, 0, 0, math.sin(0.15), math.cos(0.15)], atol=1e-12)
    assert xyz_quat_xyzw_to_pose3(v).equals(T, 1e-12)
    np.testing.assert_allclose(rotation_to_quat_xyzw(T.rotation().matrix()), v[3:], atol=1e-12)


def test_body_jacobian_against_manifold_numerical_derivative(arm):
    rng = np.random.default_rng(3)
    eps = 1e-6
    for _ in range(10):
        q = random_q(arm, rng)
        T = arm.world_T_ee(q)
        J = arm.jacobian(q)
        Jn = np.zeros_like(J)
        for j in range(arm.n_joints):
            dq = np.zeros(arm.n_joints)
            dq[j] = eps
            Jn[:, j] = (
                T.localCoordinates(arm.world_T_ee(q + dq))
                - T.localCoordinates(arm.world_T_ee(q - dq))
            ) / (2 * eps)
        np.testing.assert_allclose(J, Jn, atol=1e-6)
        for frame in (-1, 0, 1, "nose"):
            Jp = arm.point_jacobian(q, frame)
            Jpn = np.column_stack(
                [
                    (arm.point(q + e, frame) - arm.point(q - e, frame)) / (2 * eps)
                    for e in np.eye(arm.n_joints) * eps
                ]
            )
            np.testing.assert_allclose(Jp, Jpn, atol=1e-7)


def test_odometry_covariance_matches_monte_carlo(arm):
    rng = np.random.default_rng(4)
    q0 = np.array([-1.0, 0.3, -0.4, 0.5, 0.2])
    q1 = q0 + np.array([0.05, -0.02, 0.03, 0.01, -0.04])
    sigma = 2e-3  # larger than quantisation so linearisation is tested, not the rounding
    odo = arm.odometry(q0, q1, 0.0, 1.0, reading_sigma_rad=sigma)
    drift = arm.encoder.drift_variance_rad2_per_s * 1.0
    n = 20000
    xs = np.empty((n, 6))
    for k in range(n):
        d0 = rng.normal(0, sigma, 5)
        d1 = rng.normal(0, 1, 5) * np.sqrt(sigma**2 + drift)
        T = arm.world_T_ee(q0 + d0).between(arm.world_T_ee(q1 + d1))
        xs[k] = odo.ee0_T_ee1.localCoordinates(T)
    emp = np.cov(xs.T)
    sd = np.sqrt(np.diag(odo.covariance))
    # each variance within ~4 standard errors of a chi-square estimate (sqrt(2/n) relative)
    np.testing.assert_allclose(
        np.diag(emp), np.diag(odo.covariance), rtol=4 * math.sqrt(2 / n) + 0.01
    )
    corr_model = odo.covariance / np.outer(sd, sd)
    corr_emp = emp / np.outer(np.sqrt(np.diag(emp)), np.sqrt(np.diag(emp)))
    np.testing.assert_allclose(corr_emp, corr_model, atol=0.03)
    assert np.all(np.linalg.eigvalsh(odo.covariance) > 0)


def test_ik_reaches_random_reachable_targets_under_1mm(arm):
    rng = np.random.default_rng(5)
    for frame in (-1, 0, "nose"):
        for _ in range(15):
            target = arm.point(random_q(arm, rng), frame)
            res = arm.ik(target, arm.home_q_rad, frame=frame, rng=rng, face_target=False)
            assert res.reached, (frame, target, res.error_m)
            assert np.linalg.norm(arm.point(res.q_rad, frame) - target) < 1e-3
            assert np.all(res.q_rad >= arm.lower_rad - 1e-12) and np.all(
                res.q_rad <= arm.upper_rad + 1e-12
            )


def test_ik_facing_target_reaches_forward_targets_and_never_folds_back(arm):
    rng = np.random.default_rng(8)
    n = 0
    while n < 30:
        q = random_q(arm, rng)
        p = arm.point(q, "nose")
        if abs(arm.facing_angle(p) - q[0]) > 0.1 or np.hypot(p[0], p[1]) < 0.1:
            continue  # a folded-back (or over-the-base) configuration: not a forward target
        n += 1
        res = arm.ik(p, arm.home_q_rad, frame="nose", rng=rng)
        assert res.reached, (p, res.error_m)
        assert abs(res.q_rad[0] - arm.facing_angle(p)) <= arm.facing_window_rad + 1e-9
    # a target behind the pan range cannot be reached by folding back over the base
    behind = arm.point(np.array([0.0, -1.7, -1.69, 0.0, 0.0]), "nose")  # folded: x < 0
    assert behind[0] < -0.3
    res = arm.ik(behind, arm.home_q_rad, frame="nose")
    assert (
        abs(res.q_rad[0] - np.clip(arm.facing_angle(behind), arm.lower_rad[0], arm.upper_rad[0]))
        <= 0.16
    )
    assert not res.reached
    assert arm.ik(behind, arm.home_q_rad, frame="nose", face_target=False).reached


def test_facing_angle_turns_the_arm_plane_toward_the_target(arm):
    for pan in (-1.5, -0.4, 0.0, 0.7, 1.8):
        q = np.array([pan, 0.3, -0.2, 0.1, 0.0])
        assert arm.facing_angle(arm.point(q, "nose")) == pytest.approx(pan, abs=0.02)


def test_ik_unreachable_returns_closest_and_says_so(arm):
    target = np.array([2.0, 0.0, 0.2])
    res = arm.ik(target, arm.home_q_rad)
    assert not res.reached
    # the closest reachable point is at the arm's reach limit toward the target
    reach = np.linalg.norm(arm.point(res.q_rad))
    assert res.error_m == pytest.approx(np.linalg.norm(target - arm.point(res.q_rad)))
    assert 0.35 < reach < 0.6
    assert res.error_m < 2.0 - 0.35


@given(st.lists(st.floats(-1.5, 1.5), min_size=5, max_size=5), st.floats(0.005, 0.2))
@settings(max_examples=25, deadline=None)
def test_trajectory_never_exceeds_limits(target, dt):
    lim = MotionLimits()
    traj = JointTrajectory(lim, np.zeros(5))
    traj.set_target(np.array(target))
    q_prev, v_prev, a_prev = traj.q.copy(), traj.qd.copy(), traj.qdd.copy()
    t = 0.0
    while not traj.at_target and t < 60:
        traj.step(dt)
        t += dt
        assert np.all(np.abs(traj.qd) <= lim.v_rad_s * (1 + 1e-9))
        assert np.all(np.abs(traj.qdd) <= lim.a_rad_s2 * (1 + 1e-9))
        assert np.all(np.abs(traj.qdd - a_prev) <= lim.j_rad_s3 * dt * (1 + 1e-6) + 1e-12)
        # positions and velocities change no faster than the limits allow
        assert np.all(np.abs(traj.q - q_prev) <= lim.v_rad_s * dt * (1 + 1e-6) + 1e-12)
        assert np.all(np.abs(traj.qd - v_prev) <= lim.a_rad_s2 * dt * (1 + 1e-6) + 1e-12)
        q_prev, v_prev, a_prev = traj.q.copy(), traj.qd.copy(), traj.qdd.copy()
    assert traj.at_target
    np.testing.assert_allclose(traj.q, target, atol=1e-12)


def test_trajectory_duration_matches_paper_speed():
    traj = JointTrajectory(MotionLimits(), np.zeros(5))
    # a 180 deg base turn at 10 deg/s takes a little over 18 s
    d = traj.duration_to(np.array([math.pi, 0, 0, 0, 0]))
    assert 18.0 < d < 18.5


def test_encoder_ticks_round_trip_and_quantisation():
    enc = EncoderModel()
    q = np.array([0.0, 0.1, -0.2, 1.5, -3.0])
    ticks = enc.to_ticks(q)
    assert ticks.dtype.kind == "i"
    assert np.all(np.abs(enc.to_rad(ticks) - q) <= enc.rad_per_tick / 2 + 1e-15)
    assert enc.to_ticks(np.zeros(1))[0] == 2048
    np.testing.assert_allclose(enc.rad_per_tick, 2 * math.pi / 4096)
    # paper Table I, base first, read as deg^2/s
    np.testing.assert_allclose(enc.drift_variance_rad2_per_s[0], 2e-2 * (math.pi / 180) ** 2)


def test_encoder_bias_random_walk_variance():
    enc = EncoderModel()
    rng = np.random.default_rng(6)
    b = np.zeros((4000, 5))
    for _ in range(60):
        b = b + rng.normal(size=b.shape) * np.sqrt(enc.drift_variance_rad2_per_s)
    np.testing.assert_allclose(b.var(axis=0), enc.drift_variance_rad2_per_s * 60, rtol=0.1)
    one = enc.advance_bias(np.zeros(5), 60.0, np.random.default_rng(7))
    assert one.shape == (5,) and np.all(np.isfinite(one))


@pytest.mark.parametrize(
    "rel,frame",
    [
        ("ur_description/urdf/ur5_robot.urdf", "tool0"),
        ("panda_description/urdf/panda.urdf", "panda_hand"),
    ],
)
def test_other_urdfs_load(rel, frame):
    locked = {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0} if "panda" in rel else None
    a = ArmModel(
        example_robot_data_path(rel),
        ee_frame=frame,
        locked_q=locked,
        tool=ToolConfig(ee_t_sensor_m=((0, 0, 0.1),)),
    )
    assert a.n_joints == (6 if "ur5" in rel else 7)
    q = np.clip(np.zeros(a.n_joints), a.lower_rad, a.upper_rad)
    assert a.positions(q).shape == (2, 3)
    o = a.odometry(q, q + 0.01 * (a.upper_rad > q), 0.0, 0.5)
    assert o.covariance.shape == (6, 6)


def test_bad_inputs_raise_our_errors(arm, tmp_path):
    with pytest.raises(KinematicsError, match="5 values"):
        arm.fk(np.zeros(4))
    with pytest.raises(KinematicsError, match="NaN"):
        arm.fk(np.array([0, 0, np.nan, 0, 0]))
    with pytest.raises(KinematicsError, match="outside"):
        arm.check_q(np.array([3.0, 0, 0, 0, 0]))
    with pytest.raises(KinematicsError, match="unknown frame"):
        arm.point(arm.home_q_rad, frame=7)
    with pytest.raises(KinematicsError, match="finite 3-vector"):
        arm.ik(np.array([np.nan, 0, 0]))
    with pytest.raises(KinematicsError, match="t1_s >= t0_s"):
        arm.odometry(arm.home_q_rad, arm.home_q_rad, 1.0, 0.0)
    with pytest.raises(ModelError, match="does not exist"):
        ArmModel(tmp_path / "nope.urdf", ee_frame="x")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/><joint")
    with pytest.raises(ModelError, match="could not parse"):
        ArmModel(bad, ee_frame="a")
    with pytest.raises(ModelError, match="frame 'nope'"):
        ArmModel(
            example_robot_data_path("so_arm_description/urdf/so101.urdf"),
            ee_frame="nope",
            locked_q={"gripper": 0.0},
        )
    with pytest.raises(ModelError, match="joint 'elbow'"):
        ArmModel(
            example_robot_data_path("so_arm_description/urdf/so101.urdf"),
            ee_frame="gripper_frame_link",
            joint_names=("elbow",),
        )
