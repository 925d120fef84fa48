"""What a hardware run does when it ends badly, through real pyserial against simulated
devices: dry runs never move the arm, close() switches torque off, and Ctrl-C or a lost sensor
board leave the servos limp and the trial log finished and readable."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from oio_slam.cli import main
from oio_slam.hardware import feetech as ft
from oio_slam.hardware.arm import SerialArm, SerialArmConfig
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.sim_board import SimBoard
from oio_slam.hardware.sim_servo import SimServoBus
from oio_slam.io import TrialLogReader
from oio_slam.testing import protocol_oiosim
from oio_slam.testing.pty import PtyDevice
from oio_slam.types import SensorSample

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[2]
CFG = SerialArmConfig(timeout_s=0.02)
# A run in a new process starts the interpreter, imports GTSAM and Pinocchio and loads the
# URDF's collision meshes before it moves the arm: a few seconds on an idle machine, minutes on
# a loaded 2-core runner (measured: over 90 s). Only this wait is long; what the run does once
# it is moving is checked as before.
START_DEADLINE_S = 300.0
SUBPROCESS_TIMEOUT_S = START_DEADLINE_S + 120.0


def goal_writes(sim: SimServoBus) -> int:
    """Instructions that wrote a Goal_Position (address 42), directly or in a block."""
    n = 0
    for p in sim.log:
        if (
            p.code in (ft.Instruction.WRITE, ft.Instruction.REG_WRITE)
            and p.params[0] <= 42 < p.params[0] + len(p.params) - 1
        ):
            n += 1
        if p.code == ft.Instruction.SYNC_WRITE and p.params[0] <= 42 < p.params[0] + p.params[1]:
            n += 1
    return n


def torque(sim: SimServoBus) -> list[int]:
    return [s.get("Torque_Enable") for s in sim.servos.values()]


def wait_until_moving(proc: subprocess.Popen, sim: SimServoBus, board: SimBoard) -> None:
    """Until the run in proc is moving the arm: torque on, the board started, a few goals
    sent (AssertionError with its stderr if it ends first or does not start in time)."""
    deadline = time.monotonic() + START_DEADLINE_S
    while not (torque(sim) == [1] * 5 and board.streaming and goal_writes(sim) >= 3):
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, "the run did not start"
        time.sleep(0.05)


class Stream:
    """A board sample source: MOX at 20 Hz in real time (clean air)."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.next = 0.0
        self.lock = threading.Lock()

    def __call__(self) -> list[SensorSample]:
        out = []
        with self.lock:
            now = time.monotonic() - self.t0
            while self.next <= now:
                out.append(SensorSample(self.next, 0, "mox", 2.4, 24.0, 45.0))
                self.next += 0.05
        return out


def test_dry_run_arm_never_enables_torque_nor_sends_goals(serve):
    cal = ArmCalibration()
    sim = SimServoBus.from_calibration(cal)
    arm = SerialArm(serve(sim), cal, SerialArmConfig(timeout_s=0.02, dry_run=True))
    try:
        q = arm.read().q_rad
        arm.command(q + 0.1)
        arm.set_torque(True)
        arm.command(q - 0.1)
        arm.bus.ping(1)  # barrier
        assert arm.stats.dry_run_commands == 2 and arm.stats.commands == 0
        assert goal_writes(sim) == 0 and torque(sim) == [0] * 5
    finally:
        arm.close()


def test_close_switches_torque_off(serve):
    cal = ArmCalibration()
    sim = SimServoBus.from_calibration(cal)
    arm = SerialArm(serve(sim), cal, CFG)
    arm.bus.ping(1)
    assert torque(sim) == [1] * 5
    arm.close()
    assert torque(sim) == [0] * 5 and arm.stats.torque_off_on_close == 1
    keep = SerialArm(serve(sim), cal, SerialArmConfig(timeout_s=0.02, torque_off_on_close=False))
    keep.bus.ping(1)  # barrier: the torque-on SYNC_WRITE has no reply
    keep.close()
    assert torque(sim) == [1] * 5


