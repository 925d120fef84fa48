"""SimServoBus: a chain of simulated STS3215 servos that answers real Feetech bytes.

Each servo has a 256-byte control table (model 777, id, limits, Homing_Offset, torque, goal,
present, ...). Semantics modelled:
- Present_Position = (Actual_Position - Homing_Offset) mod 4096 (sign-magnitude offset, bit 11).
- Goal_Position = Present_Position at power-up; EEPROM (addresses < 40) writable only with
  Lock = 0 (other EEPROM writes are ignored, still acknowledged).
- Actual position either from ``joint_source()`` ((N,) actual ticks, servo order), with goals
  pushed to ``goal_sink((N,) actual goal ticks)`` (torque-off servos send their actual
  position), or from a built-in model: with torque on, each servo moves toward its goal at
  Goal_Velocity ticks/s (default 3000 when 0); acceleration is not modelled.
EEPROM identity and limits (the start-up check reads them): model number (777), firmware
3.10, Max_Temperature_Limit 70 C, Min/Max_Voltage_Limit 4.0/14.0 V; these are the simulator's
defaults, a real servo's values are what ``oio-slam hw health`` prints. Feedback: supply
voltage ``supply_v`` (default 12 V), temperature, load and current (set them per servo with
``SimServo.set``).
Fault knobs (``faults``): drop / corrupt checksum / prepend garbage / truncate the next N
replies or with a probability (injected Generator), error bits per servo, ``echo`` (every
request is read back before its reply, as on a half-duplex adapter with echo),
``stale_next`` (a reply of another id and length goes first), and disappear()/reappear() for
a port that vanishes. Misconfiguration: ``model`` / ``supply_v`` / ``SimServo.set`` (e.g.
``set("Max_Voltage_Limit", 80)`` for a servo rated up to 8 V).
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.hardware import feetech as ft
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.sim_device import SimDeviceBase

logger = logging.getLogger(__name__)

_T = ft.STS3215_TABLE
_DEFAULT_SPEED = 3000.0  # ticks/s when Goal_Velocity is 0


@dataclass(slots=True)
class ServoFaults:
    """Mutable fault knobs. ``*_next`` count down per reply frame; ``p_*`` draw from rng."""

    drop_next: int = 0
    corrupt_next: int = 0
    garbage_next: int = 0
    partial_next: int = 0
    p_drop: float = 0.0
    p_corrupt: float = 0.0
    p_garbage: float = 0.0
    error_bits: dict[int, int] = field(default_factory=dict)
    echo: bool = False
    stale_next: int = 0


class SimServo:
    """One STS3215's control table and position state (no bytes)."""

    def __init__(
        self,
        servo_id: int,
        *,
        homing_offset: int = 0,
        range_min: int = 0,
        range_max: int = 4095,
        actual_ticks: float = 2048.0,
        model: int = ft.STS3215_MODEL,
        supply_v: float = 12.0,
    ) -> None:
        self.table = bytearray(256)
        self.set("Model_Number", model)
        self.set("Firmware_Major_Version", 3)
        self.set("Firmware_Minor_Version", 10)
        self.set("Max_Temperature_Limit", 70)
        self.set("Max_Voltage_Limit", 140)
        self.set("Min_Voltage_Limit", 40)
        self.set("ID", servo_id)
        self.set("Response_Status_Level", 1)
        self.set("Min_Position_Limit", range_min)
        self.set("Max_Position_Limit", range_max)
        self.set("Max_Torque_Limit", 1000)
        self.set("Homing_Offset", homing_offset)
        self.set("Torque_Limit", 1000)
        self.set("Present_Voltage", int(round(supply_v * 10)))
        self.set("Present_Temperature", 30)
        self.actual = float(actual_ticks)
        self.velocity = 0.0
        self.power_up()

    @property
    def servo_id(self) -> int:
        return self.table[5]

    def set(self, name: str, value: int) -> None:
        """Set a register directly (EEPROM included, no Lock): the test's hand on the servo."""
        reg = _T[name]
        self.table[reg.address : reg.address + reg.size] = ft.encode_register(reg, value)

    def get(self, name: str) -> int:
        reg = _T[name]
        return ft.decode_register(reg, bytes(self.table[reg.address : reg.address + reg.size]))

    @property
    def homing_offset(self) -> int:
        return self.get("Homing_Offset")

    def present(self) -> int:
        # round half up (plus a hair): world angles on a half-tick grid must not flicker
        return int(math.floor(self.actual - self.homing_offset + 0.5 + 1e-9)) % ft.TICKS_PER_REV

    def goal_actual(self) -> float:
        """Goal in actual (offset-free) ticks, unwrapped near the present actual position."""
        goal = self.get("Goal_Position") + self.homing_offset
        return float(goal)

    def power_up(self) -> None:
        self.set("Torque_Enable", 0)
        self.set("Goal_Position", self.present())

    def refresh(self, status_bits: int) -> None:
        self.set("Present_Position", self.present())
        v = int(round(self.velocity))
        self.set("Present_Velocity", max(-32767, min(32767, v)))
        self.table[_T["Status"].address] = status_bits & 0xFF
        self.table[_T["Moving"].address] = 1 if abs(self.velocity) > 0.5 else 0

    def write(self, address: int, data: bytes) -> bool:
        """Apply a WRITE; returns True when the goal or torque changed."""
        end = address + len(data)
        if address < 40 and self.get("Lock") != 0:
            logger.debug("servo %d: EEPROM write at %d ignored (Lock=1)", self.servo_id, address)
            data = data[max(0, 40 - address) :]
            address = max(address, 40)
            if not data:
                return False
        if end > 256:
            return False
        before = bytes(self.table[40:48])
        self.table[address:end] = data
        return bytes(self.table[40:48]) != before


