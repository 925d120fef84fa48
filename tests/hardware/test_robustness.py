"""Bus robustness through real pyserial: retry counts, stale replies, error bits, and the
start-up check of model, supply voltage and temperature against each servo's EEPROM."""

from __future__ import annotations

import pytest

from oio_slam.errors import DeviceTimeoutError
from oio_slam.hardware import feetech as ft
from oio_slam.hardware.arm import SerialArm, SerialArmConfig
from oio_slam.hardware.bus import FeetechBus, ServoError
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.health import ServoCheckError, check_servos, decode_health, read_health
from oio_slam.hardware.sim_servo import SimServoBus
from oio_slam.hardware.transport import open_port

pytestmark = pytest.mark.timeout(60)

CFG = SerialArmConfig(timeout_s=0.02, reconnect_timeout_s=0.5, reconnect_interval_s=0.05)


@pytest.fixture
def sim():
    return SimServoBus((1, 2, 3))


@pytest.fixture
def bus(serve, sim):
    port = open_port(serve(sim), baudrate=1_000_000, timeout_s=0.02)
    yield FeetechBus(port, timeout_s=0.02, retries=2)
    port.close()


class Scripted:
    """A device that answers every request with the next scripted bytes (then silence)."""

    def __init__(self, *answers: bytes) -> None:
        self.present = True
        self.answers = list(answers)

    def receive(self, data: bytes) -> bytes:
        return self.answers.pop(0) if self.answers else b""

    def poll(self) -> bytes:
        return b""


def scripted_bus(serve, *answers: bytes) -> FeetechBus:
    return FeetechBus(
        open_port(serve(Scripted(*answers)), baudrate=1_000_000, timeout_s=0.02),
        timeout_s=0.02,
        retries=1,
    )


# --- retries and drops -----------------------------------------------------------------------


def test_retries_are_counted_per_servo_and_instruction(bus, sim):
    sim.faults.drop_next = 1
    bus.read(2, 56, 2)
    sim.faults.drop_next = 2
    bus.sync_read(56, 2, (1, 2, 3))  # the first attempt loses servo 1's and servo 2's replies
    assert bus.stats.retries == 2
    assert bus.stats.retries_by_instruction == {"READ": 1, "SYNC_READ": 1}
    assert bus.stats.retries_by_servo == {2: 2, 1: 1}
    sim.faults.drop_next = 100
    with pytest.raises(DeviceTimeoutError, match=r"servos \[3\] did not answer PING"):
        bus.ping(3)
    assert bus.stats.failures_by_servo == {3: 1}
    assert bus.stats.retries_by_instruction["PING"] == 2  # bounded: retries=2


def test_bad_checksum_is_a_counted_drop_then_retried(bus, sim):
    sim.faults.corrupt_next = 1
    assert bus.read_register(1, "Model_Number") == ft.STS3215_MODEL
    assert bus.stats.checksum_errors == 1 and bus.stats.retries == 1


def test_stale_reply_of_another_id_is_dropped(bus, sim):
    sim.faults.stale_next = 1
    assert bus.read_register(2, "Present_Position") == 2048
    assert bus.stats.stale_by_reason == {"id": 1} and bus.stats.retries == 0


def test_half_duplex_echo_is_not_taken_as_the_reply(bus, sim):
    # the echo of READ(1, 56, 2) parses as a status from id 1 with two params: 38 02
    sim.faults.echo = True
    assert bus.read_register(1, "Present_Position") == 2048
    replies = bus.sync_read(56, 2, (1, 2))
    assert sorted(replies) == [1, 2]
    assert bus.stats.stale_by_reason == {"echo": 2}


def test_a_reply_that_looks_like_the_echo_is_still_the_reply(serve):
    # READ(1, 56, 2) is FF FF 01 04 02 38 02 BE; so is a status with error ANGLE (0x02) and
    # position 0x0238: without an echo adapter it is the answer, not an echo
    look_alike = ft.status(1, int(ft.StatusBit.ANGLE), b"\x38\x02")
    assert look_alike == ft.read(1, 56, 2)
    bus = scripted_bus(serve, look_alike, ft.read(1, 56, 2) + ft.status(1, 0, b"\x18\x05"))
    try:
        first = bus.read(1, 56, 2)
        assert (first.error, first.data) == (int(ft.StatusBit.ANGLE), b"\x38\x02")
        assert bus.stats.stale_by_reason == {} and bus.stats.retries == 0
        second = bus.read(1, 56, 2)  # echo, then the reply
        assert (second.error, second.data) == (0, b"\x18\x05")
        assert bus.stats.stale_by_reason == {"echo": 1}
    finally:
        bus.port.close()


def test_reply_of_wrong_length_or_an_instruction_is_dropped(serve):
    good = ft.status(1, 0, b"\x18\x05")
    bus = scripted_bus(
        serve, ft.status(1, 0, b"\x01") + ft.encode_packet(1, 0x82, b"\x00\x00") + good
    )
    try:
        assert bus.read_register(1, "Present_Position") == 1304
        assert bus.stats.stale_by_reason == {"length": 1, "not_status": 1}
    finally:
        bus.port.close()


