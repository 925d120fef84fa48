"""The fingertip sensor board's line protocol (docs/sensor-board-protocol.md), pure: no I/O.

One record per line, ASCII::

    $OIO,<TYPE>,<seq>,<t_mcu_us>,<field>,...*<CRC16 as 4 uppercase hex>\\r\\n

CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF; check value 0x29B1 for b"123456789") over the
bytes between '$' and '*'. seq and t_mcu_us are uint32 (t_mcu_us wraps every 71.6 min).
Records: H (hello), MOX, EC, TH, ERR. Host commands: ``$OIO,START*CRC``, ``$OIO,STOP*CRC``,
``$OIO,HELLO*CRC``. Integer fixed-point fields only (mV, nA, centi-units).

Also here: :class:`LineSplitter` (bytes -> lines, never raises), :class:`ClockUnwrapper`
(uint32 us -> float s) and :class:`ClockAligner` (board clock -> host clock by a lower-envelope
fit: t_host = t_board + d(t_board), d the line under every (t_board, t_host - t_board) point
that is highest at the mean board time, i.e. the lower convex hull's edge there).
"""

from __future__ import annotations

import binascii
import bisect
import math
from dataclasses import dataclass

from oio_slam.errors import ConfigError, ProtocolError

PROTOCOL_VERSION = 1
UINT32 = 1 << 32
MAX_LINE_BYTES = 256
COMMANDS = ("START", "STOP", "HELLO")


