"""Feetech STS/SMS serial protocol ("protocol 0", little-endian), as spoken by the STS3215.

Pure: no I/O, no clocks. Frame layout (host instruction and servo status alike)::

    0xFF 0xFF  ID  LEN  INSTR|ERROR  P0 .. P(LEN-3)  CHECKSUM
    LEN = number of params + 2;  CHECKSUM = ~(ID + LEN + INSTR|ERROR + sum(params)) & 0xFF

Conventions written down once, here:
- 4096 ticks per revolution (``TICKS_PER_REV``); 2*pi/4096 rad per tick. LeRobot's DEGREES
  mode scales by 360/4095; use 4095 only when comparing with LeRobot numbers.
- Signed registers are sign-magnitude, not two's complement: the direction bit is bit 15 for
  positions and velocities, bit 11 for Homing_Offset (+-2047), bit 10 for Present_Load.
- Default bus speed 1 Mbps (baud index 0). Other baud indices disagree between sources.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from oio_slam.errors import ProtocolError

TICKS_PER_REV = 4096
DEFAULT_BAUDRATE = 1_000_000
BROADCAST_ID = 0xFE
MAX_SERVO_ID = 0xFC  # 252
MAX_PACKET_LEN = 250  # the SDK's cap on a whole packet
HEADER = b"\xff\xff"
STS3215_MODEL = 777


class Instruction(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    RECOVERY = 0x06
    REBOOT = 0x08
    RESET = 0x0A
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83


class StatusBit(enum.IntFlag):
    """Bits of a status packet's ERROR byte (and of the Status register, address 65)."""

    VOLTAGE = 0x01
    ANGLE = 0x02
    OVERHEAT = 0x04
    OVERCURRENT = 0x08
    OVERLOAD = 0x20


def describe_status(bits: int) -> str:
    """Human-readable names of the set status bits, e.g. 'OVERHEAT|OVERLOAD'."""
    names = [b.name for b in StatusBit if bits & b.value]
    unknown = bits & ~sum(b.value for b in StatusBit)
    if unknown:
        names.append(f"0x{unknown:02X}")
    return "|".join(n for n in names if n) or "OK"


@dataclass(frozen=True, slots=True)
class Register:
    """One control-table entry: address, size in bytes, sign bit (None = unsigned), EEPROM."""

    address: int
    size: int
    sign_bit: int | None = None
    eeprom: bool = False


#: STS3215 control table (addresses agree across LeRobot tables.py, the SDK and the vendor table).
STS3215_TABLE: dict[str, Register] = {
    "Firmware_Major_Version": Register(0, 1, eeprom=True),
    "Firmware_Minor_Version": Register(1, 1, eeprom=True),
    "Model_Number": Register(3, 2, eeprom=True),
    "ID": Register(5, 1, eeprom=True),
    "Baud_Rate": Register(6, 1, eeprom=True),
    "Return_Delay_Time": Register(7, 1, eeprom=True),
    "Response_Status_Level": Register(8, 1, eeprom=True),
    "Min_Position_Limit": Register(9, 2, eeprom=True),
    "Max_Position_Limit": Register(11, 2, eeprom=True),
    "Max_Temperature_Limit": Register(13, 1, eeprom=True),
    "Max_Voltage_Limit": Register(14, 1, eeprom=True),
    "Min_Voltage_Limit": Register(15, 1, eeprom=True),
    "Max_Torque_Limit": Register(16, 2, eeprom=True),
    "Phase": Register(18, 1, eeprom=True),
    "Unloading_Condition": Register(19, 1, eeprom=True),
    "LED_Alarm_Condition": Register(20, 1, eeprom=True),
    "P_Coefficient": Register(21, 1, eeprom=True),
    "D_Coefficient": Register(22, 1, eeprom=True),
    "I_Coefficient": Register(23, 1, eeprom=True),
    "Protection_Current": Register(28, 2, eeprom=True),
    "Homing_Offset": Register(31, 2, sign_bit=11, eeprom=True),
    "Operating_Mode": Register(33, 1, eeprom=True),
    "Overload_Torque": Register(36, 1, eeprom=True),
    "Torque_Enable": Register(40, 1),
    "Acceleration": Register(41, 1),
    "Goal_Position": Register(42, 2, sign_bit=15),
    "Goal_Time": Register(44, 2),
    "Goal_Velocity": Register(46, 2, sign_bit=15),
    "Torque_Limit": Register(48, 2),
    "Lock": Register(55, 1),
    "Present_Position": Register(56, 2, sign_bit=15),
    "Present_Velocity": Register(58, 2, sign_bit=15),
    "Present_Load": Register(60, 2, sign_bit=10),
    "Present_Voltage": Register(62, 1),
    "Present_Temperature": Register(63, 1),
    "Status": Register(65, 1),
    "Moving": Register(66, 1),
    "Present_Current": Register(69, 2),
}


