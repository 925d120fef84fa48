"""SerialArm over real pyserial against SimServoBus: the Arm contract, calibration, faults."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from oio_slam.devices import Arm
from oio_slam.errors import ConfigError, DeviceError, KinematicsError
from oio_slam.hardware import feetech as ft
from oio_slam.hardware.arm import SerialArm, SerialArmConfig
from oio_slam.hardware.bus import PortLostError, ServoError
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.sim_servo import SimServoBus
from oio_slam.types import JointState

from .conftest import DATA

pytestmark = pytest.mark.timeout(60)

FAST = SerialArmConfig(
    max_speed_rad_s=3.0, timeout_s=0.02, reconnect_interval_s=0.05, reconnect_timeout_s=3.0
)


@pytest.fixture
def cal():
    return ArmCalibration.from_lerobot_json(DATA / "so101_follower.json")


@pytest.fixture
def sim(cal):
    return SimServoBus.from_calibration(cal)


@pytest.fixture
def arm(serve, sim, cal):
    a = SerialArm(serve(sim), cal, FAST)
    yield a
    a.close()


def wait_until(pred, timeout_s=3.0, arm=None):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if arm is not None:
            arm.read()
        if pred():
            return True
        time.sleep(0.005)
    return False


def test_contract(arm, sim):
    assert isinstance(arm, Arm)
    assert arm.joint_names == (
        "shoulder_pan",
        "shoulder_lift",
        "elbow_flex",
        "wrist_flex",
        "wrist_roll",
    )
    s0 = arm.read()
    s1 = arm.read()
    assert isinstance(s0, JointState)
    assert s0.q_rad.shape == (5,) and s0.q_rad.dtype == np.float64
    assert s0.ticks is not None and s0.ticks.shape == (5,)
    assert s1.t_s >= s0.t_s
    # sim starts at the middle of each range: joint zero of the "new calibration" convention
    assert np.allclose(s0.q_rad, 0.0, atol=2 * 2 * np.pi / 4096)
    with pytest.raises(KinematicsError):
        arm.command(np.zeros(4))
    with pytest.raises(KinematicsError):
        arm.command(np.array([0, 0, np.nan, 0, 0]))
    arm.close()
    arm.close()
    with pytest.raises(DeviceError):
        arm.read()


def test_torque_on_at_start_and_hold(arm, sim):
    arm.read()  # barrier
    for s in sim.servos.values():
        assert s.get("Torque_Enable") == 1 and s.get("Lock") == 1
        assert s.get("Goal_Position") == s.present()
    arm.set_torque(False)
    arm.read()
    assert all(s.get("Torque_Enable") == 0 for s in sim.servos.values())


def test_command_moves_joints_with_limits(arm, sim, cal):
    target = np.array([0.1, -0.2, 0.15, 0.05, -0.3])
    arm.command(target)
    arm.read()
    s = sim.servos[1]
    assert (
        s.get("Goal_Velocity") == FAST.speed_ticks_s and s.get("Acceleration") == FAST.accel_units
    )
    assert wait_until(lambda: np.allclose(arm.last_state.q_rad, target, atol=0.002), arm=arm)
    # the goal the servo got is the calibrated tick value
    assert sim.servos[4].get("Goal_Position") == round(cal.rad_to_ticks(target)[3])


def test_command_is_clipped_to_calibrated_range(arm, sim, cal):
    arm.command(np.array([3.0, 0, 0, 0, 0]))
    arm.read()
    assert sim.servos[1].get("Goal_Position") == cal.joints[0].range_max
    assert arm.stats.clipped_commands == 1


def test_calibration_mismatch_fails_fast(serve, cal):
    sim = SimServoBus(cal.ids)  # EEPROM offsets 0: not this calibration
    with pytest.raises(ConfigError, match="Homing_Offset"):
        SerialArm(serve(sim), cal, FAST)


def test_write_calibration(serve, cal):
    sim = SimServoBus(cal.ids)
    cfg = SerialArmConfig(write_calibration=True, timeout_s=0.02)
    with SerialArm(serve(sim), cal, cfg) as arm:
        arm.read()
    assert [sim.servos[i].homing_offset for i in cal.ids] == [j.homing_offset for j in cal.joints]
    assert sim.servos[4].get("Min_Position_Limit") == cal.joints[3].range_min


def test_missing_servo_fails_fast(serve, cal):
    sim = SimServoBus((1, 2, 4, 5))
    with pytest.raises(DeviceError, match=r"\[3\]"):
        SerialArm(serve(sim), cal, FAST)


def test_transient_faults_are_retried(arm, sim):
    sim.faults.corrupt_next = 1
    arm.read()
    sim.faults.garbage_next = 2
    arm.read()
    sim.faults.drop_next = 1
    arm.read()
    assert arm.bus.stats.checksum_errors >= 1 and arm.bus.stats.retries >= 2
    assert arm.stats.read_failures == 0


def test_timeout_raises_after_retries(arm, sim):
    sim.faults.drop_next = 1000
    with pytest.raises(DeviceError):
        arm.read()
    assert arm.stats.read_failures == 1
    sim.faults.drop_next = 0
    arm.read()


def test_overload_makes_arm_safe(arm, sim):
    sim.faults.error_bits[2] = int(ft.StatusBit.OVERLOAD)
    state = arm.read()  # still returns data
    assert state.q_rad.shape == (5,)
    assert arm.faulted and arm.stats.faults == 1
    arm.read()
    assert all(s.get("Torque_Enable") == 0 for s in sim.servos.values())  # torque off
    with pytest.raises(ServoError, match="faulted"):
        arm.command(np.zeros(5))
    sim.faults.error_bits.clear()
    arm.clear_fault()
    arm.read()
    assert all(s.get("Torque_Enable") == 1 for s in sim.servos.values())  # torque restored
    assert all(s.get("Goal_Position") == s.present() for s in sim.servos.values())  # held
    arm.command(np.zeros(5))


def test_voltage_warning_is_counted_not_fatal(arm, sim):
    sim.faults.error_bits[1] = int(ft.StatusBit.VOLTAGE)
    arm.read()
    assert not arm.faulted and arm.stats.servo_error_reports == 1
    arm.command(np.zeros(5))


def test_port_disappears_and_comes_back(arm, sim):
    arm.command(np.full(5, 0.05))
    assert wait_until(lambda: np.allclose(arm.last_state.q_rad, 0.05, atol=0.002), arm=arm)
    sim.disappear()
    timer = threading.Timer(0.3, sim.reappear)
    timer.start()
    try:
        t_end = time.monotonic() + 5
        while arm.stats.reconnects == 0 and time.monotonic() < t_end:
            state = arm.read()
    finally:
        timer.join()
    assert arm.stats.port_losses == 1 and arm.stats.reconnects == 1
    # after the replug the servos powered up with torque off: the arm held, then restored torque
    state = arm.read()
    assert np.allclose(state.q_rad, 0.05, atol=0.002)
    for s in sim.servos.values():
        assert s.get("Torque_Enable") == 1 and s.get("Goal_Position") == s.present()


def test_port_gone_for_good_raises(serve, sim, cal):
    cfg = SerialArmConfig(timeout_s=0.02, reconnect_interval_s=0.05, reconnect_timeout_s=0.3)
    with SerialArm(serve(sim), cal, cfg) as arm:
        sim.disappear()
        with pytest.raises(PortLostError, match="did not come back"):
            for _ in range(50):
                arm.read()


def test_fault_action_hold(serve, sim, cal):
    cfg = SerialArmConfig(timeout_s=0.02, fault_action="hold")
    with SerialArm(serve(sim), cal, cfg) as arm:
        sim.faults.error_bits[5] = int(ft.StatusBit.OVERCURRENT)
        arm.read()
        arm.read()
        assert arm.faulted and arm.stats.safe_actions == 1
        for s in sim.servos.values():
            assert s.get("Torque_Enable") == 1 and s.get("Goal_Position") == s.present()
