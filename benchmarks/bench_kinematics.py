"""FK + Pose3 conversion per call, and odometry with covariance per step, as medians and as
ratios to a bare pin.framesForwardKinematics call measured in the same run; the safety check
of a commanded target (kinematics/safety.py) per target and per action, beside the IK solve
every action already pays."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import time_per_call, write  # noqa: E402

from oio_slam.kinematics import ArmModel  # noqa: E402
from oio_slam.kinematics.safety import SafetyChecker  # noqa: E402


def main() -> None:
    arm = ArmModel.default()
    rng = np.random.default_rng(0)
    qs = rng.uniform(arm.lower_rad, arm.upper_rad, size=(64, arm.n_joints))
    i = iter(range(10**9))

    def q():
        return qs[next(i) % 64]

    bare = time_per_call(lambda: pin.framesForwardKinematics(arm.model, arm.data, q()), 2000)
    fk_pose3 = time_per_call(lambda: arm.world_T_ee(q()), 2000)
    fk_all = time_per_call(lambda: arm.fk(q()), 2000)
    positions = time_per_call(lambda: arm.positions(q()), 2000)
    odo = time_per_call(lambda: arm.odometry(q(), q(), 0.0, 1.0), 500)
    ik = time_per_call(
        lambda: arm.ik(arm.point(q(), "nose"), arm.home_q_rad, frame="nose"), 20, repeats=3
    )
    t0 = time.perf_counter()
    checker = SafetyChecker(arm)  # cold: loads and builds the URDF's collision meshes
    build_cold = time.perf_counter() - t0
    build_warm = time_per_call(lambda: SafetyChecker(arm), 5, repeats=3)
    verdicts = [(qq, checker.check(qq)) for qq in qs]
    safe = [qq for qq, v in verdicts if v.ok]
    refused = [qq for qq, v in verdicts if not v.ok]
    j = iter(range(10**9))
    check_safe = time_per_call(lambda: checker.check(safe[next(j) % len(safe)]), 300)
    check_refused = time_per_call(lambda: checker.check(refused[next(j) % len(refused)]), 300)
    # one sensing action: a 1 s move at 10 deg/s on every joint (path sampled every 0.15 rad)
    step = np.full(arm.n_joints, np.radians(10.0))
    move = time_per_call(lambda: checker.check_move(arm.home_q_rad, arm.home_q_rad + step), 300)
    figures = {
        "bare_framesForwardKinematics_us": bare * 1e6,
        "fk_world_T_ee_pose3_us": fk_pose3 * 1e6,
        "fk_ee_and_sensors_pose3_us": fk_all * 1e6,
        "positions_numpy_us": positions * 1e6,
        "odometry_with_covariance_us": odo * 1e6,
        "ik_nose_random_target_ms": ik * 1e3,
        "ratio_fk_pose3_to_bare": fk_pose3 / bare,
        "ratio_odometry_to_bare": odo / bare,
        "safety_build_cold_s": build_cold,
        "safety_build_cached_ms": build_warm * 1e3,
        "safety_check_safe_target_us": check_safe * 1e6,
        "safety_check_refused_target_us": check_refused * 1e6,
        "safety_check_one_action_move_us": move * 1e6,
        "safety_collision_pairs": float(checker.n_pairs),
        "ratio_safety_check_to_bare_fk": check_safe / bare,
        "ratio_safety_action_to_ik": move / ik,
    }
    for k, v in figures.items():
        print(f"{k:40s} {v:10.2f}")
    write("kinematics", figures)


if __name__ == "__main__":
    main()
