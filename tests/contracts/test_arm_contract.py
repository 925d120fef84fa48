"""The Arm contract against SimArm and against SerialArm over the simulated servo bus."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from contracts.arm_contract import ArmContract
from oio_slam.hardware.arm import SerialArm, SerialArmConfig
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.sim_servo import SimServoBus
from oio_slam.sim.arm import SimArm

pytestmark = pytest.mark.timeout(60)

CALIBRATION = Path(__file__).parents[1] / "hardware" / "data" / "so101_follower.json"


class TestSimArm(ArmContract):
    @pytest.fixture
    def arm(self, arm_model):
        a = SimArm(arm_model, arm_model.home_q_rad, np.random.default_rng(3))
        yield a
        a.close()

    def let_time_pass(self, arm, seconds):
        for _ in range(round(seconds / 0.01)):
            arm.advance(0.01)

    def joint_limits(self, arm):
        return arm.model.lower_rad, arm.model.upper_rad


class TestSerialArm(ArmContract):
    move_time_s = 0.4  # the simulated servos run at the 3 rad/s this config sends

    @pytest.fixture
    def arm(self, serve):
        cal = ArmCalibration.from_lerobot_json(CALIBRATION)
        cfg = SerialArmConfig(max_speed_rad_s=3.0, timeout_s=0.02)
        a = SerialArm(serve(SimServoBus.from_calibration(cal)), cal, cfg)
        yield a
        a.close()

    def let_time_pass(self, arm, seconds):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            time.sleep(0.01)

    def joint_limits(self, arm):
        cal = arm.calibration
        a, b = cal.ticks_to_rad(cal.range_min), cal.ticks_to_rad(cal.range_max)
        return np.minimum(a, b), np.maximum(a, b)