# --- value codecs ------------------------------------------------------------------------------


def encode_sign_magnitude(value: int, sign_bit: int) -> int:
    """Signed integer -> sign-magnitude register value (direction bit = ``sign_bit``).

    Raises ProtocolError when |value| does not fit below the sign bit.
    """
    magnitude = abs(int(value))
    if magnitude >= (1 << sign_bit):
        raise ProtocolError(
            f"value {value} does not fit a sign-magnitude register with sign bit {sign_bit} "
            f"(|value| must be < {1 << sign_bit})"
        )
    return magnitude | ((1 << sign_bit) if value < 0 else 0)


def decode_sign_magnitude(raw: int, sign_bit: int) -> int:
    """Sign-magnitude register value -> signed integer. Bits above the sign bit are ignored."""
    magnitude = raw & ((1 << sign_bit) - 1)
    return -magnitude if raw & (1 << sign_bit) else magnitude


def encode_register(reg: Register, value: int) -> bytes:
    """Value -> little-endian bytes for ``reg`` (sign-magnitude where the register is signed)."""
    raw = encode_sign_magnitude(value, reg.sign_bit) if reg.sign_bit is not None else int(value)
    if not 0 <= raw < (1 << (8 * reg.size)):
        raise ProtocolError(f"value {value} does not fit a {reg.size}-byte register")
    return raw.to_bytes(reg.size, "little")


def decode_register(reg: Register, data: bytes) -> int:
    """Little-endian bytes of ``reg`` -> value (signed where the register is signed)."""
    if len(data) != reg.size:
        raise ProtocolError(f"register needs {reg.size} bytes, got {len(data)}")
    raw = int.from_bytes(data, "little")
    return decode_sign_magnitude(raw, reg.sign_bit) if reg.sign_bit is not None else raw


# --- frames ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Packet:
    """One frame. ``code`` is the instruction (host -> servo) or the ERROR byte (status)."""

    servo_id: int
    code: int
    params: bytes = b""

    @property
    def length(self) -> int:
        """The LEN byte: number of params + 2."""
        return len(self.params) + 2


def checksum(body: bytes) -> int:
    """~sum(ID .. last param) & 0xFF."""
    return (~sum(body)) & 0xFF


def encode_packet(servo_id: int, code: int, params: bytes = b"") -> bytes:
    """Build one frame; raises ProtocolError on an invalid id or oversize packet."""
    if not 0 <= servo_id <= BROADCAST_ID:
        raise ProtocolError(f"servo id must be 0..{BROADCAST_ID}, got {servo_id}")
    if not 0 <= code <= 0xFF:
        raise ProtocolError(f"instruction/error byte must be 0..255, got {code}")
    body = bytes((servo_id, len(params) + 2, code)) + bytes(params)
    if len(body) + 3 > MAX_PACKET_LEN:
        raise ProtocolError(f"packet of {len(body) + 3} bytes exceeds {MAX_PACKET_LEN}")
    return HEADER + body + bytes((checksum(body),))


def encode(packet: Packet) -> bytes:
    return encode_packet(packet.servo_id, packet.code, packet.params)


def decode_frame(frame: bytes) -> Packet:
    """Strictly decode exactly one frame; raises ProtocolError naming what is wrong."""
    frame = bytes(frame)
    if len(frame) < 6:
        raise ProtocolError(f"frame too short ({len(frame)} bytes, need >= 6)")
    if frame[:2] != HEADER:
        raise ProtocolError(f"frame does not start with FF FF: {frame[:2].hex(' ')}")
    servo_id, length = frame[2], frame[3]
    if servo_id == 0xFF:
        raise ProtocolError("id 0xFF is not valid")
    if length < 2 or length + 4 != len(frame):
        raise ProtocolError(f"LEN byte {length} does not match frame size {len(frame)}")
    if checksum(frame[2:-1]) != frame[-1]:
        raise ProtocolError(
            f"checksum mismatch: got 0x{frame[-1]:02X}, expected 0x{checksum(frame[2:-1]):02X}"
        )
    return Packet(servo_id, frame[4], frame[5:-1])


