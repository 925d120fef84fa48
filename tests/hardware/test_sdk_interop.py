"""Interop with the vendor's Python SDK (PyPI feetech-servo-sdk, imported as scservo_sdk).

(a) The SDK as the host (PortHandler + PacketHandler, protocol_end 0 = STS little-endian)
    talks to our SimServoBus over a pty, through its own pyserial code path.
(b) Our FeetechBus talks to a device that answers with golden frames built by the SDK's own
    packet code (``txPacket`` fills header and checksum); the device only answers requests
    that are byte-identical to what the SDK would send, so our encoder is checked too.
"""

from __future__ import annotations

import sys
import threading

import pytest

scs = pytest.importorskip("scservo_sdk", reason="feetech-servo-sdk not installed (test extra)")

from oio_slam.errors import DeviceTimeoutError  # noqa: E402
from oio_slam.hardware import feetech as ft  # noqa: E402
from oio_slam.hardware.bus import FeetechBus  # noqa: E402
from oio_slam.hardware.sim_servo import SimServoBus  # noqa: E402
from oio_slam.hardware.transport import open_port  # noqa: E402
from oio_slam.testing.pty import PtyDevice  # noqa: E402

pytestmark = [
    pytest.mark.timeout(60),
    pytest.mark.skipif(not sys.platform.startswith(("linux", "darwin")), reason="needs a pty"),
]


# --- SDK frame builders (the SDK computes header and checksum, not our codec) --------------------


class _CapturePort:
    """The part of scservo_sdk.PortHandler that ``txPacket`` uses; keeps what it writes."""

    def __init__(self) -> None:
        self.is_using = False
        self.frames: list[bytes] = []

    def clearPort(self) -> None:  # noqa: N802 - SDK interface
        pass

    def writePort(self, packet) -> int:  # noqa: N802 - SDK interface
        self.frames.append(bytes(packet))
        return len(packet)

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 - SDK interface
        pass


def sdk_frame(servo_id: int, code: int, params: list[int] | bytes = ()) -> bytes:
    """A frame as the SDK's protocol_packet_handler.txPacket builds it.

    code is the instruction (host frame) or the ERROR byte (status frame: same layout).
    """
    params = list(params)
    packet = [0, 0, servo_id, len(params) + 2, code, *params, 0]
    port = _CapturePort()
    assert scs.PacketHandler(0).txPacket(port, packet) == scs.COMM_SUCCESS
    return port.frames[-1]


def sdk_sent(call) -> bytes:
    """The bytes an SDK *Tx / *TxOnly call writes (no reply is awaited)."""
    port = _CapturePort()
    call(scs.PacketHandler(0), port)
    return port.frames[-1]


# --- (a) SDK host -> our simulated servos ------------------------------------------------------


# The SDK waits (2 x LATENCY_TIMER + 2) ms for a status packet: 34 ms with its default of 16 ms,
# the latency of an FTDI/CH340 adapter. The simulated servos answer from a thread of this
# process, which a loaded CI runner can hold for longer than that; a real bus never asks the SDK
# to wait this long, so only the reply deadline changes, not what is sent or read.
SDK_LATENCY_MS = 250


@pytest.fixture
def sdk_host(monkeypatch):
    monkeypatch.setattr(scs.port_handler, "LATENCY_TIMER", SDK_LATENCY_MS)
    sim = SimServoBus((1, 2, 3), homing_offsets=(0, 100, -709))
    with PtyDevice(sim, name="so101") as pty:
        port = scs.PortHandler(pty.path)
        # PortHandler opens with serial.Serial(port, baudrate): Linux ptys accept and ignore
        # 1 Mbps, macOS refuses a non-standard rate on a pty, so ask for 115200 there (a pty
        # has no bit timing either way)
        if not sys.platform.startswith("linux"):
            port.baudrate = 115_200
        assert port.openPort(), "the SDK could not open the pty"
        try:
            yield sim, port, scs.PacketHandler(0)
        finally:
            port.closePort()


