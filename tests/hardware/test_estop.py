"""The software emergency stop of ``oio-slam run``: a key on a terminal (a pty as stdin) or a
line on a pipe when asked; torque off, log closed, exit status 1 with a clear message; no
effect when stdin is a pipe and the stop was not asked for."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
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

from .test_run_safety import (
    START_DEADLINE_S,
    SUBPROCESS_TIMEOUT_S,
    Stream,
    torque,
    wait_until_moving,
)

pytestmark = pytest.mark.timeout(SUBPROCESS_TIMEOUT_S)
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
            wait_until_moving(proc, sim, board)
            os.write(master, b"q")
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
            os.close(master)
        assert proc.returncode == 1, err
        assert "emergency stop" in err and "'q' pressed" in err and "torque is off" in err
        # the run's last bytes (torque off, STOP) may still be in the ptys: let them arrive
        arm_pty.drain()
        nose_pty.drain()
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
        deadline = time.monotonic() + START_DEADLINE_S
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
        _cli(*args),
        env=_env(),
        input="q\n",
        capture_output=True,
        text=True,
        timeout=START_DEADLINE_S,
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
            _wait_read(slave)  # the watch has read the key (and ignored it, checked below)
            stop.stop()
            assert stop.triggered is None
            assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)


def _wait_read(fd: int, timeout_s: float = 60.0) -> None:
    """Until nothing written to the terminal fd is left unread."""
    import fcntl
    import struct
    import termios

    deadline = time.monotonic() + timeout_s
    while struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0" * 4))[0] > 0:
        assert time.monotonic() < deadline, "the watch did not read the key"
        time.sleep(0.01)


@needs_pty
def test_a_stop_whose_signal_is_lost_still_ends_the_hardware_clock_wait():
    # the stop's SIGINT goes to a handler that does nothing, as when Python handles it in a
    # finaliser and only prints the KeyboardInterrupt: the trial clock's sleep ends anyway
    from oio_slam.app.run import WallClock

    signals = []
    previous = signal.signal(signal.SIGINT, lambda *a: signals.append(a[0]))
    master, slave = os.openpty()
    try:
        with os.fdopen(os.dup(slave)) as stream, EStop("auto", stream) as stop:
            clock = WallClock(stop)
            threading.Timer(0.2, os.write, args=(master, b"q")).start()
            t0 = time.monotonic()
            with pytest.raises(KeyboardInterrupt, match="'q' pressed"):
                clock.sleep_until(clock.now() + 600.0)
            assert time.monotonic() - t0 < 120.0  # the wait ended with the stop, not at 600 s
            assert signals == [signal.SIGINT] and stop.triggered == "'q' pressed"
    finally:
        signal.signal(signal.SIGINT, previous)
        os.close(master)
        os.close(slave)


def test_the_clock_of_a_run_without_a_stop_sleeps_as_before():
    from oio_slam.app.run import WallClock

    for clock in (WallClock(), WallClock(EStop("off"))):
        t = clock.now()
        clock.sleep_until(t + 0.05)
        assert clock.now() >= t + 0.05


def test_off_and_unknown_modes():
    assert not EStop("off").start().active
    with pytest.raises(ConfigError, match="--estop"):
        EStop("maybe")  # type: ignore[arg-type]
