"""A whole simulated trial through the real drivers: SerialArm and SerialNose speak Feetech
and sensor-board bytes over ptys to the simulated devices, which are driven by SimWorld."""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest

from oio_slam.control.loop import LoopConfig, Truth, run_trial
from oio_slam.frontend import Frontend
from oio_slam.hardware import SerialArm, SerialArmConfig, SerialNose
from oio_slam.kinematics import ArmModel
from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import SimWorld
from oio_slam.testing.harness import simulated_hardware
from oio_slam.trial import TrialSpec, frontend_config, make_policy, run_sim_trial

pytestmark = [
    pytest.mark.skipif(sys.platform == "win32", reason="ptys are POSIX only"),
    pytest.mark.timeout(120),
]


class _LockedClock:
    """Advances the world under the lock, then hands the samples it produced to the board."""

    def __init__(self, world, lock, pending, produced):
        self._w, self._lock, self._pending, self._produced = world, lock, pending, produced

    def now(self):
        return self._w.clock.now()

    def sleep_until(self, t):
        with self._lock:
            self._w.clock.sleep_until(t)
            s = self._w.nose.read()
            self._pending.extend(s)
            self._produced[0] += len(s)


class _SyncedNose:
    """Waits (bounded) until every sample the board has produced has arrived over the pty."""

    def __init__(self, nose, produced):
        self.nose, self.produced, self.received = nose, produced, 0

    def read(self):
        out = self.nose.read()
        deadline = time.monotonic() + 2.0
        while self.received + len(out) < self.produced[0] and time.monotonic() < deadline:
            time.sleep(0.002)
            out += self.nose.read()
        self.received += len(out)
        return out

    def close(self):
        self.nose.close()


def test_full_trial_through_serial_drivers_over_pty():
    seed = 0
    arm_model = ArmModel.default()
    world = SimWorld(load_scenario("default"), seed, arm_model=arm_model)
    lock = threading.RLock()
    produced = [0]
    pending = []

    def source():  # the board's sample feed (called in its thread, under the world lock)
        out = pending[:]
        pending.clear()
        return out

    # the sweep's path does not depend on the readings until its return, so the serial and the
    # direct trial can be compared action by action (the estimator still runs on every step)
    spec = TrialSpec(algo="sweep", sensor="mox", seed=seed)
    fe = Frontend(frontend_config("mox"))
    with simulated_hardware(
        arm=world.arm, sample_source=source, transport="pty", world_lock=lock
    ) as hw:
        arm = SerialArm(
            hw.arm_url, hw.calibration, SerialArmConfig(timeout_s=0.1), clock=world.clock.now
        )
        nose = _SyncedNose(SerialNose(hw.nose_url, clock=world.clock.now), produced)
        try:
            from oio_slam.estimation import make_estimator
            from oio_slam.trial import estimator_config

            out = run_trial(
                arm=arm,
                nose=nose,
                clock=_LockedClock(world, lock, pending, produced),
                arm_model=arm_model,
                observe=lambda s: fe.feed_many(s) + fe.flush(),
                policy=make_policy(spec, arm_model, fe.config.rssi),
                estimator=make_estimator("isam2", estimator_config(arm_model, fe.config.rssi)),
                config=LoopConfig(),
                rng=np.random.default_rng(0),
                truth=Truth(world.truth.target_m, lambda: world.true_positions()[1:]),
            )
            nose.read()  # the samples of the last action, produced after the loop's last read
            stats = nose.nose.stats
            arm_stats = arm.stats
        finally:
            arm.close()
            nose.close()
    assert out.success, out.reason
    assert stats.crc_errors == 0 and stats.seq_gaps == 0
    assert nose.received == produced[0] > 100
    # the same trial without the byte layer: the serial path changes the numbers only by the
    # wire quantisation (1 mV, 1 us), so the outcome is the same to within one sensing action
    direct = run_sim_trial(spec)
    assert direct["success"]
    assert abs(direct["time_to_localize_s"] - out.time_to_localize_s) <= 1.0
    assert arm_stats is not None