def test_sdk_ping_reads_model_number(sdk_host):
    _, port, ph = sdk_host
    for servo_id in (1, 2, 3):
        model, result, error = ph.ping(port, servo_id)
        assert (model, result, error) == (ft.STS3215_MODEL, scs.COMM_SUCCESS, 0)
    model, result, _ = ph.ping(port, 9)
    assert result == scs.COMM_RX_TIMEOUT and model == 0


def test_sdk_read_and_write(sdk_host):
    sim, port, ph = sdk_host
    sim.servos[2].actual = 2600.0
    value, result, error = ph.read2ByteTxRx(port, 2, 56)
    assert (value, result, error) == (2500, scs.COMM_SUCCESS, 0)  # actual - homing offset
    offset, result, _ = ph.read2ByteTxRx(port, 3, 31)
    assert result == scs.COMM_SUCCESS and scs.SCS_TOHOST(offset, 11) == -709
    fw_major, result, _ = ph.read1ByteTxRx(port, 1, 0)
    assert result == scs.COMM_SUCCESS and fw_major == sim.servos[1].get("Firmware_Major_Version")
    assert ph.write1ByteTxRx(port, 1, 40, 1) == (scs.COMM_SUCCESS, 0)
    assert sim.servos[1].get("Torque_Enable") == 1
    assert ph.write2ByteTxRx(port, 1, 42, scs.SCS_TOSCS(-100, 15)) == (scs.COMM_SUCCESS, 0)
    assert sim.servos[1].get("Goal_Position") == -100
    assert ph.read1ByteTxRx(port, 1, 40) == (1, scs.COMM_SUCCESS, 0)


def test_sdk_reg_write_and_action(sdk_host):
    sim, port, ph = sdk_host
    assert ph.regWriteTxRx(port, 3, 42, 2, [0xE8, 0x03]) == (scs.COMM_SUCCESS, 0)
    assert sim.servos[3].get("Goal_Position") != 1000
    assert ph.action(port, scs.BROADCAST_ID) == scs.COMM_SUCCESS
    assert ph.read2ByteTxRx(port, 3, 42)[:2] == (1000, scs.COMM_SUCCESS)


def test_sdk_group_sync_read(sdk_host):
    sim, port, ph = sdk_host
    for k, i in enumerate((1, 2, 3)):
        sim.servos[i].actual = 1000.0 + 100 * k
    group = scs.GroupSyncRead(port, ph, 56, 8)  # position, velocity, load, voltage, temperature
    for i in (1, 2, 3):
        assert group.addParam(i)
    assert group.txRxPacket() == scs.COMM_SUCCESS
    present = [group.getData(i, 56, 2) for i in (1, 2, 3)]
    assert present == [1000, 1000, (1200 + 709) % 4096]
    voltage = [group.getData(i, 62, 1) for i in (1, 2, 3)]
    temperature = [group.getData(i, 63, 1) for i in (1, 2, 3)]
    assert voltage == [sim.servos[i].get("Present_Voltage") for i in (1, 2, 3)]
    assert temperature == [sim.servos[i].get("Present_Temperature") for i in (1, 2, 3)]


def test_sdk_group_sync_write(sdk_host):
    sim, port, ph = sdk_host
    group = scs.GroupSyncWrite(port, ph, 42, 2)
    for i, goal in ((1, 1111), (2, 2222), (3, 3333)):
        assert group.addParam(i, [scs.SCS_LOBYTE(goal), scs.SCS_HIBYTE(goal)])
    assert group.txPacket() == scs.COMM_SUCCESS
    # no reply to a SYNC_WRITE; a read afterwards is a barrier (the pty handles bytes in order)
    assert ph.read2ByteTxRx(port, 3, 42)[:2] == (3333, scs.COMM_SUCCESS)
    assert [sim.servos[i].get("Goal_Position") for i in (1, 2, 3)] == [1111, 2222, 3333]