class PacketParser:
    """Incremental frame parser for a byte stream (either direction). Never raises.

    Resynchronises on FF FF; a bad id, LEN or checksum drops one byte and searches again, so a
    real header inside a damaged frame is still found. Counters: ``n_packets``,
    ``n_checksum_errors``, ``n_bad_headers`` (id 0xFF run-ons excluded, LEN out of range),
    ``n_garbage_bytes`` (bytes skipped while searching for a header).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.n_packets = 0
        self.n_checksum_errors = 0
        self.n_bad_headers = 0
        self.n_garbage_bytes = 0

    def reset(self) -> None:
        """Forget buffered bytes (counters kept)."""
        self._buf.clear()

    @property
    def pending(self) -> int:
        """Bytes buffered waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Packet]:
        """Add bytes; return every complete, valid frame found, in order."""
        self._buf += data
        out: list[Packet] = []
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # keep a trailing 0xFF: it may be the first header byte
                keep = 1 if buf[-1:] == b"\xff" else 0
                self.n_garbage_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if start:
                self.n_garbage_bytes += start
                del buf[:start]
            if len(buf) < 4:
                break
            servo_id, length = buf[2], buf[3]
            if servo_id == 0xFF:  # FF FF FF ...: slide by one
                self.n_garbage_bytes += 1
                del buf[0]
                continue
            if length < 2 or length + 4 > MAX_PACKET_LEN:
                self.n_bad_headers += 1
                self.n_garbage_bytes += 1
                del buf[0]
                continue
            total = length + 4
            if len(buf) < total:
                break
            frame = bytes(buf[:total])
            if checksum(frame[2:-1]) != frame[-1]:
                self.n_checksum_errors += 1
                self.n_garbage_bytes += 1
                del buf[0]
                continue
            del buf[:total]
            self.n_packets += 1
            out.append(Packet(servo_id, frame[4], frame[5:-1]))
        return out


# --- instruction builders (host -> servo) ------------------------------------------------------


def _check_id(servo_id: int, allow_broadcast: bool = False) -> None:
    if 0 <= servo_id <= MAX_SERVO_ID or (allow_broadcast and servo_id == BROADCAST_ID):
        return
    raise ProtocolError(f"servo id must be 0..{MAX_SERVO_ID}, got {servo_id}")


def _check_addr(address: int, n: int) -> None:
    if not (0 <= address <= 0xFF and 1 <= n <= 0xFF and address + n <= 0x100):
        raise ProtocolError(f"register range address={address} n={n} is outside 0..255")


def ping(servo_id: int) -> bytes:
    _check_id(servo_id, allow_broadcast=True)
    return encode_packet(servo_id, Instruction.PING)


def read(servo_id: int, address: int, n: int) -> bytes:
    _check_id(servo_id)
    _check_addr(address, n)
    return encode_packet(servo_id, Instruction.READ, bytes((address, n)))


def write(servo_id: int, address: int, data: bytes) -> bytes:
    _check_id(servo_id, allow_broadcast=True)
    _check_addr(address, len(data))
    return encode_packet(servo_id, Instruction.WRITE, bytes((address,)) + bytes(data))


def reg_write(servo_id: int, address: int, data: bytes) -> bytes:
    _check_id(servo_id, allow_broadcast=True)
    _check_addr(address, len(data))
    return encode_packet(servo_id, Instruction.REG_WRITE, bytes((address,)) + bytes(data))


def action(servo_id: int = BROADCAST_ID) -> bytes:
    _check_id(servo_id, allow_broadcast=True)
    return encode_packet(servo_id, Instruction.ACTION)


def reset(servo_id: int) -> bytes:
    _check_id(servo_id, allow_broadcast=True)
    return encode_packet(servo_id, Instruction.RESET)


def sync_read(address: int, n: int, ids: list[int] | tuple[int, ...]) -> bytes:
    _check_addr(address, n)
    if not ids or len(set(ids)) != len(ids):
        raise ProtocolError(f"sync_read needs distinct servo ids, got {list(ids)}")
    for i in ids:
        _check_id(i)
    return encode_packet(BROADCAST_ID, Instruction.SYNC_READ, bytes((address, n, *ids)))


def sync_write(address: int, n: int, data_by_id: dict[int, bytes]) -> bytes:
    _check_addr(address, n)
    if not data_by_id:
        raise ProtocolError("sync_write needs at least one servo")
    params = bytearray((address, n))
    for servo_id, data in data_by_id.items():
        _check_id(servo_id)
        if len(data) != n:
            raise ProtocolError(f"sync_write: servo {servo_id} data is {len(data)} bytes, not {n}")
        params.append(servo_id)
        params += data
    return encode_packet(BROADCAST_ID, Instruction.SYNC_WRITE, bytes(params))


def status(servo_id: int, error: int = 0, data: bytes = b"") -> bytes:
    """A status packet (servo -> host), as the simulator sends it."""
    return encode_packet(servo_id, error, data)
