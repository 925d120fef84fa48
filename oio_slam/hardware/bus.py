"""FeetechBus: transactions on a Feetech STS bus over a pyserial object, and ``scan``.

Each transaction: reset_input_buffer (stale bytes from a timed-out earlier reply must not be
taken as this answer), write, then read status packets until every expected (id, length) has
arrived or the timeout expires. What is dropped, and counted in ``BusStats.stale_by_reason``:
a reply from an id that was not asked (``id``), of another length (``length``), a second reply
from the same id (``duplicate``), a frame whose ERROR byte has bit 7 set, i.e. an instruction
and not a status (``not_status``; the vendor SDK rejects these too), and our own request read
back, as a half-duplex adapter with echo does (``echo``). Timeouts and corrupt replies are
retried ``retries`` times (counted per servo and per instruction), then raised as
DeviceTimeoutError; attempt k (0-based) waits (k + 1) * timeout_s. A port that fails
(unplugged USB) raises PortLostError. Status error bits are decoded (voltage, angle,
overheat, overcurrent, overload) and raised as ServoError naming the servo by the register
helpers.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import serial

from oio_slam.errors import ConfigError, DeviceError, DeviceTimeoutError, ProtocolError
from oio_slam.hardware import feetech as ft
from oio_slam.hardware.transport import PORT_ERRORS

logger = logging.getLogger(__name__)


class ServoError(DeviceError):
    """A servo reported error bits in its status packet (voltage, angle, overheat, ...)."""

    def __init__(self, servo_id: int, bits: int, message: str | None = None) -> None:
        self.servo_id = servo_id
        self.bits = bits
        self.names = tuple(b.name for b in ft.StatusBit if bits & b.value)
        super().__init__(
            message
            or f"servo {servo_id} reports {ft.describe_status(bits)} (status 0x{bits:02X}): "
            "check its supply voltage, temperature and load, then power-cycle it"
        )


class PortLostError(DeviceError):
    """The serial port failed (unplugged, device vanished). Reopen it to continue."""


@dataclass(frozen=True, slots=True)
class StatusReply:
    """One status packet: servo id, ERROR byte bits, parameter bytes."""

    servo_id: int
    error: int
    data: bytes


@dataclass(slots=True)
class BusStats:
    """Counters since the bus was created (mutable, read them any time)."""

    transactions: int = 0
    retries: int = 0
    timeouts: int = 0
    checksum_errors: int = 0
    bad_headers: int = 0
    garbage_bytes: int = 0
    stale_replies: int = 0
    servo_errors: int = 0
    port_errors: int = 0
    failed_transactions: int = 0
    last_error_bits: dict[int, int] = field(default_factory=dict)
    #: extra attempts, keyed by the servo that did not answer / by instruction name
    retries_by_servo: dict[int, int] = field(default_factory=dict)
    retries_by_instruction: dict[str, int] = field(default_factory=dict)
    #: transactions given up, per servo that never answered
    failures_by_servo: dict[int, int] = field(default_factory=dict)
    #: dropped replies by reason: id, length, duplicate, not_status, echo
    stale_by_reason: dict[str, int] = field(default_factory=dict)
    #: status packets with error bits, per servo
    error_reports_by_servo: dict[int, int] = field(default_factory=dict)


def _bump(counts: dict, key) -> None:
    counts[key] = counts.get(key, 0) + 1


def _instruction_name(frame: bytes) -> str:
    try:
        return ft.Instruction(frame[4]).name
    except ValueError:
        return f"0x{frame[4]:02X}"


class FeetechBus:
    """Feetech STS instructions over an open pyserial object.

    timeout_s: how long to wait for the replies of one attempt [s].
    retries: extra attempts after a timeout or corrupt reply (bounded, >= 0).
    """

    def __init__(self, port: serial.SerialBase, *, timeout_s: float = 0.05, retries: int = 2):
        if not timeout_s > 0:
            raise ConfigError(f"timeout_s must be > 0, got {timeout_s}")
        if retries < 0:
            raise ConfigError(f"retries must be >= 0, got {retries}")
        self.port = port
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.stats = BusStats()
        self._parser = ft.PacketParser()

    # -- low level ----------------------------------------------------------------------------

    def _sync_parser_stats(self) -> None:
        p, s = self._parser, self.stats
        s.checksum_errors = p.n_checksum_errors
        s.bad_headers = p.n_bad_headers
        s.garbage_bytes = p.n_garbage_bytes

    def _send(self, frame: bytes) -> None:
        try:
            self.port.reset_input_buffer()
            self.port.write(frame)
        except PORT_ERRORS as e:
            self.stats.port_errors += 1
            raise PortLostError(f"serial port failed while writing: {e}") from e

    def _drop(self, reason: str, pkt: ft.Packet) -> None:
        self.stats.stale_replies += 1
        _bump(self.stats.stale_by_reason, reason)
        logger.debug("dropping reply (%s): %s", reason, pkt)

    def _receive(
        self,
        expected: list[tuple[int, int]],
        request: ft.Packet | None = None,
        timeout_s: float | None = None,
    ) -> dict[int, StatusReply]:
        """Collect one status packet per (id, n_params) in ``expected``; ordered by arrival.

        request: the frame just sent, so that it is not taken as a reply when echoed.
        timeout_s: how long to wait for all of them (default ``self.timeout_s``) [s].
        """
        want = dict(expected)
        got: dict[int, StatusReply] = {}
        self._parser.reset()
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        bytes_left = sum(n + 6 for n in want.values())
        echo: ft.Packet | None = None
        while len(got) < len(want):
            if time.monotonic() > deadline:
                break
            try:
                chunk = self.port.read(max(1, min(bytes_left, 256)))
            except PORT_ERRORS as e:
                self.stats.port_errors += 1
                raise PortLostError(f"serial port failed while reading: {e}") from e
            if not chunk:
                continue  # pyserial read timeout; the deadline ends the wait
            for pkt in self._parser.feed(chunk):
                n_expected = want.get(pkt.servo_id)
                if request is not None and pkt == request and echo is None:
                    echo = pkt  # decided below: our request read back, or a look-alike reply
                elif pkt.code & 0x80:
                    self._drop("not_status", pkt)
                elif n_expected is None:
                    self._drop("id", pkt)
                elif len(pkt.params) != n_expected:
                    self._drop("length", pkt)
                elif pkt.servo_id in got:
                    self._drop("duplicate", pkt)
                else:
                    got[pkt.servo_id] = StatusReply(pkt.servo_id, pkt.code, pkt.params)
                    bytes_left -= n_expected + 6
                    continue
                bytes_left += len(pkt.params) + 6  # the dropped frame used up read budget
            bytes_left = max(bytes_left, 1)
        if echo is not None:
            # a status can equal the request byte for byte (READ of 2 bytes answered with
            # error 0x02 and data equal to address and length): when no other reply came from
            # that id, the look-alike was the reply
            if (
                echo.servo_id not in got
                and want.get(echo.servo_id) == len(echo.params)
                and not echo.code & 0x80
            ):
                got[echo.servo_id] = StatusReply(echo.servo_id, echo.code, echo.params)
            else:
                self._drop("echo", echo)
        self._sync_parser_stats()
        return got

    def transact(self, frame: bytes, expected: list[tuple[int, int]]) -> dict[int, StatusReply]:
        """Send ``frame`` and return the expected replies, retrying on timeout/corruption.

        expected: (servo id, number of reply params) per reply; [] for no reply.
        Raises DeviceTimeoutError (missing replies after all attempts), PortLostError.
        Status error bits are recorded in stats but not raised here.
        """
        self.stats.transactions += 1
        missing: list[int] = []
        request = ft.decode_frame(frame)
        name = _instruction_name(frame)
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats.retries += 1
                _bump(self.stats.retries_by_instruction, name)
                for servo_id in missing:
                    _bump(self.stats.retries_by_servo, servo_id)
            checksum_before = self._parser.n_checksum_errors
            self._send(frame)
            if not expected:
                return {}
            # a loaded host can delay the reply: each retry waits longer (1x, 2x, 3x, ...)
            got = self._receive(expected, request, self.timeout_s * (attempt + 1))
            missing = [i for i, _ in expected if i not in got]
            if not missing:
                for reply in got.values():
                    if reply.error:
                        self.stats.servo_errors += 1
                        _bump(self.stats.error_reports_by_servo, reply.servo_id)
                        self.stats.last_error_bits[reply.servo_id] = reply.error
                    else:
                        self.stats.last_error_bits.pop(reply.servo_id, None)
                return got
            corrupt = self._parser.n_checksum_errors > checksum_before
            self.stats.timeouts += 0 if corrupt else 1
            logger.debug(
                "attempt %d: no valid reply from %s (%s)",
                attempt + 1,
                missing,
                "corrupt" if corrupt else "timeout",
            )
        self.stats.failed_transactions += 1
        for servo_id in missing:
            _bump(self.stats.failures_by_servo, servo_id)
        logger.debug(
            "servos %s did not answer %s after %d attempts", missing, name, self.retries + 1
        )
        raise DeviceTimeoutError(
            f"servos {missing} did not answer {name} after {self.retries + 1} attempts: check "
            "power, wiring, ids and baud rate (STS3215 default 1 Mbps)"
        )

    # -- instructions -------------------------------------------------------------------------

    def ping(self, servo_id: int) -> StatusReply:
        return self.transact(ft.ping(servo_id), [(servo_id, 0)])[servo_id]

    def read(self, servo_id: int, address: int, n: int) -> StatusReply:
        return self.transact(ft.read(servo_id, address, n), [(servo_id, n)])[servo_id]

    def write(self, servo_id: int, address: int, data: bytes, *, reply: bool = True) -> None:
        """WRITE; waits for the status packet unless broadcast or ``reply`` is False."""
        expect = [(servo_id, 0)] if reply and servo_id != ft.BROADCAST_ID else []
        replies = self.transact(ft.write(servo_id, address, data), expect)
        self._raise_errors(replies)

    def reg_write(self, servo_id: int, address: int, data: bytes) -> None:
        expect = [(servo_id, 0)] if servo_id != ft.BROADCAST_ID else []
        self._raise_errors(self.transact(ft.reg_write(servo_id, address, data), expect))

    def action(self) -> None:
        self.transact(ft.action(), [])

    def sync_read(self, address: int, n: int, ids: tuple[int, ...]) -> dict[int, StatusReply]:
        return self.transact(ft.sync_read(address, n, list(ids)), [(i, n) for i in ids])

    def sync_write(self, address: int, n: int, data_by_id: dict[int, bytes]) -> None:
        self.transact(ft.sync_write(address, n, data_by_id), [])

    # -- registers by name --------------------------------------------------------------------

    def read_register(self, servo_id: int, name: str) -> int:
        """Read one STS3215 register by name; raises ServoError when error bits are set."""
        reg = _register(name)
        reply = self.read(servo_id, reg.address, reg.size)
        self._raise_errors({servo_id: reply})
        return ft.decode_register(reg, reply.data)

    def write_register(self, servo_id: int, name: str, value: int) -> None:
        reg = _register(name)
        self.write(servo_id, reg.address, ft.encode_register(reg, value))

    def sync_write_register(self, name: str, values: dict[int, int]) -> None:
        reg = _register(name)
        self.sync_write(
            reg.address, reg.size, {i: ft.encode_register(reg, v) for i, v in values.items()}
        )

    @staticmethod
    def _raise_errors(replies: dict[int, StatusReply]) -> None:
        for reply in replies.values():
            if reply.error:
                raise ServoError(reply.servo_id, reply.error)


def _register(name: str) -> ft.Register:
    try:
        return ft.STS3215_TABLE[name]
    except KeyError:
        raise ProtocolError(f"unknown STS3215 register {name!r}") from None


# --- scan --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ServoInfo:
    """A servo found on the bus: id, model number (STS3215 = 777), present position [ticks]."""

    servo_id: int
    model: int
    position: int
    error: int = 0


def scan_bus(
    bus: FeetechBus,
    ids: range | tuple[int, ...] = range(0, 253),
    *,
    timeout_s: float | None = None,
) -> list[ServoInfo]:
    """Ping each id once (no retries, ``timeout_s`` per id, default the bus's) and read the
    model and position of those that answer (with the bus's retries and timeout).

    An absent id is the normal answer here: it is not logged above debug level.
    """
    found: list[ServoInfo] = []
    saved = bus.retries, bus.timeout_s, getattr(bus.port, "timeout", None)
    ping_timeout = saved[1] if timeout_s is None else float(timeout_s)

    def pinging(on: bool) -> None:
        bus.retries = 0 if on else saved[0]
        bus.timeout_s = ping_timeout if on else saved[1]
        if saved[2] is not None:
            bus.port.timeout = min(saved[2], ping_timeout) if on else saved[2]

    try:
        for servo_id in ids:
            pinging(True)
            try:
                bus.ping(servo_id)
            except DeviceTimeoutError:
                continue
            pinging(False)
            model = bus.read(servo_id, 3, 2)
            pos = bus.read(servo_id, 56, 2)
            found.append(
                ServoInfo(
                    servo_id,
                    int.from_bytes(model.data, "little"),
                    ft.decode_sign_magnitude(int.from_bytes(pos.data, "little"), 15),
                    model.error | pos.error,
                )
            )
    finally:
        pinging(False)
    return found


def scan(
    port_url: str,
    ids: range | tuple[int, ...] = range(0, 253),
    baud: int = ft.DEFAULT_BAUDRATE,
    timeout_s: float = 0.01,
) -> list[ServoInfo]:
    """Open ``port_url``, list the servos that answer a PING among ``ids``, close the port.

    timeout_s: wait per pinged id [s] (what an absent id costs).
    """
    from oio_slam.hardware.transport import open_port

    port = open_port(port_url, baudrate=baud, timeout_s=max(timeout_s, 0.02))
    try:
        bus = FeetechBus(port, timeout_s=max(timeout_s, 0.02), retries=1)
        return scan_bus(bus, ids, timeout_s=timeout_s)
    finally:
        port.close()
