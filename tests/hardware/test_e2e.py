"""End to end: a joint motion and a sensor stream through SerialArm and SerialNose over ptys."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from oio_slam.hardware.arm import SerialArm, SerialArmConfig
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.nose import SerialNose
from oio_slam.testing.harness import simulated_hardware
from oio_slam.types import JointState, SensorSample

from .conftest import DATA, TRANSPORTS

pytestmark = pytest.mark.timeout(60)


class WorldArm:
    """A tiny simulated world: an Arm whose joints slew toward their target at a fixed rate."""

    joint_names = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")

    def __init__(self, rate_rad_s: float = 2.0) -> None:
        self.lock = threading.Lock()
        self.q = np.zeros(5)
        self.target = np.zeros(5)
        self.rate = rate_rad_s
        self.t_last = time.monotonic()
        self.k = 0
        self.t_next_sample = 0.0

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self.t_last = now - self.t_last, now
        step = np.clip(self.target - self.q, -self.rate * dt, self.rate * dt)
        self.q = self.q + step

    def read(self) -> JointState:
        with self.lock:
            self._advance()
            return JointState(t_s=self.t_last, q_rad=self.q.copy())

    def command(self, q_target_rad: np.ndarray) -> None:
        with self.lock:
            self._advance()
            self.target = np.asarray(q_target_rad, dtype=float).copy()

    def close(self) -> None:
        pass

    def samples(self) -> list[SensorSample]:
        """Sensor 0 (MOX) reads V_RL = 1 V + 0.5 V per rad of shoulder_pan, every call."""
        with self.lock:
            self._advance()
            if self.t_last < self.t_next_sample:
                return []
            self.t_next_sample = self.t_last + 0.005  # 200 Hz
            self.k += 1
            t = self.k * 0.005
            v = 1.0 + 0.5 * self.q[0]
            return [
                SensorSample(
                    t_s=t, sensor_id=0, kind="mox", value=v, temperature_c=24.0, humidity_pct=45.0
                )
            ]


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_joint_motion_and_sensor_stream(transport):
    world = WorldArm()
    cal = ArmCalibration.from_lerobot_json(DATA / "so101_follower.json")
    target = np.array([0.4, -0.3, 0.2, 0.1, -0.5])
    cfg = SerialArmConfig(max_speed_rad_s=2.0, timeout_s=0.05)
    with simulated_hardware(
        arm=world, sample_source=world.samples, calibration=cal, transport=transport
    ) as hw:
        arm = SerialArm(hw.arm_url, hw.calibration, cfg)
        nose = SerialNose(hw.nose_url)
        try:
            states, samples = [], []
            t_end = time.monotonic() + 5.0
            k = 0
            while time.monotonic() < t_end:
                s = arm.read()
                states.append(s)
                samples += nose.read()
                if k % 5 == 0:  # a simple ramp of joint targets
                    alpha = min(1.0, k / 100)
                    arm.command(alpha * target)
                k += 1
                if alpha == 1.0 and np.allclose(s.q_rad, target, atol=0.003):
                    break
                time.sleep(0.005)
            time.sleep(0.05)
            samples += nose.read()
        finally:
            arm.close()
            nose.close()
    assert np.allclose(states[-1].q_rad, target, atol=0.003), states[-1].q_rad
    # the servos' ticks are the world's angles through the calibration
    assert np.allclose(cal.ticks_to_rad(states[-1].ticks), states[-1].q_rad)
    assert np.allclose(world.q, target, atol=0.003)
    assert arm.bus.stats.failed_transactions == 0
    assert len(samples) > 20 and nose.stats.crc_errors == 0 and nose.stats.seq_gaps == 0
    assert all(s.kind == "mox" and s.temperature_c == 24.0 for s in samples)
    # the sensor saw the motion: V_RL rose with shoulder_pan from 1.0 V to 1.2 V (1 mV steps)
    v = np.array([s.value for s in samples])
    assert v[0] == pytest.approx(1.0, abs=0.002) and v[-1] == pytest.approx(1.2, abs=0.003)
    assert np.all(np.diff(v) >= -0.0011)


def test_default_calibration_reads_the_sim_encoder_ticks_exactly():
    """Default calibration: zero at tick 2048, 2*pi/4096 per tick, as kinematics.encoder."""
    from oio_slam.kinematics.encoder import EncoderModel

    enc = EncoderModel()
    world = WorldArm()
    q_true = np.array([0.3, -0.2, 0.1, -0.05, 1.0])
    world.q = world.target = enc.to_rad(enc.to_ticks(q_true))
    with (
        simulated_hardware(arm=world, transport="oiosim") as hw,
        SerialArm(hw.arm_url, hw.calibration, SerialArmConfig(timeout_s=0.02)) as arm,
    ):
        s = arm.read()
    assert np.array_equal(s.ticks, enc.to_ticks(world.q))
    assert np.allclose(s.q_rad, world.q, atol=1e-12)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_sim_world_through_the_serial_drivers(transport):
    """The simulated world's arm and nose reached only through SerialArm/SerialNose bytes."""
    from oio_slam.sim.world import SimWorld

    w = SimWorld(seed=1)
    lock = threading.RLock()
    with simulated_hardware(
        arm=w.arm, sample_source=w.nose.read, transport=transport, world_lock=lock
    ) as hw:
        arm = SerialArm(
            hw.arm_url, hw.calibration, SerialArmConfig(timeout_s=0.05), clock=w.clock.now
        )
        nose = SerialNose(hw.nose_url, clock=w.clock.now)
        try:
            q0 = arm.read().q_rad
            arm.command(q0 + np.array([0.2, 0, 0, 0, 0]))
            samples = []
            for k in range(1, 201):
                with lock:
                    w.clock.sleep_until(k * w.dt_s)
                s = arm.read()
                samples += nose.read()
            t_end = time.monotonic() + 2
            while len(samples) < 100 and time.monotonic() < t_end:
                samples += nose.read()
                time.sleep(0.01)
        finally:
            arm.close()
            nose.close()
    assert s.t_s == pytest.approx(200 * w.dt_s)
    assert np.allclose(s.q_rad - q0, [0.2, 0, 0, 0, 0], atol=2 * 2 * np.pi / 4096)
    assert np.allclose(s.q_rad, w.arm.read().q_rad)
    assert len(samples) == 100 and nose.stats.seq_gaps == 0 and nose.stats.crc_errors == 0
    assert samples[-1].t_s == pytest.approx(200 * w.dt_s, abs=w.dt_s)
    assert all(np.isfinite(x.temperature_c) for x in samples)
