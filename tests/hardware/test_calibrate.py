"""`oio-slam calibrate` on a synthetic rig through the real drivers: the servos (SimServoBus)
follow a slewing arm, the board (SimBoard) streams the simulator's MOX sensor model exposed to
a known log-distance field around the source, so the fit has a truth to recover."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from oio_slam.app import calibrate as cal
from oio_slam.cli import main
from oio_slam.errors import ConfigError
from oio_slam.frontend.rssi import LogDistanceFit
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.sim_board import SimBoard
from oio_slam.hardware.sim_servo import sim_bus_for_arm
from oio_slam.kinematics import ArmModel
from oio_slam.sim.scenario import default_scenario
from oio_slam.sim.sensors import SimNose
from oio_slam.testing import protocol_oiosim
from oio_slam.types import JointState

pytestmark = pytest.mark.timeout(120)

A_TRUE, N_TRUE, D0 = -20.0, 2.0, 0.05


class Rig:
    """Joints slew to their target at 1.5 rad/s; a thread steps the sensors every 50 ms."""

    def __init__(self, source: np.ndarray) -> None:
        self.model = ArmModel.default()
        sc = default_scenario()
        self.q = np.asarray(self.model.home_q_rad, dtype=float).copy()
        self.q[0] = sc.protocol.start_pan_rad
        self.target = self.q.copy()
        self.source = source
        self.lock = threading.RLock()
        self.dt = sc.protocol.dt_s
        n_sensors = len(self.model.positions(self.q)) - 1
        self.nose = SimNose(
            sc.nose, n_sensors, self.dt, np.random.default_rng(3), self.concentration()
        )
        self.pending: list = []
        self.t_last = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.joint_names = self.model.joint_names

    def concentration(self) -> np.ndarray:
        d = np.linalg.norm(self.model.positions(self.q)[1:] - self.source, axis=1)
        return 10.0 ** ((A_TRUE - 10.0 * N_TRUE * np.log10(np.hypot(d, D0))) / 10.0)

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self.t_last = now - self.t_last, now
        self.q = self.q + np.clip(self.target - self.q, -1.5 * dt, 1.5 * dt)

    def _run(self) -> None:
        while not self._stop.wait(self.dt):
            with self.lock:
                self._advance()
                self.nose.advance(self.concentration())
                self.pending.extend(self.nose.read())

    def samples(self) -> list:
        with self.lock:
            out, self.pending = self.pending, []
        return out

    # Arm protocol (what the simulated servos follow)
    def read(self) -> JointState:
        with self.lock:
            self._advance()
            return JointState(t_s=self.t_last, q_rad=self.q.copy())

    def command(self, q_target_rad: np.ndarray) -> None:
        with self.lock:
            self._advance()
            self.target = np.asarray(q_target_rad, dtype=float).copy()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


@pytest.fixture
def rig():
    source = np.array([0.11, -0.27, 0.17])
    r = Rig(source)
    bus = sim_bus_for_arm(r, ArmCalibration(), world_lock=r.lock)
    board = SimBoard(r.samples)
    arm_url = protocol_oiosim.register("calarm", bus)
    nose_url = protocol_oiosim.register("calnose", board)
    r._thread.start()
    yield r, arm_url, nose_url
    r.close()
    protocol_oiosim.unregister("calarm")
    protocol_oiosim.unregister("calnose")


def test_calibrate_recovers_the_path_loss_and_writes_the_toml(rig, tmp_path, capsys):
    r, arm_url, nose_url = rig
    out = tmp_path / "cal.toml"
    rc = main(
        [
            "calibrate",
            "--arm",
            arm_url,
            "--nose",
            nose_url,
            "--source-at",
            ",".join(str(v) for v in r.source),
            "--points",
            "5",
            "--hold-s",
            "2",
            "--max-speed-deg-s",
            "90",
            "--seed",
            "1",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert printed.startswith("A = ") and " +- " in printed and f"wrote {out}" in printed
    text = out.read_text()
    assert text.startswith("# written by oio-slam calibrate --sensor mox --source-at 0.11,-0.27")
    fit = LogDistanceFit.from_toml(text)
    assert fit.n_samples >= 10 and fit.near_field_m == 0.05
    sd_n = math.sqrt(fit.cov[1, 1])
    assert np.all(np.linalg.eigvalsh(fit.cov) > 0)
    assert abs(fit.n - N_TRUE) < max(4 * sd_n, 0.5), (fit.n, sd_n)
    assert fit.to_model().n == fit.n  # usable as the range model


def test_plan_and_point_validation():
    assert cal.parse_point("0.1,-0.2,0.05") == (0.1, -0.2, 0.05)
    for bad in ("0.1,0.2", "a,b,c", "1,2,nan"):
        with pytest.raises(ConfigError, match="X,Y,Z"):
            cal.parse_point(bad)
    with pytest.raises(ConfigError, match="n_points"):
        cal.CalibrationPlan(source_m=(0, 0, 0), n_points=1)
    with pytest.raises(ConfigError, match="distance_range_m"):
        cal.CalibrationPlan(source_m=(0, 0, 0), distance_range_m=(0.5, 0.1))


def test_a_point_the_safety_checks_refuse_is_skipped(caplog):
    """A GuardedArm that refuses every point: the motion neither waits for it nor holds there."""
    model = ArmModel.default()
    clock = {"t": 0.0}

    class Refusing:
        joint_names = model.joint_names
        refusals = 0

        def read(self):
            return JointState(clock["t"], model.home_q_rad.copy(), np.zeros(5, dtype=np.int64))

        def command(self, q):
            self.refusals += 1

    class Quiet:
        def read(self):
            return []

        def feed_many(self, samples):
            return []

        def flush(self):
            return []

    def sleep(dt):
        clock["t"] += max(dt, 1e-3)

    plan = cal.CalibrationPlan(source_m=(0.1, -0.27, 0.15), n_points=3, baseline_s=1.0)
    arm = Refusing()
    cal.collect(
        arm, Quiet(), plan, arm_model=model, frontend=Quiet(), now=lambda: clock["t"], sleep=sleep
    )
    assert arm.refusals == 3
    assert clock["t"] < plan.baseline_s + 1.0  # no max_move_s wait, no hold_s dwell
    assert sum("refused by the safety checks" in r.message for r in caplog.records) == 3