def test_sdk_sees_error_bits_and_bad_checksums(sdk_host):
    sim, port, ph = sdk_host
    sim.faults.error_bits[2] = int(ft.StatusBit.OVERHEAT)
    _, result, error = ph.read2ByteTxRx(port, 2, 56)
    assert result == scs.COMM_SUCCESS and error == scs.ERRBIT_OVERHEAT
    assert "Overheat" in ph.getRxPacketError(error)
    sim.faults.corrupt_next = 1
    assert ph.read2ByteTxRx(port, 1, 56)[1] == scs.COMM_RX_CORRUPT
    assert ph.read2ByteTxRx(port, 1, 56)[1] == scs.COMM_SUCCESS  # the next one is clean


def test_sdk_frames_equal_ours():
    """Byte identity of every instruction both encoders build."""
    pairs = [
        (sdk_frame(1, scs.INST_PING), ft.ping(1)),
        (sdk_sent(lambda ph, p: ph.readTx(p, 1, 56, 2)), ft.read(1, 56, 2)),
        (sdk_sent(lambda ph, p: ph.write1ByteTxOnly(p, 1, 40, 1)), ft.write(1, 40, b"\x01")),
        (sdk_sent(lambda ph, p: ph.write2ByteTxOnly(p, 1, 42, 2048)), ft.write(1, 42, b"\x00\x08")),
        (
            sdk_sent(lambda ph, p: ph.regWriteTxOnly(p, 1, 42, 2, [0xE8, 0x03])),
            ft.reg_write(1, 42, b"\xe8\x03"),
        ),
        (sdk_frame(scs.BROADCAST_ID, scs.INST_ACTION), ft.action()),
        (
            sdk_sent(lambda ph, p: ph.syncReadTx(p, 56, 8, [1, 2, 3, 4, 5, 6], 6)),
            ft.sync_read(56, 8, [1, 2, 3, 4, 5, 6]),
        ),
        (
            sdk_sent(lambda ph, p: ph.syncWriteTxOnly(p, 42, 2, [1, 0, 8, 2, 0, 8], 6)),
            ft.sync_write(42, 2, {1: b"\x00\x08", 2: b"\x00\x08"}),
        ),
        (sdk_frame(4, 0x20, [0x18, 0x05]), ft.status(4, 0x20, b"\x18\x05")),
    ]
    for theirs, ours in pairs:
        assert theirs == ours, f"SDK {theirs.hex(' ')} != ours {ours.hex(' ')}"
    assert sdk_frame(1, scs.INST_PING).hex(" ") == "ff ff 01 02 01 fb"  # vendor doc example


# --- (b) our FeetechBus -> a device answering with SDK-built frames -------------------------------


class GoldenDevice:
    """Answers requests that equal an SDK-built frame with an SDK-built status frame.

    Anything else is kept in ``unmatched`` and gets no answer (as a servo ignores a frame it
    cannot parse), so a request our encoder gets wrong shows up as a timeout here.
    """

    def __init__(self, table: dict[bytes, bytes]) -> None:
        self.present = True
        self.table = table
        self.unmatched: list[bytes] = []
        self.requests: list[bytes] = []
        self._buf = bytearray()
        self._lock = threading.Lock()
        self._longest = max(len(k) for k in table)

    def receive(self, data: bytes) -> bytes:
        with self._lock:
            self._buf += data
            out = bytearray()
            while self._buf:
                for request, reply in self.table.items():
                    if self._buf.startswith(request):
                        self.requests.append(request)
                        out += reply
                        del self._buf[: len(request)]
                        break
                else:
                    if len(self._buf) >= self._longest or not any(
                        k.startswith(bytes(self._buf)) for k in self.table
                    ):
                        self.unmatched.append(bytes(self._buf))
                        self._buf.clear()
                    break
            return bytes(out)

    def poll(self) -> bytes:
        return b""


def _u16(v: int) -> list[int]:
    return [scs.SCS_LOBYTE(v), scs.SCS_HIBYTE(v)]