class SimServoBus(SimDeviceBase):
    """Simulated servos behind one half-duplex bus, speaking Feetech bytes (a ByteDevice).

    ids: servo ids in joint order. joint_source / goal_sink: the world's side (see module doc).
    clock: seconds for the built-in motion model. rng: for probabilistic faults.
    """

    def __init__(
        self,
        ids: tuple[int, ...] = (1, 2, 3, 4, 5),
        *,
        joint_source: Callable[[], np.ndarray] | None = None,
        goal_sink: Callable[[np.ndarray], None] | None = None,
        homing_offsets: tuple[int, ...] | None = None,
        ranges: tuple[tuple[int, int], ...] | None = None,
        clock: Callable[[], float] = time.monotonic,
        rng: np.random.Generator | None = None,
        model: int = ft.STS3215_MODEL,
        supply_v: float = 12.0,
    ) -> None:
        super().__init__()
        if len(set(ids)) != len(ids) or not ids:
            raise ConfigError(f"servo ids must be distinct and non-empty, got {ids}")
        offsets = homing_offsets or (0,) * len(ids)
        rngs = ranges or ((0, 4095),) * len(ids)
        if len(offsets) != len(ids) or len(rngs) != len(ids):
            raise ConfigError("homing_offsets and ranges need one entry per servo id")
        self.ids = tuple(ids)
        self.joint_source = joint_source
        self.goal_sink = goal_sink
        self.clock = clock
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.faults = ServoFaults()
        start = self._source_ticks()
        self.servos: dict[int, SimServo] = {
            i: SimServo(
                i,
                homing_offset=off,
                range_min=lo,
                range_max=hi,
                actual_ticks=(start[k] if start is not None else off + 0.5 * (lo + hi)),
                model=model,
                supply_v=supply_v,
            )
            for k, (i, off, (lo, hi)) in enumerate(zip(self.ids, offsets, rngs, strict=True))
        }
        self._parser = ft.PacketParser()
        self._reg_buffer: dict[int, tuple[int, bytes]] = {}
        self._t_last = clock()
        self.n_instructions = 0
        self.n_replies = 0
        self.n_faults_injected = 0
        self.log: list[ft.Packet] = []  # every instruction received, for tests

    @classmethod
    def from_calibration(cls, calibration: ArmCalibration, **kwargs) -> SimServoBus:
        """Servos whose EEPROM already holds ``calibration`` (offsets and ranges)."""
        return cls(
            calibration.ids,
            homing_offsets=tuple(j.homing_offset for j in calibration.joints),
            ranges=tuple((j.range_min, j.range_max) for j in calibration.joints),
            **kwargs,
        )

    # -- ByteDevice ---------------------------------------------------------------------------

    def receive(self, data: bytes) -> bytes:
        with self.lock:
            if not self.present:
                return b""
            out = bytearray()
            for pkt in self._parser.feed(data):
                self.n_instructions += 1
                self.log.append(pkt)
                self._update_motion()
                if self.faults.echo:
                    out += ft.encode(pkt)
                for frame in self._handle(pkt):
                    if self.faults.stale_next > 0 and pkt.servo_id != ft.BROADCAST_ID:
                        self.faults.stale_next -= 1
                        self.n_faults_injected += 1
                        out += ft.status((pkt.servo_id + 1) % ft.MAX_SERVO_ID, 0, b"\x00" * 3)
                    out += self._apply_faults(frame)
            return bytes(out)

    def poll(self) -> bytes:
        # servos never talk unasked; motion is advanced when an instruction arrives, so the
        # world's joint_source is not called from the transport's idle loop
        return b""

    def on_replug(self) -> None:
        self._parser.reset()
        for s in self.servos.values():
            s.power_up()

    # -- world side ---------------------------------------------------------------------------

    def _source_ticks(self) -> np.ndarray | None:
        if self.joint_source is None:
            return None
        ticks = np.asarray(self.joint_source(), dtype=np.float64)
        if ticks.shape != (len(self.ids),):
            raise ConfigError(
                f"joint_source must return ({len(self.ids)},) ticks, got {ticks.shape}"
            )
        return ticks

    def _update_motion(self) -> None:
        now = self.clock()
        dt = max(0.0, now - self._t_last)
        self._t_last = now
        src = self._source_ticks()
        for k, i in enumerate(self.ids):
            s = self.servos[i]
            if src is not None:
                s.velocity = (src[k] - s.actual) / dt if dt > 0 else 0.0
                s.actual = float(src[k])
                continue
            if not s.get("Torque_Enable"):
                s.velocity = 0.0
                continue
            speed = abs(s.get("Goal_Velocity")) or _DEFAULT_SPEED
            err = s.goal_actual() - s.actual
            step = max(-speed * dt, min(speed * dt, err))
            s.actual += step
            s.velocity = step / dt if dt > 0 else 0.0

    def _push_goals(self) -> None:
        if self.goal_sink is None:
            return
        goals = np.array(
            [
                s.goal_actual() if s.get("Torque_Enable") else s.actual
                for s in (self.servos[i] for i in self.ids)
            ],
            dtype=np.float64,
        )
        self.goal_sink(goals)

    def set_supply_voltage(self, volts: float) -> None:
        """The bus supply every servo measures (Present_Voltage) [V]."""
        with self.lock:
            for s in self.servos.values():
                s.set("Present_Voltage", int(round(volts * 10)))

    def set_actual(self, ticks: np.ndarray) -> None:
        """Move the built-in servos' actual positions (e.g. by hand, torque off)."""
        with self.lock:
            for k, i in enumerate(self.ids):
                self.servos[i].actual = float(ticks[k])

    # -- instructions -------------------------------------------------------------------------

    def _status(self, servo_id: int, data: bytes = b"") -> bytes:
        bits = self.faults.error_bits.get(servo_id, 0)
        return ft.status(servo_id, bits, data)

    def _handle(self, pkt: ft.Packet) -> list[bytes]:
        I = ft.Instruction  # noqa: E741 - short local alias
        sid, p = pkt.servo_id, pkt.params
        targets = (
            list(self.servos) if sid == ft.BROADCAST_ID else ([sid] if sid in self.servos else [])
        )
        replies: list[bytes] = []
        code = pkt.code
        if code == I.PING:
            return [self._status(i) for i in targets]
        if code == I.READ and len(p) == 2:
            addr, n = p
            for i in targets[:1] if sid != ft.BROADCAST_ID else []:
                s = self.servos[i]
                s.refresh(self.faults.error_bits.get(i, 0))
                replies.append(self._status(i, bytes(s.table[addr : addr + n])))
            return replies
        if code in (I.WRITE, I.REG_WRITE) and len(p) >= 2:
            changed = False
            for i in targets:
                if code == I.WRITE:
                    changed |= self.servos[i].write(p[0], p[1:])
                else:
                    self._reg_buffer[i] = (p[0], p[1:])
            if changed:
                self._push_goals()
            if sid != ft.BROADCAST_ID and targets and self.servos[sid].get("Response_Status_Level"):
                replies.append(self._status(sid))
            return replies
        if code == I.ACTION:
            changed = False
            for i in targets:
                if i in self._reg_buffer:
                    changed |= self.servos[i].write(*self._reg_buffer.pop(i))
            if changed:
                self._push_goals()
            return [] if sid == ft.BROADCAST_ID else [self._status(i) for i in targets]
        if code in (I.RESET, I.RECOVERY):
            return [] if sid == ft.BROADCAST_ID else [self._status(i) for i in targets]
        if code == I.SYNC_READ and sid == ft.BROADCAST_ID and len(p) >= 3:
            addr, n = p[0], p[1]
            for i in p[2:]:
                if i in self.servos:
                    s = self.servos[i]
                    s.refresh(self.faults.error_bits.get(i, 0))
                    replies.append(self._status(i, bytes(s.table[addr : addr + n])))
            return replies
        if code == I.SYNC_WRITE and sid == ft.BROADCAST_ID and len(p) >= 2:
            addr, n = p[0], p[1]
            body = p[2:]
            changed = False
            for k in range(0, len(body) - n, n + 1):
                i = body[k]
                if i in self.servos:
                    changed |= self.servos[i].write(addr, body[k + 1 : k + 1 + n])
            if changed:
                self._push_goals()
            return []
        logger.debug("sim servo bus ignores %s", pkt)
        return []

    def _apply_faults(self, frame: bytes) -> bytes:
        f = self.faults
        self.n_replies += 1

        if self._fault_hit("drop_next", f.p_drop):
            self.n_faults_injected += 1
            return b""
        if self._fault_hit("corrupt_next", f.p_corrupt):
            self.n_faults_injected += 1
            frame = frame[:-1] + bytes(((frame[-1] ^ 0x5A) & 0xFF,))
        if self._fault_hit("garbage_next", f.p_garbage):
            self.n_faults_injected += 1
            frame = bytes(self.rng.integers(0, 256, size=5, dtype=np.uint8)) + b"\xff" + frame
        if f.partial_next > 0:
            f.partial_next -= 1
            self.n_faults_injected += 1
            frame = frame[: len(frame) // 2]
        return frame


def sim_bus_for_arm(arm, calibration: ArmCalibration, *, world_lock=None, **kwargs) -> SimServoBus:
    """A SimServoBus driven by any oio_slam.devices.Arm (e.g. the simulated arm).

    The servos report the arm's joint angles as ticks through ``calibration`` (their EEPROM holds
    its offsets) and forward goals to ``arm.command`` in radians. world_lock: a lock (e.g.
    threading.RLock) held around every call into ``arm``; hold it too while stepping the world
    when the bus is served from another thread (a pty).
    """
    offsets = np.array([j.homing_offset for j in calibration.joints], dtype=np.float64)
    lock = world_lock if world_lock is not None else contextlib.nullcontext()

    def joint_source() -> np.ndarray:
        with lock:
            q = arm.read().q_rad
        return calibration.rad_to_ticks(q) + offsets

    def goal_sink(goal_actual: np.ndarray) -> None:
        with lock:
            arm.command(calibration.ticks_to_rad(goal_actual - offsets))

    return SimServoBus.from_calibration(
        calibration, joint_source=joint_source, goal_sink=goal_sink, **kwargs
    )
