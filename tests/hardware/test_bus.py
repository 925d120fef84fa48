"""FeetechBus through real pyserial against SimServoBus (pty and oiosim://), with faults."""

from __future__ import annotations

import pytest

from oio_slam.errors import DeviceTimeoutError
from oio_slam.hardware import feetech as ft
from oio_slam.hardware.bus import FeetechBus, PortLostError, ServoError, scan
from oio_slam.hardware.sim_servo import SimServoBus
from oio_slam.hardware.transport import open_port

pytestmark = pytest.mark.timeout(30)


@pytest.fixture
def sim():
    return SimServoBus((1, 2, 3), homing_offsets=(0, 100, -709))


@pytest.fixture
def bus(serve, sim):
    port = open_port(serve(sim), baudrate=1_000_000, timeout_s=0.02)
    yield FeetechBus(port, timeout_s=0.02, retries=2)
    port.close()


def test_ping_read_model_and_offset(bus):
    assert bus.ping(2).error == 0
    assert bus.read_register(1, "Model_Number") == ft.STS3215_MODEL
    assert bus.read_register(3, "Homing_Offset") == -709


def test_present_is_actual_minus_homing_offset(bus, sim):
    for s in sim.servos.values():
        s.actual = 2500.0
    assert bus.read_register(1, "Present_Position") == 2500
    assert bus.read_register(2, "Present_Position") == 2400
    assert bus.read_register(3, "Present_Position") == 2500 + 709


def test_goal_equals_present_at_power_up(bus):
    for i in (1, 2, 3):
        assert bus.read_register(i, "Goal_Position") == bus.read_register(i, "Present_Position")


def test_write_sync_write_sync_read(bus, sim):
    bus.write_register(1, "Torque_Enable", 1)
    assert sim.servos[1].get("Torque_Enable") == 1
    bus.sync_write_register("Goal_Position", {1: 1000, 2: 1100, 3: 1200})
    bus.ping(1)  # barrier: no reply to SYNC_WRITE; the pty thread handles bytes in order
    assert [sim.servos[i].get("Goal_Position") for i in (1, 2, 3)] == [1000, 1100, 1200]
    replies = bus.sync_read(42, 2, (3, 1, 2))
    assert list(replies) == [3, 1, 2]
    assert int.from_bytes(replies[2].data, "little") == 1100


def test_reg_write_then_action(bus, sim):
    bus.reg_write(2, 42, (1234).to_bytes(2, "little"))
    assert sim.servos[2].get("Goal_Position") != 1234
    bus.action()
    bus.ping(1)  # barrier (broadcast ACTION has no reply)
    assert sim.servos[2].get("Goal_Position") == 1234


def test_eeprom_write_needs_lock_zero(bus, sim):
    bus.write_register(1, "Lock", 1)
    bus.write_register(1, "Homing_Offset", 55)
    assert bus.read_register(1, "Homing_Offset") == 0
    bus.write_register(1, "Lock", 0)
    bus.write_register(1, "Homing_Offset", 55)
    assert bus.read_register(1, "Homing_Offset") == 55


@pytest.mark.parametrize("knob", ["drop_next", "corrupt_next", "garbage_next", "partial_next"])
def test_single_fault_is_retried_and_counted(bus, sim, knob):
    setattr(sim.faults, knob, 1)
    replies = bus.sync_read(56, 2, (1, 2, 3))
    assert sorted(replies) == [1, 2, 3]
    assert sim.n_faults_injected == 1
    if knob == "garbage_next":
        assert bus.stats.garbage_bytes > 0  # parsed through, no retry needed
    else:
        assert bus.stats.retries == 1
    if knob == "corrupt_next":
        assert bus.stats.checksum_errors == 1


def test_persistent_silence_raises_timeout(bus, sim):
    sim.faults.drop_next = 100
    with pytest.raises(DeviceTimeoutError, match=r"\[2\]"):
        bus.ping(2)
    assert bus.stats.failed_transactions == 1
    assert bus.stats.retries == 2


def test_stale_reply_is_not_taken_as_answer(bus, sim):
    # a late reply to an earlier READ of servo 1 is in the input buffer when we ask servo 2
    bus.port.write(ft.read(1, 56, 2))
    reply = bus.read(2, 3, 2)
    assert reply.servo_id == 2 and int.from_bytes(reply.data, "little") == ft.STS3215_MODEL


def test_servo_error_bits(bus, sim):
    sim.faults.error_bits[3] = int(ft.StatusBit.OVERHEAT | ft.StatusBit.VOLTAGE)
    with pytest.raises(ServoError) as e:
        bus.read_register(3, "Present_Position")
    assert e.value.servo_id == 3 and e.value.bits == 0x05
    assert "OVERHEAT" in str(e.value) and "VOLTAGE" in str(e.value)
    assert bus.stats.last_error_bits == {3: 0x05}


def test_port_disappears(bus, sim):
    sim.disappear()
    with pytest.raises(PortLostError):
        for _ in range(20):  # a pty teardown is asynchronous
            bus.ping(1)


def test_scan_lists_servos(serve):
    sim = SimServoBus((1, 4, 7))
    sim.servos[4].actual = 1000.0
    found = scan(serve(sim), ids=range(0, 10), timeout_s=0.01)
    assert [s.servo_id for s in found] == [1, 4, 7]
    assert {s.model for s in found} == {777}
    assert found[1].position == 1000


def test_world_callables_see_actual_ticks(serve):
    """joint_source gives actual ticks; goal_sink gets goal + homing offset (actual ticks)."""
    import numpy as np

    world = {"q": np.array([2500.0, 2600.0]), "goals": []}
    sim = SimServoBus(
        (1, 2),
        homing_offsets=(100, -200),
        joint_source=lambda: world["q"],
        goal_sink=lambda g: world["goals"].append(g.copy()),
    )
    port = open_port(serve(sim), baudrate=1_000_000, timeout_s=0.02)
    try:
        bus = FeetechBus(port, timeout_s=0.02)
        assert bus.read_register(1, "Present_Position") == 2400
        assert bus.read_register(2, "Present_Position") == 2800
        bus.sync_write_register("Torque_Enable", {1: 1, 2: 1})
        bus.sync_write_register("Goal_Position", {1: 1000, 2: 1000})
        bus.ping(1)  # barrier
        assert np.allclose(world["goals"][-1], [1100, 800])
    finally:
        port.close()


def test_pty_client_can_close_and_reopen(serve_pty, sim):
    url = serve_pty(sim)
    for _ in range(3):  # e.g. a baud change reopens the port
        port = open_port(url, baudrate=1_000_000, timeout_s=0.02)
        assert FeetechBus(port, timeout_s=0.02).ping(1).error == 0
        port.close()


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.binary(max_size=30),
            st.builds(
                lambda i, c, d: ft.encode_packet(i, c, d),
                st.sampled_from([1, 2, 3, 0xFE, 7]),
                st.sampled_from([int(x) for x in ft.Instruction] + [0x42]),
                st.binary(max_size=24),
            ),
        ),
        max_size=12,
    )
)
def test_simulator_survives_any_bytes(chunks):
    sim = SimServoBus((1, 2, 3))
    for c in chunks:
        out = sim.receive(c)
        ft.PacketParser().feed(out)  # whatever it answers is framed
    # still answers properly afterwards (the filler completes or breaks any partial frame)
    sim.receive(b"\x00" * 260)
    replies = ft.PacketParser().feed(sim.receive(b"\xff" * 3 + ft.ping(2)))
    assert replies and replies[-1].servo_id == 2