def crc16(body: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``body``."""
    return binascii.crc_hqx(body, 0xFFFF)


# --- records -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Hello:
    """Board identification: protocol version, firmware version, board id."""

    seq: int
    t_mcu_us: int
    protocol: int
    firmware: str
    board_id: str


@dataclass(frozen=True, slots=True)
class MoxRecord:
    """MOX sensor ``idx``: divider supply V_c [mV] and V_RL of each channel [mV]."""

    seq: int
    t_mcu_us: int
    idx: int
    vc_mv: int
    vrl_mv: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class EcRecord:
    """Electrochemical sensor ``idx``: potential-step id, time since the step [us], current [nA]."""

    seq: int
    t_mcu_us: int
    idx: int
    step_id: int
    t_since_step_us: int
    current_na: int


@dataclass(frozen=True, slots=True)
class ThRecord:
    """Temperature [centi-degC] and relative humidity [centi-%] beside sensor ``idx``."""

    seq: int
    t_mcu_us: int
    idx: int
    t_centi_c: int
    rh_centi_pct: int


@dataclass(frozen=True, slots=True)
class ErrRecord:
    """A board-side error report: code and short text."""

    seq: int
    t_mcu_us: int
    code: int
    text: str


Record = Hello | MoxRecord | EcRecord | ThRecord | ErrRecord


def _frame(body: str) -> bytes:
    raw = body.encode("ascii")
    return b"$" + raw + b"*" + f"{crc16(raw):04X}".encode("ascii") + b"\r\n"


def _check_text(s: str) -> str:
    if any(c in s for c in ",*$\r\n") or not s.isascii():
        raise ProtocolError(f"text field {s!r} must be ASCII without , * $ or newlines")
    return s


def encode_record(rec: Record) -> bytes:
    """Record -> one framed line (with CRC and CRLF)."""
    head = f"{rec.seq % UINT32},{rec.t_mcu_us % UINT32}"
    if isinstance(rec, Hello):
        body = f"H,{head},{rec.protocol},{_check_text(rec.firmware)},{_check_text(rec.board_id)}"
    elif isinstance(rec, MoxRecord):
        if not rec.vrl_mv:
            raise ProtocolError("a MOX record needs at least one V_RL channel")
        body = f"MOX,{head},{rec.idx},{rec.vc_mv}," + ",".join(str(int(v)) for v in rec.vrl_mv)
    elif isinstance(rec, EcRecord):
        body = f"EC,{head},{rec.idx},{rec.step_id},{rec.t_since_step_us},{rec.current_na}"
    elif isinstance(rec, ThRecord):
        body = f"TH,{head},{rec.idx},{rec.t_centi_c},{rec.rh_centi_pct}"
    elif isinstance(rec, ErrRecord):
        body = f"ERR,{head},{rec.code},{_check_text(rec.text)}"
    else:
        raise ProtocolError(f"not a board record: {rec!r}")
    return _frame("OIO," + body)


def encode_command(command: str) -> bytes:
    """Host -> board command line (START, STOP or HELLO)."""
    if command not in COMMANDS:
        raise ProtocolError(f"unknown board command {command!r}; one of {COMMANDS}")
    return _frame(f"OIO,{command}")


def _body(line: bytes) -> bytes:
    """Check framing and CRC; return the bytes between '$' and '*'."""
    line = bytes(line).rstrip(b"\r\n")
    if not line.startswith(b"$"):
        raise ProtocolError(f"line does not start with '$': {line[:20]!r}")
    star = line.rfind(b"*")
    if star < 0 or len(line) - star != 5:
        raise ProtocolError(f"line has no '*XXXX' checksum: {line[-8:]!r}")
    body, crc_txt = line[1:star], line[star + 1 :]
    try:
        crc = int(crc_txt.decode("ascii"), 16)
    except (UnicodeDecodeError, ValueError) as e:
        raise ProtocolError(f"checksum {crc_txt!r} is not 4 hex digits") from e
    if crc != crc16(body):
        raise ProtocolError(f"CRC mismatch: line says {crc:04X}, body gives {crc16(body):04X}")
    return body


def _ints(fields: list[str], what: str) -> list[int]:
    try:
        return [int(f, 10) for f in fields]
    except ValueError as e:
        raise ProtocolError(f"{what}: non-integer field in {fields}") from e


def _u32(value: int, what: str) -> int:
    if not 0 <= value < UINT32:
        raise ProtocolError(f"{what} {value} is not a uint32")
    return value


def decode_command(line: bytes) -> str:
    """Board side: a framed command line -> 'START' | 'STOP' | 'HELLO'."""
    try:
        parts = _body(line).decode("ascii").split(",")
    except UnicodeDecodeError as e:
        raise ProtocolError("command line is not ASCII") from e
    if len(parts) != 2 or parts[0] != "OIO" or parts[1] not in COMMANDS:
        raise ProtocolError(f"not a board command: {parts}")
    return parts[1]


def decode_record(line: bytes) -> Record:
    """One line (with or without CRLF) -> Record. Raises ProtocolError on anything malformed."""
    try:
        parts = _body(line).decode("ascii").split(",")
    except UnicodeDecodeError as e:
        raise ProtocolError("line is not ASCII") from e
    if len(parts) < 4 or parts[0] != "OIO":
        raise ProtocolError(f"expected '$OIO,<TYPE>,<seq>,<t_mcu_us>,...', got {parts[:4]}")
    kind = parts[1]
    seq, t_us = _ints(parts[2:4], kind)
    _u32(seq, "seq")
    _u32(t_us, "t_mcu_us")
    rest = parts[4:]
    if kind == "H":
        if len(rest) != 3:
            raise ProtocolError(f"H record needs 3 fields, got {len(rest)}")
        (protocol,) = _ints(rest[:1], kind)
        return Hello(seq, t_us, protocol, rest[1], rest[2])
    if kind == "MOX":
        if len(rest) < 3:
            raise ProtocolError(f"MOX record needs idx, V_c and >= 1 V_RL, got {len(rest)} fields")
        v = _ints(rest, kind)
        return MoxRecord(seq, t_us, v[0], v[1], tuple(v[2:]))
    if kind == "EC":
        if len(rest) != 4:
            raise ProtocolError(f"EC record needs 4 fields, got {len(rest)}")
        idx, step, dt_us, cur = _ints(rest, kind)
        if dt_us < 0:
            raise ProtocolError(f"EC time since step must be >= 0, got {dt_us}")
        return EcRecord(seq, t_us, idx, step, dt_us, cur)
    if kind == "TH":
        if len(rest) != 3:
            raise ProtocolError(f"TH record needs 3 fields, got {len(rest)}")
        idx, t_c, rh = _ints(rest, kind)
        return ThRecord(seq, t_us, idx, t_c, rh)
    if kind == "ERR":
        if len(rest) != 2:
            raise ProtocolError(f"ERR record needs 2 fields, got {len(rest)}")
        (code,) = _ints(rest[:1], kind)
        return ErrRecord(seq, t_us, code, rest[1])
    raise ProtocolError(f"unknown record type {kind!r}")


# --- byte stream -> lines ----------------------------------------------------------------------


class LineSplitter:
    """Split a byte stream into lines at LF. Never raises.

    Lines longer than ``max_line`` are dropped and counted (``n_overlong``); the partial tail
    is kept until its LF arrives (``pending``).
    """

    def __init__(self, max_line: int = MAX_LINE_BYTES) -> None:
        self.max_line = max_line
        self._buf = bytearray()
        self._skipping = False
        self.n_overlong = 0

    @property
    def pending(self) -> bytes:
        return bytes(self._buf)

    def feed(self, data: bytes) -> list[bytes]:
        """Return complete lines (LF included) in order."""
        out: list[bytes] = []
        start = 0
        while True:
            nl = data.find(b"\n", start)
            if nl < 0:
                if not self._skipping:
                    self._buf += data[start:]
                    if len(self._buf) > self.max_line:
                        self._buf.clear()
                        self._skipping = True
                        self.n_overlong += 1
                break
            if self._skipping:
                self._skipping = False
            else:
                self._buf += data[start : nl + 1]
                if len(self._buf) > self.max_line + 2:
                    self.n_overlong += 1
                else:
                    out.append(bytes(self._buf))
                self._buf.clear()
            start = nl + 1
        return out


# --- clocks ------------------------------------------------------------------------------------


class ClockUnwrapper:
    """uint32 microsecond counter -> monotonically unwrapped seconds.

    A drop of more than half the range is a wrap; a smaller step back is counted
    (``n_backwards``) and returned as is (the aligner then sees the board time go back).
    """

    def __init__(self) -> None:
        self._last: int | None = None
        self._wraps = 0
        self.n_backwards = 0

    def reset(self) -> None:
        self._last = None
        self._wraps = 0

    def unwrap(self, t_us: int) -> float:
        if not 0 <= t_us < UINT32:
            raise ProtocolError(f"board time {t_us} is not a uint32")
        if self._last is not None and t_us < self._last:
            if self._last - t_us > UINT32 // 2:
                self._wraps += 1
            else:
                self.n_backwards += 1
        self._last = t_us
        return (self._wraps * UINT32 + t_us) * 1e-6


class ClockAligner:
    """Online board -> host clock map from (t_board_s, t_host_s) pairs, lower-envelope fit.

    Each host stamp is the true time plus a delay >= 0 (USB, scheduling); the fit is the line
    below every point that is highest at the mean board time. Its slope (skew) is clamped to
    ``max_skew`` (falls back to the minimum offset). Board time going back resets the fit.
    """

    def __init__(self, max_skew: float = 1e-3) -> None:
        if not max_skew >= 0:
            raise ConfigError(f"max_skew must be >= 0, got {max_skew}")
        self.max_skew = max_skew
        self.reset()
        self.n_resets = 0

    def reset(self) -> None:
        self._x0: float | None = None
        self._hx: list[float] = []
        self._hd: list[float] = []
        self._sum_x = 0.0
        self._n = 0

    @property
    def n_points(self) -> int:
        return self._n

    def add(self, t_board_s: float, t_host_s: float) -> None:
        if not (math.isfinite(t_board_s) and math.isfinite(t_host_s)):
            return
        if self._x0 is None:
            self._x0 = t_board_s
            self._d0 = t_host_s - t_board_s
        x = t_board_s - self._x0
        d = (t_host_s - t_board_s) - self._d0
        hx, hd = self._hx, self._hd
        if hx and x < hx[-1]:
            self.n_resets += 1
            self.reset()
            self.add(t_board_s, t_host_s)
            return
        self._sum_x += x
        self._n += 1
        if hx and x == hx[-1]:
            if d >= hd[-1]:
                return
            hx.pop()
            hd.pop()
        while len(hx) >= 2:
            cross = (hx[-1] - hx[-2]) * (d - hd[-2]) - (hd[-1] - hd[-2]) * (x - hx[-2])
            if cross > 0:
                break
            hx.pop()
            hd.pop()
        hx.append(x)
        hd.append(d)

    def fit(self) -> tuple[float, float]:
        """(offset_s, skew): t_host = t_board + offset_s + skew * (t_board - t_board_first)."""
        if self._x0 is None:
            raise ProtocolError("no clock points yet")
        hx, hd = self._hx, self._hd
        if len(hx) == 1:
            return self._d0 + hd[0], 0.0
        xm = self._sum_x / self._n
        k = min(max(bisect.bisect_right(hx, xm), 1), len(hx) - 1)
        slope = (hd[k] - hd[k - 1]) / (hx[k] - hx[k - 1])
        if abs(slope) > self.max_skew:
            return self._d0 + min(hd), 0.0
        return self._d0 + hd[k - 1] - slope * hx[k - 1], slope

    def to_host(self, t_board_s: float) -> float:
        """Board time [s] -> host time [s] under the current fit."""
        offset, skew = self.fit()
        return t_board_s + offset + skew * (t_board_s - (self._x0 or 0.0))


def fit_lower_envelope(t_board_s, t_host_s, max_skew: float = 1e-3) -> tuple[float, float]:
    """Offline fit over whole arrays: (offset_s, skew) as in ClockAligner.fit (first point x0)."""
    aligner = ClockAligner(max_skew)
    for b, h in zip(t_board_s, t_host_s, strict=True):
        aligner.add(float(b), float(h))
    return aligner.fit()