def golden_table() -> dict[bytes, bytes]:
    rd = lambda i, a, n: sdk_sent(lambda ph, p: ph.readTx(p, i, a, n))  # noqa: E731
    wr = lambda i, a, d: sdk_sent(lambda ph, p: ph.writeTxOnly(p, i, a, len(d), d))  # noqa: E731
    sync_replies = b"".join(
        sdk_frame(i, 0, _u16(scs.SCS_TOSCS(pos, 15))) for i, pos in ((1, 1304), (2, 2048), (3, -5))
    )
    return {
        sdk_frame(1, scs.INST_PING): sdk_frame(1, 0),
        sdk_frame(2, scs.INST_PING): sdk_frame(2, 0),
        rd(1, 3, 2): sdk_frame(1, 0, _u16(777)),
        rd(1, 56, 2): sdk_frame(1, 0, _u16(1304)),
        rd(2, 31, 2): sdk_frame(2, 0, _u16(scs.SCS_TOSCS(-709, 11))),
        rd(2, 56, 2): sdk_frame(2, scs.ERRBIT_OVERLOAD | scs.ERRBIT_VOLTAGE, _u16(2048)),
        wr(1, 40, [1]): sdk_frame(1, 0),
        wr(1, 42, _u16(scs.SCS_TOSCS(-100, 15))): sdk_frame(1, 0),
        sdk_sent(lambda ph, p: ph.syncReadTx(p, 56, 2, [1, 2, 3], 3)): sync_replies,
        sdk_sent(
            lambda ph, p: ph.syncWriteTxOnly(p, 42, 2, [1, *_u16(1000), 2, *_u16(2000)], 6)
        ): b"",
        sdk_sent(lambda ph, p: ph.regWriteTxOnly(p, 2, 42, 2, _u16(1234))): sdk_frame(2, 0),
        sdk_frame(scs.BROADCAST_ID, scs.INST_ACTION): b"",
    }


@pytest.fixture
def golden():
    device = GoldenDevice(golden_table())
    with PtyDevice(device, name="golden") as pty:
        # no retries, so a generous deadline: a loaded runner may hold the device thread
        port = open_port(pty.path, baudrate=1_000_000, timeout_s=0.25)
        try:
            yield device, FeetechBus(port, timeout_s=0.25, retries=0)
        finally:
            port.close()


def test_our_bus_against_sdk_frames(golden):
    from oio_slam.hardware.bus import ServoError

    device, bus = golden
    assert bus.ping(1).error == 0
    assert bus.read_register(1, "Model_Number") == 777
    assert bus.read_register(1, "Present_Position") == 1304
    assert bus.read_register(2, "Homing_Offset") == -709
    with pytest.raises(ServoError, match="servo 2") as e:
        bus.read_register(2, "Present_Position")
    assert e.value.bits == scs.ERRBIT_OVERLOAD | scs.ERRBIT_VOLTAGE
    assert "VOLTAGE" in str(e.value) and "OVERLOAD" in str(e.value)
    bus.write_register(1, "Torque_Enable", 1)
    bus.write_register(1, "Goal_Position", -100)
    replies = bus.sync_read(56, 2, (1, 2, 3))
    assert [
        ft.decode_register(ft.STS3215_TABLE["Present_Position"], replies[i].data) for i in (1, 2, 3)
    ] == [1304, 2048, -5]
    bus.sync_write_register("Goal_Position", {1: 1000, 2: 2000})
    bus.reg_write(2, 42, ft.encode_register(ft.STS3215_TABLE["Goal_Position"], 1234))
    bus.action()
    assert bus.ping(2).error == 0  # barrier: every earlier request has been seen
    assert device.unmatched == [], [u.hex(" ") for u in device.unmatched]
    assert len(device.requests) == 12


def test_request_the_sdk_would_not_send_gets_no_answer(golden):
    device, bus = golden
    with pytest.raises(DeviceTimeoutError):
        bus.ping(7)  # not in the golden table: no reply, named in the error
    assert device.unmatched == [ft.ping(7)]
