"""The software emergency stop of ``oio-slam run``: a key on a terminal (a pty as stdin) or a
line on a pipe when asked; torque off, log closed, exit status 1 with a clear message; no
effect when stdin is a pipe and the stop was not asked for."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from oio_slam.errors import ConfigError
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.estop import EStop
from oio_slam.hardware.sim_board import SimBoard
from oio_slam.hardware.sim_servo import SimServoBus
from oio_slam.io import TrialLogReader
from oio_slam.testing.pty import PtyDevice

from .test_run_safety import Stream, goal_writes, torque

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[2]
needs_pty = pytest.mark.skipif(not sys.platform.startswith(("linux", "darwin")), reason="ptys")


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "oio_slam.cli", "run", *args]


@needs_pty
def test_q_on_the_terminal_stops_a_hardware_run_torque_off_and_log_closed(tmp_path):
    sim = SimServoBus.from_calibration(ArmCalibration())
    board = SimBoard(Stream())
    log = tmp_path / "estop.mcap"
    master, slave = os.openpty()
    with PtyDevice(sim, name="arm") as arm_pty, PtyDevice(board, name="nose") as nose_pty:
        proc = subprocess.Popen(
            _cli(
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
            ),
            env=_env(),
            stdin=slave,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        os.close(slave)
        try:
            deadline = time.monotonic() + 90
            while not (torque(sim) == [1] * 5 and board.streaming and goal_writes(sim) >= 3):
                assert proc.poll() is None, proc.communicate()[1]
                assert time.monotonic() < deadline, "the run did not start"
                time.sleep(0.05)
            os.write(master, b"q")
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
            os.close(master)
        assert proc.returncode == 1, err
        assert "emergency stop" in err and "'q' pressed" in err and "torque is off" in err
        assert torque(sim) == [0] * 5
        assert board.commands[-1] == "STOP"
    r = TrialLogReader(log)
    assert r.status.indexed and not r.status.truncated
    assert len(list(r.joint_states())) >= 1


def test_a_line_on_a_pipe_stops_a_simulated_run_when_asked(tmp_path):
    log = tmp_path / "sim.mcap"
    args = ["--algo", "sweep", "--time-limit", "600", "--log", str(log), "--estop", "stdin"]
    proc = subprocess.Popen(
        _cli(*args),
        env=_env(),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 90
        while not log.is_file():  # the trial has started recording
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.05)
        _, err = proc.communicate("\n", timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    assert "emergency stop (a line received on stdin" in err
    assert f"the trial log {log} is closed" in err and "no summary was written" in err
    r = TrialLogReader(log)
    assert r.status.indexed and not r.status.truncated


def test_a_pipe_is_not_watched_unless_asked(tmp_path):
    out = tmp_path / "s.json"
    args = ["--algo", "gradient", "--time-limit", "5", "--json", str(out)]
    proc = subprocess.run(
        _cli(*args), env=_env(), input="q\n", capture_output=True, text=True, timeout=150
    )
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and "emergency stop" not in proc.stderr


@needs_pty
def test_the_watch_restores_the_terminal_and_ignores_other_keys():
    import termios

    master, slave = os.openpty()
    try:
        before = termios.tcgetattr(slave)
        with os.fdopen(os.dup(slave)) as stream:
            stop = EStop("auto", stream).start()
            assert stop.active and "q or space" in stop.hint
            assert termios.tcgetattr(slave) != before  # cbreak while watching
            os.write(master, b"x")
            time.sleep(0.3)
            stop.stop()
            assert stop.triggered is None
            assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)


def test_off_and_unknown_modes():
    assert not EStop("off").start().active
    with pytest.raises(ConfigError, match="--estop"):
        EStop("maybe")  # type: ignore[arg-type]