def test_error_bits_name_the_servo(bus, sim):
    sim.faults.error_bits[2] = int(ft.StatusBit.OVERCURRENT | ft.StatusBit.ANGLE)
    with pytest.raises(ServoError, match=r"servo 2 reports ANGLE\|OVERCURRENT") as e:
        bus.read_register(2, "Present_Position")
    assert e.value.names == ("ANGLE", "OVERCURRENT")
    assert bus.stats.error_reports_by_servo == {2: 1}


# --- health --------------------------------------------------------------------------------------


def test_decode_health_units():
    eeprom = bytearray(16)
    eeprom[0:2] = b"\x03\x0a"
    eeprom[3:5] = (777).to_bytes(2, "little")
    eeprom[13], eeprom[14], eeprom[15] = 70, 80, 45
    feedback = bytearray(15)
    feedback[0:2] = (0x8000 | 100).to_bytes(2, "little")  # -100 ticks, sign bit 15
    feedback[4:6] = (0x400 | 250).to_bytes(2, "little")  # load -25.0 %, sign bit 10
    feedback[6], feedback[7] = 74, 41  # 7.4 V, 41 C
    feedback[9] = int(ft.StatusBit.OVERLOAD)  # Status register (65)
    feedback[13:15] = (100).to_bytes(2, "little")  # 650 mA
    h = decode_health(5, bytes(eeprom), bytes(feedback), error=int(ft.StatusBit.VOLTAGE))
    assert (h.model, h.firmware_text, h.position, h.load_pct) == (777, "3.10", -100, -25.0)
    assert (h.voltage_v, h.temperature_c, h.current_ma) == (7.4, 41.0, 650.0)
    assert (h.min_voltage_v, h.max_voltage_v, h.max_temperature_c) == (4.5, 8.0, 70.0)
    assert h.status == ft.StatusBit.OVERLOAD | ft.StatusBit.VOLTAGE
    assert h.problems() == ("status VOLTAGE|OVERLOAD",)


def test_read_health_from_the_simulated_eeprom(bus, sim):
    sim.servos[3].set("Present_Temperature", 44)
    sim.servos[3].set("Present_Current", 20)
    h = read_health(bus, 3)
    assert (h.model, h.voltage_v, h.temperature_c, h.current_ma) == (777, 12.0, 44.0, 130.0)
    assert (h.min_voltage_v, h.max_voltage_v, h.max_temperature_c) == (4.0, 14.0, 70.0)
    assert h.problems() == ()
    sim.servos[3].set("Present_Temperature", 75)
    assert read_health(bus, 3).problems() == ("temperature 75 C above its limit 70 C",)


def test_check_servos_is_one_line_naming_each_bad_servo(bus, sim):
    sim.servos[1].set("Max_Voltage_Limit", 80)  # rated up to 8 V, on the 12 V bus
    sim.servos[3].set("Model_Number", 1284)
    with pytest.raises(ServoCheckError) as e:
        check_servos(bus, (1, 2, 3))
    msg = str(e.value)
    assert "\n" not in msg
    assert "servo 1: supply 12.0 V outside its limits 4.0-8.0 V" in msg
    assert "servo 3: model 1284 (SCS0009), expected 777 (STS3215)" in msg
    assert "servo 2" not in msg
    assert [h.servo_id for h in check_servos(bus, (2, 3), expected_model=None)] == [2, 3]


# --- SerialArm start-up gate --------------------------------------------------------------------


def _torque_writes(sim: SimServoBus) -> list[ft.Packet]:
    """Every instruction that touched Torque_Enable (address 40)."""
    out = []
    for p in sim.log:
        if p.code == ft.Instruction.WRITE and p.params[:1] == b"\x28":
            out.append(p)
        if p.code == ft.Instruction.SYNC_WRITE and p.params[0] <= 40 < p.params[0] + p.params[1]:
            out.append(p)
    return out


@pytest.mark.parametrize("fault", ["wrong_model", "supply_too_high", "supply_too_low"])
def test_arm_refuses_before_torque(serve, fault):
    cal = ArmCalibration()
    sim = SimServoBus.from_calibration(cal)
    if fault == "wrong_model":
        sim.servos[4].set("Model_Number", 2825)
    elif fault == "supply_too_high":  # servos rated to 8.0 V on a 12 V supply
        for s in sim.servos.values():
            s.set("Max_Voltage_Limit", 80)
    else:
        sim.set_supply_voltage(3.3)
    with pytest.raises(ServoCheckError) as e:
        SerialArm(serve(sim), cal, CFG)
    assert "\n" not in str(e.value) and "Torque was not enabled" in str(e.value)
    assert _torque_writes(sim) == []
    assert all(s.get("Torque_Enable") == 0 for s in sim.servos.values())


def test_arm_starts_with_an_accepted_other_model(serve):
    cal = ArmCalibration()
    sim = SimServoBus.from_calibration(cal, model=2825)
    arm = SerialArm(serve(sim), cal, SerialArmConfig(timeout_s=0.02, expected_model=2825))
    try:
        assert [h.model for h in arm.health] == [2825] * 5
        arm.bus.ping(1)  # barrier: SYNC_WRITE has no reply, the pty thread works in order
        assert all(s.get("Torque_Enable") == 1 for s in sim.servos.values())
    finally:
        arm.close()