def test_close_on_a_lost_port_does_not_raise(serve):
    cal = ArmCalibration()
    sim = SimServoBus.from_calibration(cal)
    arm = SerialArm(serve(sim), cal, CFG)
    sim.disappear()
    arm.close()  # logged, not raised: the servos cannot be reached
    assert arm.stats.torque_off_on_close == 0


def test_run_dry_run_reads_and_logs_only(tmp_path):
    sim = SimServoBus.from_calibration(ArmCalibration())
    board = SimBoard(Stream())
    arm_url = protocol_oiosim.register("dryarm", sim)
    nose_url = protocol_oiosim.register("drynose", board)
    try:
        log = tmp_path / "dry.mcap"
        rc = main(
            [
                "run",
                "--arm",
                arm_url,
                "--nose",
                nose_url,
                "--dry-run",
                "--time-limit",
                "2",
                "--algo",
                "gradient",
                "--log",
                str(log),
            ]
        )
    finally:
        protocol_oiosim.unregister("dryarm")
        protocol_oiosim.unregister("drynose")
    assert rc == 0
    assert goal_writes(sim) == 0 and torque(sim) == [0] * 5
    r = TrialLogReader(log)
    assert r.status.indexed and len(list(r.joint_states())) >= 1 and r.raw("board")


def test_lost_sensor_board_ends_the_run_limp_with_the_log_readable(tmp_path):
    sim = SimServoBus.from_calibration(ArmCalibration())
    board = SimBoard(Stream())
    arm_url = protocol_oiosim.register("lostarm", sim)
    nose_url = protocol_oiosim.register("lostnose", board)
    timer = threading.Timer(1.5, board.disappear)
    timer.start()
    try:
        log = tmp_path / "lost.mcap"
        summary = tmp_path / "lost.json"
        rc = main(
            [
                "run",
                "--arm",
                arm_url,
                "--nose",
                nose_url,
                "--time-limit",
                "60",
                "--algo",
                "gradient",
                "--log",
                str(log),
                "--json",
                str(summary),
            ]
        )
    finally:
        timer.cancel()
        protocol_oiosim.unregister("lostarm")
        protocol_oiosim.unregister("lostnose")
    # the loop ends the trial early and says why in the summary
    assert rc == 0
    assert "PortLostError: sensor board port" in json.loads(summary.read_text())["reason"]
    assert torque(sim) == [0] * 5
    r = TrialLogReader(log)
    assert r.status.indexed and not r.status.truncated
    assert any(x.data.startswith(b"$OIO,H,") for x in r.raw("board"))


@pytest.mark.skipif(not sys.platform.startswith(("linux", "darwin")), reason="needs ptys")
@pytest.mark.timeout(SUBPROCESS_TIMEOUT_S)
def test_ctrl_c_over_ptys_torque_off_and_log_finished(tmp_path):
    sim = SimServoBus.from_calibration(ArmCalibration())
    board = SimBoard(Stream())
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    log = tmp_path / "ctrl-c.mcap"
    with PtyDevice(sim, name="arm") as arm_pty, PtyDevice(board, name="nose") as nose_pty:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "oio_slam.cli",
                "run",
                "--arm",
                f"serial://{arm_pty.path}",
                "--nose",
                f"serial://{nose_pty.path}",
                "--time-limit",
                "60",
                "--algo",
                "gradient",
                "--log",
                str(log),
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            wait_until_moving(proc, sim, board)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 130, err
        assert "interrupted" in err
        # the run's last bytes (torque off, STOP) may still be in the ptys: let them arrive
        arm_pty.drain()
        nose_pty.drain()
        assert torque(sim) == [0] * 5
        assert board.commands[-1] == "STOP"
    r = TrialLogReader(log)
    assert r.status.indexed and not r.status.truncated
    assert len(list(r.joint_states())) >= 1
    assert any(x.data.startswith(b"$OIO,MOX,") for x in r.raw("board"))
