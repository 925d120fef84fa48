"""SerialArm: the SO-101 (five STS3215 servos, ids 1-5) as an oio_slam.devices.Arm.

read(): one SYNC_READ of Present_Position for all joints -> JointState (q_rad and raw ticks).
command(q): one SYNC_WRITE of Acceleration, Goal_Position, Goal_Time, Goal_Velocity (addresses
41..47) so every joint gets its target with speed and acceleration limits in one frame.

Faults and what the arm does:
- corrupt/partial/garbage replies and timeouts: retried by the bus, counted; a read that still
  fails raises DeviceTimeoutError (the servos keep holding their last goal meanwhile).
- port lost (USB unplugged): counted, logged; reopened every ``reconnect_interval_s`` for up
  to ``reconnect_timeout_s`` (then PortLostError). After a reconnect the arm first holds
  (goal = present) and restores torque, so a stale goal never moves it.
- servo error bits in ``fatal_status_mask`` (default overheat, overcurrent, overload): the arm
  is made safe (``fault_action``: torque off, or hold) and marked faulted; read() keeps
  working, command() raises ServoError until clear_fault(). Other bits are counted and logged.

Speed/acceleration units follow the vendor memory table (not verified on hardware):
Goal_Velocity in ticks/s, Acceleration in units of 100 ticks/s^2 (0 = no limit, max 254).
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from oio_slam.errors import (
    ConfigError,
    DeviceError,
    DeviceTimeoutError,
    KinematicsError,
    ProtocolError,
)
from oio_slam.hardware import feetech as ft
from oio_slam.hardware.bus import FeetechBus, PortLostError, ServoError
from oio_slam.hardware.calibration import RAD_PER_TICK, ArmCalibration
from oio_slam.hardware.health import ServoHealth, check_servos
from oio_slam.hardware.transport import open_port
from oio_slam.types import JointState

logger = logging.getLogger(__name__)

_GOAL_BLOCK_ADDR = 41  # Acceleration(1) Goal_Position(2) Goal_Time(2) Goal_Velocity(2)
_GOAL_BLOCK_LEN = 7
_FATAL = ft.StatusBit.OVERHEAT | ft.StatusBit.OVERCURRENT | ft.StatusBit.OVERLOAD


@dataclass(frozen=True, slots=True, kw_only=True)
class SerialArmConfig:
    """Bus and safety settings of SerialArm.

    max_speed_rad_s / max_accel_rad_s2: per-joint limits sent with every goal (the paper:
    10 deg/s, 700 deg/s^2). check_calibration: compare the servos' EEPROM Homing_Offset with
    the calibration at start-up (ConfigError on mismatch unless write_calibration).
    expected_model: the model number every servo must report (None accepts any); the start-up
    check also refuses a supply voltage outside a servo's own EEPROM limits, a temperature
    above its limit and set error bits, before torque is enabled.
    dry_run: never enable torque and never send a goal (command() only counts and logs);
    read() works as usual, so a trial runs, reads and logs with the arm limp.
    torque_off_on_close: close() switches torque off (best effort: a lost port cannot be
    reached); it runs on Ctrl-C and on any error that ends a run. False leaves the servos
    holding their last goal.
    """

    baudrate: int = ft.DEFAULT_BAUDRATE
    timeout_s: float = 0.05
    retries: int = 2
    max_speed_rad_s: float = math.radians(10.0)
    max_accel_rad_s2: float = math.radians(700.0)
    torque_on_start: bool = True
    check_calibration: bool = True
    write_calibration: bool = False
    reconnect_timeout_s: float = 5.0
    reconnect_interval_s: float = 0.2
    fatal_status_mask: int = int(_FATAL)
    fault_action: Literal["torque_off", "hold"] = "torque_off"
    expected_model: int | None = ft.STS3215_MODEL
    dry_run: bool = False
    torque_off_on_close: bool = True

    def __post_init__(self) -> None:
        if self.baudrate <= 0:
            raise ConfigError(f"baudrate must be > 0, got {self.baudrate}")
        if not self.timeout_s > 0:
            raise ConfigError(f"timeout_s must be > 0, got {self.timeout_s}")
        if self.retries < 0:
            raise ConfigError(f"retries must be >= 0, got {self.retries}")
        if not (self.max_speed_rad_s > 0 and math.isfinite(self.max_speed_rad_s)):
            raise ConfigError("max_speed_rad_s must be positive and finite")
        if not (self.max_accel_rad_s2 >= 0 and math.isfinite(self.max_accel_rad_s2)):
            raise ConfigError("max_accel_rad_s2 must be >= 0 and finite (0 = no limit)")
        if self.reconnect_timeout_s < 0 or not self.reconnect_interval_s > 0:
            raise ConfigError("reconnect_timeout_s must be >= 0 and reconnect_interval_s > 0")
        if self.fault_action not in ("torque_off", "hold"):
            raise ConfigError(
                f"fault_action must be 'torque_off' or 'hold', got {self.fault_action!r}"
            )

    @property
    def speed_ticks_s(self) -> int:
        return max(1, min(32767, round(self.max_speed_rad_s / RAD_PER_TICK)))

    @property
    def accel_units(self) -> int:
        if self.max_accel_rad_s2 == 0:
            return 0
        return max(1, min(254, round(self.max_accel_rad_s2 / RAD_PER_TICK / 100.0)))


@dataclass(slots=True)
class ArmStats:
    """SerialArm counters (mutable; the bus's own counters are in ``bus``)."""

    reads: int = 0
    read_failures: int = 0
    commands: int = 0
    clipped_commands: int = 0
    port_losses: int = 0
    reconnects: int = 0
    servo_error_reports: int = 0
    faults: int = 0
    safe_actions: int = 0
    dry_run_commands: int = 0
    torque_off_on_close: int = 0
    last_status: dict[int, int] = field(default_factory=dict)


class SerialArm:
    """An oio_slam.devices.Arm on a Feetech bus.

    url: e.g. ``serial:///dev/ttyACM0``, a device path, ``oiosim://NAME``.
    clock: trial time [s] (e.g. a Clock's ``now``); default time.monotonic() since start.
    """

    def __init__(
        self,
        url: str,
        calibration: ArmCalibration | None = None,
        config: SerialArmConfig | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.url = url
        self.calibration = calibration or ArmCalibration()
        self.config = config or SerialArmConfig()
        self.joint_names: tuple[str, ...] = self.calibration.joint_names
        self.ids = self.calibration.ids
        t0 = time.monotonic()
        self._clock = clock or (lambda: time.monotonic() - t0)
        self.stats = ArmStats()
        self.faulted = False
        self._torque_on = False
        self._closed = False
        self._last: JointState | None = None
        self.health: list[ServoHealth] = []
        self._port = open_port(url, baudrate=self.config.baudrate, timeout_s=self.config.timeout_s)
        self.bus = FeetechBus(
            self._port, timeout_s=self.config.timeout_s, retries=self.config.retries
        )
        try:
            self._start()
        except Exception:
            self._port.close()
            raise

    # -- start-up -----------------------------------------------------------------------------

    def _start(self) -> None:
        missing = []
        for servo_id in self.ids:
            try:
                self.bus.ping(servo_id)
            except DeviceTimeoutError:
                missing.append(servo_id)
        if missing:
            raise DeviceError(
                f"servos {missing} on {self.url} did not answer a PING: check power, wiring and "
                "ids (`oio-slam hw scan --port URL` lists what is on the bus)"
            )
        self.health = check_servos(
            self.bus, self.ids, expected_model=self.config.expected_model, where=self.url
        )
        if self.config.check_calibration or self.config.write_calibration:
            self._check_calibration()
        if self.config.torque_on_start and not self.config.dry_run:
            self.set_torque(True)
        elif self.config.dry_run:
            logger.info("dry run: torque stays off on %s, goals are not sent", self.url)

    def _check_calibration(self) -> None:
        for joint, cal in zip(self.joint_names, self.calibration.joints, strict=True):
            offset = self.bus.read_register(cal.servo_id, "Homing_Offset")
            if offset == cal.homing_offset:
                continue
            if not self.config.write_calibration:
                raise ConfigError(
                    f"joint {joint} (servo {cal.servo_id}) has Homing_Offset {offset} in its "
                    f"EEPROM but the calibration says {cal.homing_offset}: pass the calibration "
                    "this arm was calibrated with (LeRobot JSON), or allow write_calibration"
                )
            self._write_calibration_one(cal)

    def _write_calibration_one(self, cal) -> None:
        logger.info("writing calibration to servo %d", cal.servo_id)
        self.bus.write_register(cal.servo_id, "Torque_Enable", 0)
        self.bus.write_register(cal.servo_id, "Lock", 0)
        self.bus.write_register(cal.servo_id, "Homing_Offset", cal.homing_offset)
        self.bus.write_register(cal.servo_id, "Min_Position_Limit", cal.range_min)
        self.bus.write_register(cal.servo_id, "Max_Position_Limit", cal.range_max)
        self.bus.write_register(cal.servo_id, "Lock", 1)

    # -- Arm protocol -------------------------------------------------------------------------

    def read(self) -> JointState:
        """One SYNC_READ of Present_Position -> JointState(t_s, q_rad (N,), ticks (N,) int)."""
        self._check_open()
        return self._with_port(self._read_once)

    def command(self, q_target_rad: np.ndarray) -> None:
        """Send (N,) joint targets [rad], clipped to the calibrated ranges; a target of the
        wrong shape or with NaN/inf raises KinematicsError."""
        self._check_open()
        q = np.asarray(q_target_rad, dtype=np.float64)
        if q.shape != (len(self.ids),) or not np.all(np.isfinite(q)):
            raise KinematicsError(
                f"command needs {len(self.ids)} finite joint angles [rad] as a "
                f"({len(self.ids)},) vector, got {q!r}"
            )
        if self.faulted:
            bits = {i: b for i, b in self.stats.last_status.items() if b}
            raise ServoError(
                next(iter(bits), -1),
                next(iter(bits.values()), 0),
                f"arm is faulted (status {bits}): it was made safe ({self.config.fault_action}); "
                "let the servos cool / remove the load, then call clear_fault()",
            )
        if self.config.dry_run:
            self.stats.dry_run_commands += 1
            logger.debug("dry run: goal %s not sent", q)
            return
        ticks = np.rint(self.calibration.rad_to_ticks(q))
        clipped = np.clip(ticks, self.calibration.range_min, self.calibration.range_max)
        if np.any(clipped != ticks):
            self.stats.clipped_commands += 1
            logger.debug("command clipped to calibrated range: %s -> %s", ticks, clipped)
        self._with_port(lambda: self._write_goals(clipped.astype(np.int64)))
        self.stats.commands += 1

    def close(self) -> None:
        """Torque off (unless ``torque_off_on_close`` is False or torque was never on), then
        close the port. Never raises."""
        if self._closed:
            return
        self._closed = True
        if self.config.torque_off_on_close and self._torque_on:
            try:
                self._sync_write_byte("Torque_Enable", 0)
                self._sync_write_byte("Lock", 0)
                self.bus.ping(self.ids[0])  # the SYNC_WRITEs have no reply: wait for the bus
                self._torque_on = False
                self.stats.torque_off_on_close += 1
                logger.info("arm %s: torque off", self.url)
            except DeviceError as e:
                logger.error(
                    "arm %s: could not switch torque off on close (%s): the servos "
                    "hold their last goal until powered off",
                    self.url,
                    e,
                )
        try:
            self._port.close()
        except Exception as e:  # noqa: BLE001 - closing a lost port must not raise
            logger.debug("closing %s: %s", self.url, e)

    # -- extra API ----------------------------------------------------------------------------

    def set_torque(self, on: bool) -> None:
        """Torque on (after holding: goal = present) or off, for every joint. In a dry run
        torque stays off."""
        self._check_open()
        if on and self.config.dry_run:
            logger.info("dry run: torque stays off")
            return
        self._with_port(lambda: self._set_torque(on))

    def hold(self) -> None:
        """Set every goal to the present position."""
        self._check_open()
        self._with_port(self._hold)

    def clear_fault(self) -> None:
        """Leave the faulted state: hold, and torque back on if it was on before the fault."""
        self.faulted = False
        self.stats.last_status.clear()
        self.hold()
        if self._torque_on:
            self._with_port(lambda: self._sync_write_byte("Torque_Enable", 1))

    @property
    def last_state(self) -> JointState | None:
        return self._last

    def __enter__(self) -> SerialArm:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise DeviceError("the arm was closed; create a new SerialArm")

    def _read_ticks(self) -> np.ndarray:
        replies = self.bus.sync_read(56, 2, self.ids)
        ticks = np.array(
            [
                ft.decode_sign_magnitude(int.from_bytes(replies[i].data, "little"), 15)
                for i in self.ids
            ],
            dtype=np.int64,
        )
        self._check_status({i: replies[i].error for i in self.ids})
        return ticks

    def _read_once(self) -> JointState:
        t_before = self._clock()
        try:
            ticks = self._read_ticks()
        except (DeviceTimeoutError, ProtocolError):
            self.stats.read_failures += 1
            raise
        t_after = self._clock()
        self.stats.reads += 1
        state = JointState(
            t_s=0.5 * (t_before + t_after), q_rad=self.calibration.ticks_to_rad(ticks), ticks=ticks
        )
        self._last = state
        return state

    def _check_status(self, bits_by_id: dict[int, int]) -> None:
        reported = {i: b for i, b in bits_by_id.items() if b}
        for i, b in bits_by_id.items():
            self.stats.last_status[i] = b
        if not reported:
            return
        self.stats.servo_error_reports += 1
        fatal = {i: b for i, b in reported.items() if b & self.config.fatal_status_mask}
        if fatal and not self.faulted:
            self.faulted = True
            self.stats.faults += 1
            logger.error(
                "servo fault %s: making the arm safe (%s)",
                {i: ft.describe_status(b) for i, b in fatal.items()},
                self.config.fault_action,
            )
            self._make_safe()
        elif not fatal:
            logger.warning(
                "servo status %s", {i: ft.describe_status(b) for i, b in reported.items()}
            )

    def _make_safe(self) -> None:
        self.stats.safe_actions += 1
        try:
            if self.config.fault_action == "torque_off":
                self._sync_write_byte("Torque_Enable", 0)
            else:
                self._hold()
        except DeviceError as e:
            logger.error("could not make the arm safe: %s", e)

    def _sync_write_byte(self, name: str, value: int) -> None:
        self.bus.sync_write_register(name, {i: value for i in self.ids})

    def _goal_block(self, goal: int) -> bytes:
        return (
            bytes((self.config.accel_units,))
            + ft.encode_register(ft.STS3215_TABLE["Goal_Position"], int(goal))
            + b"\x00\x00"
            + ft.encode_register(ft.STS3215_TABLE["Goal_Velocity"], self.config.speed_ticks_s)
        )

    def _write_goals(self, ticks: np.ndarray) -> None:
        self.bus.sync_write(
            _GOAL_BLOCK_ADDR,
            _GOAL_BLOCK_LEN,
            {i: self._goal_block(int(t)) for i, t in zip(self.ids, ticks, strict=True)},
        )

    def _hold(self) -> None:
        self._write_goals(self._read_ticks())

    def _set_torque(self, on: bool) -> None:
        if on:
            self._hold()
        self._sync_write_byte("Torque_Enable", 1 if on else 0)
        self._sync_write_byte("Lock", 1 if on else 0)
        self._torque_on = on

    def _with_port(self, fn):
        try:
            return fn()
        except PortLostError as e:
            self.stats.port_losses += 1
            logger.error("arm port %s lost: %s; reconnecting", self.url, e)
            self._reconnect()
            return fn()

    def _reconnect(self) -> None:
        deadline = time.monotonic() + self.config.reconnect_timeout_s
        last_error: Exception | None = None
        while True:
            with contextlib.suppress(Exception):
                self._port.close()
            try:
                self._port = open_port(
                    self.url, baudrate=self.config.baudrate, timeout_s=self.config.timeout_s
                )
                self.bus.port = self._port
                # hold first so a stale goal cannot move the arm, then restore torque
                self._hold()
                if self._torque_on and not self.faulted:
                    self._sync_write_byte("Torque_Enable", 1)
                self.stats.reconnects += 1
                logger.warning("arm port %s reconnected", self.url)
                return
            except DeviceError as e:
                last_error = e
            if time.monotonic() >= deadline:
                raise PortLostError(
                    f"arm port {self.url} is gone and did not come back within "
                    f"{self.config.reconnect_timeout_s} s ({last_error}); replug it and restart"
                ) from last_error
            time.sleep(self.config.reconnect_interval_s)
