"""Servo health: identity, feedback and the limits each servo stores in its own EEPROM.

``read_health`` takes two READs per servo: EEPROM 0..15 (firmware version, model number,
Max_Temperature_Limit, Max_ and Min_Voltage_Limit) and feedback 56..70 (position, velocity,
load, voltage, temperature, Status, current). ``ServoHealth.problems`` compares the feedback
with the servo's own limits and its error bits; ``check_servos`` is the start-up gate: it
raises ServoCheckError (one line naming every bad servo) before anything enables torque, e.g.
for a servo rated 4-8 V on a 12 V supply or a servo of another model.

Units on the wire: voltage 0.1 V, temperature 1 degC, current 6.5 mA, load 0.1 % of the
maximum torque with the direction in bit 10.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from oio_slam.errors import DeviceError, ProtocolError
from oio_slam.hardware import feetech as ft

_T = ft.STS3215_TABLE
_EEPROM_START, _EEPROM_LEN = 0, 16
_FEEDBACK_START, _FEEDBACK_LEN = 56, 15  # 56 .. 70: through Present_Current
CURRENT_MA_PER_UNIT = 6.5

#: model numbers seen on SO-100/SO-101 buses (LeRobot's table)
MODEL_NAMES = {777: "STS3215", 2825: "STS3250", 1284: "SCS0009", 11272: "SM8512BL"}


class ServoCheckError(DeviceError):
    """A servo failed the start-up check (model, supply voltage, temperature, error bits)."""


def model_name(model: int) -> str:
    return MODEL_NAMES.get(model, "unknown model")


@dataclass(frozen=True, slots=True)
class ServoHealth:
    """One servo's state. voltage_v [V], temperature_c [degC], load_pct [% of max torque,
    signed], current_ma [mA], position [ticks, after Homing_Offset]; limits from its EEPROM;
    status = the reply's ERROR byte OR the Status register (StatusBit flags)."""

    servo_id: int
    model: int
    firmware: tuple[int, int]
    position: int
    velocity: int
    load_pct: float
    voltage_v: float
    temperature_c: float
    current_ma: float
    status: int
    min_voltage_v: float
    max_voltage_v: float
    max_temperature_c: float

    @property
    def firmware_text(self) -> str:
        return f"{self.firmware[0]}.{self.firmware[1]}"

    def problems(self, expected_model: int | None = ft.STS3215_MODEL) -> tuple[str, ...]:
        """What is out of range, each as a short phrase; () when healthy."""
        out: list[str] = []
        if expected_model is not None and self.model != expected_model:
            out.append(
                f"model {self.model} ({model_name(self.model)}), expected {expected_model} "
                f"({model_name(expected_model)})"
            )
        if not self.min_voltage_v <= self.voltage_v <= self.max_voltage_v:
            out.append(
                f"supply {self.voltage_v:.1f} V outside its limits "
                f"{self.min_voltage_v:.1f}-{self.max_voltage_v:.1f} V"
            )
        if self.temperature_c > self.max_temperature_c:
            out.append(
                f"temperature {self.temperature_c:.0f} C above its limit "
                f"{self.max_temperature_c:.0f} C"
            )
        if self.status:
            out.append(f"status {ft.describe_status(self.status)}")
        return tuple(out)


def decode_health(servo_id: int, eeprom: bytes, feedback: bytes, error: int = 0) -> ServoHealth:
    """ServoHealth from the bytes of EEPROM 0..15 and feedback 56..70 (pure)."""
    if len(eeprom) != _EEPROM_LEN or len(feedback) != _FEEDBACK_LEN:
        raise ProtocolError(
            f"servo {servo_id}: health needs {_EEPROM_LEN}+{_FEEDBACK_LEN} bytes, "
            f"got {len(eeprom)}+{len(feedback)}"
        )

    def reg(name: str, block: bytes, start: int) -> int:
        r = _T[name]
        return ft.decode_register(r, block[r.address - start : r.address - start + r.size])

    def e(name: str) -> int:
        return reg(name, eeprom, _EEPROM_START)

    def f(name: str) -> int:
        return reg(name, feedback, _FEEDBACK_START)

    return ServoHealth(
        servo_id=servo_id,
        model=e("Model_Number"),
        firmware=(e("Firmware_Major_Version"), e("Firmware_Minor_Version")),
        position=f("Present_Position"),
        velocity=f("Present_Velocity"),
        load_pct=f("Present_Load") / 10.0,
        voltage_v=f("Present_Voltage") / 10.0,
        temperature_c=float(f("Present_Temperature")),
        current_ma=f("Present_Current") * CURRENT_MA_PER_UNIT,
        status=(error | f("Status")) & 0xFF,
        min_voltage_v=e("Min_Voltage_Limit") / 10.0,
        max_voltage_v=e("Max_Voltage_Limit") / 10.0,
        max_temperature_c=float(e("Max_Temperature_Limit")),
    )


def read_health(bus, servo_id: int) -> ServoHealth:
    """Two READs on ``bus`` (a FeetechBus); error bits are reported in ``status``, not raised."""
    eeprom = bus.read(servo_id, _EEPROM_START, _EEPROM_LEN)
    feedback = bus.read(servo_id, _FEEDBACK_START, _FEEDBACK_LEN)
    return decode_health(servo_id, eeprom.data, feedback.data, eeprom.error | feedback.error)


def check_servos(
    bus, ids: Iterable[int], *, expected_model: int | None = ft.STS3215_MODEL, where: str = ""
) -> list[ServoHealth]:
    """Read every servo's health; raise ServoCheckError (one line) when any is out of range.

    Call it before enabling torque: a servo on the wrong supply must never be driven.
    """
    healths = [read_health(bus, i) for i in ids]
    bad = [(h, h.problems(expected_model)) for h in healths]
    bad = [(h, p) for h, p in bad if p]
    if bad:
        what = "; ".join(f"servo {h.servo_id}: {', '.join(p)}" for h, p in bad)
        on = f" on {where}" if where else ""
        raise ServoCheckError(
            f"{what}{on}. Torque was not enabled: fix the supply or the servo (check each "
            "servo with `oio-slam hw health --port URL`)"
        )
    return healths
