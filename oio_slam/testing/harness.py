"""simulated_hardware(): both simulated devices for one world, yielding their URLs.

    w = SimWorld(seed=1)
    with simulated_hardware(arm=w.arm, sample_source=w.nose.read) as hw:
        arm = SerialArm(hw.arm_url, hw.calibration, clock=w.clock.now)
        nose = SerialNose(hw.nose_url, clock=w.clock.now)
        ...  # the closed loop, through the real drivers and real pyserial bytes

transport "pty" (POSIX; the real termios/select code paths) or "oiosim" (in-process).
Threads: over a pty, ``arm.read``/``arm.command`` of the wrapped world arm run in the pty
thread (while the caller's thread is blocked in a SerialArm transaction, so not concurrently
with it, but possibly concurrently with the world stepping); over oiosim they run in the
caller's thread. ``sample_source`` always runs in a reader thread (SerialNose's, or the
pty's). Pass ``world_lock`` (a threading.RLock) and hold it while stepping the world: every
call into the world arm and the sample source then takes it.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from typing import Literal

import numpy as np

from oio_slam.devices import Arm
from oio_slam.errors import ConfigError
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.sim_board import SimBoard, SimBoardConfig
from oio_slam.hardware.sim_servo import SimServoBus, sim_bus_for_arm
from oio_slam.testing import protocol_oiosim
from oio_slam.testing.pty import PtyDevice
from oio_slam.types import SensorSample

_names = itertools.count()


@dataclass(frozen=True, slots=True)
class SimHardware:
    """URLs to give SerialArm / SerialNose, and the simulated devices (for fault knobs)."""

    arm_url: str
    nose_url: str
    servo_bus: SimServoBus
    board: SimBoard
    calibration: ArmCalibration


@contextmanager
def simulated_hardware(
    *,
    arm: Arm | None = None,
    joint_source: Callable[[], np.ndarray] | None = None,
    goal_sink: Callable[[np.ndarray], None] | None = None,
    sample_source: Callable[[], list[SensorSample]] | None = None,
    calibration: ArmCalibration | None = None,
    board_config: SimBoardConfig | None = None,
    transport: Literal["pty", "oiosim"] = "pty",
    rng: np.random.Generator | None = None,
    world_lock=None,
) -> Iterator[SimHardware]:
    """Start a SimServoBus (driven by ``arm``, or by joint_source/goal_sink, or its own motion
    model) and a SimBoard (fed by ``sample_source``), reachable through pyserial."""
    cal = calibration or ArmCalibration()
    rng = rng if rng is not None else np.random.default_rng(0)
    if arm is not None:
        bus = sim_bus_for_arm(arm, cal, world_lock=world_lock, rng=rng)
    else:
        bus = SimServoBus.from_calibration(
            cal, joint_source=joint_source, goal_sink=goal_sink, rng=rng
        )
    source = sample_source or (lambda: [])
    if world_lock is not None and sample_source is not None:

        def source() -> list[SensorSample]:
            with world_lock:
                return sample_source()

    board = SimBoard(source, board_config, rng=rng)
    with ExitStack() as stack:
        if transport == "pty":
            arm_url = stack.enter_context(PtyDevice(bus, name="arm")).path
            nose_url = stack.enter_context(PtyDevice(board, name="nose")).path
        elif transport == "oiosim":
            k = next(_names)
            arm_url = protocol_oiosim.register(f"arm{k}", bus)
            nose_url = protocol_oiosim.register(f"nose{k}", board)
            stack.callback(protocol_oiosim.unregister, f"arm{k}")
            stack.callback(protocol_oiosim.unregister, f"nose{k}")
        else:
            raise ConfigError(f"transport must be 'pty' or 'oiosim', got {transport!r}")
        yield SimHardware(arm_url, nose_url, bus, board, cal)
