"""SerialNose: the fingertip sensor board as an oio_slam.devices.Nose.

A reader thread reads the port, splits lines, stamps each with the host clock, keeps the raw
bytes for the trial log (``drain_raw()`` or an ``on_raw`` callback: nothing received is lost,
corrupt lines included), parses records and turns them into SensorSamples:

- MOX -> kind "mox", value = V_RL of channel ``mox_channel`` [V];
- EC  -> kind "ec", value = current [A], t_step_s, step_id;
- T/RH from the latest TH record of the same sensor index (nan before the first).

Sample times: the board clock (uint32 us, unwrapped) mapped to the host clock by the online
lower-envelope fit (board.ClockAligner), so t_s is the measurement time plus the smallest
transport delay seen, not the jittery arrival time. Bad lines are counted and logged, never
raised. A lost port is reopened (the board is sent START again); a board that restarts (a new
hello line) resets the clock map. Records before the first hello (a board that streams
before START) are counted in ``NoseStats.before_hello`` and dropped; their raw lines are kept.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from oio_slam.errors import ConfigError, DeviceError, DeviceTimeoutError, ProtocolError
from oio_slam.hardware import board as bp
from oio_slam.hardware.bus import PortLostError
from oio_slam.hardware.transport import PORT_ERRORS, open_port
from oio_slam.types import SensorSample

logger = logging.getLogger(__name__)

#: what the read loop takes for a lost port
_READ_ERRORS: tuple[type[BaseException], ...] = (*PORT_ERRORS, TypeError, AttributeError)


@dataclass(frozen=True, slots=True, kw_only=True)
class SerialNoseConfig:
    """Port and parsing settings. hello_timeout_s: how long to wait for the board's H line."""

    baudrate: int = 115_200
    read_timeout_s: float = 0.02
    mox_channel: int = 0
    hello_timeout_s: float = 2.0
    reconnect_timeout_s: float = 10.0
    reconnect_interval_s: float = 0.2
    max_skew: float = 1e-3
    keep_raw: bool = True

    def __post_init__(self) -> None:
        if self.baudrate <= 0:
            raise ConfigError(f"baudrate must be > 0, got {self.baudrate}")
        if not self.read_timeout_s > 0 or not self.hello_timeout_s > 0:
            raise ConfigError("read_timeout_s and hello_timeout_s must be > 0")
        if self.mox_channel < 0:
            raise ConfigError(f"mox_channel must be >= 0, got {self.mox_channel}")
        if self.reconnect_timeout_s < 0 or not self.reconnect_interval_s > 0:
            raise ConfigError("reconnect_timeout_s must be >= 0 and reconnect_interval_s > 0")


@dataclass(slots=True)
class NoseStats:
    """SerialNose counters (mutable)."""

    bytes: int = 0
    lines: int = 0
    records: int = 0
    samples: int = 0
    crc_errors: int = 0
    parse_errors: int = 0
    overlong_lines: int = 0
    seq_gaps: int = 0
    lost_records: int = 0
    board_errors: int = 0
    hellos: int = 0
    board_restarts: int = 0
    port_losses: int = 0
    reconnects: int = 0
    clock_backwards: int = 0
    #: records that arrived before the board's first hello line (a board streaming before
    #: START): not turned into samples (their clock is not anchored), raw bytes kept
    before_hello: int = 0


class SerialNose:
    """An oio_slam.devices.Nose over a serial line speaking the $OIO protocol.

    clock: host trial time [s] (e.g. a Clock's ``now``); default time.monotonic() since start.
    on_raw: called from the reader thread with (t_host_s, line bytes) for every line.
    """

    def __init__(
        self,
        url: str,
        config: SerialNoseConfig | None = None,
        clock: Callable[[], float] | None = None,
        on_raw: Callable[[float, bytes], None] | None = None,
    ) -> None:
        self.url = url
        self.config = config or SerialNoseConfig()
        t0 = time.monotonic()
        self._clock = clock or (lambda: time.monotonic() - t0)
        self._on_raw = on_raw
        self.stats = NoseStats()
        self.hello: bp.Hello | None = None
        self._lock = threading.Lock()
        self._samples: list[SensorSample] = []
        self._raw: list[tuple[float, bytes]] = []
        self._th: dict[int, tuple[float, float]] = {}
        self._splitter = bp.LineSplitter()
        self._unwrap = bp.ClockUnwrapper()
        self.aligner = bp.ClockAligner(self.config.max_skew)
        self._last_seq: int | None = None
        self._error: DeviceError | None = None
        self._expect_hello = True
        self._stop = threading.Event()
        self._hello_event = threading.Event()
        self._port = self._open_and_start()
        self._thread = threading.Thread(target=self._run, name=f"nose-{url}", daemon=True)
        self._thread.start()
        if not self._hello_event.wait(self.config.hello_timeout_s):
            self.close()
            raise DeviceTimeoutError(
                f"no hello line from the sensor board on {url} within "
                f"{self.config.hello_timeout_s} s: check the port, the baud rate "
                f"({self.config.baudrate}) and that the firmware speaks $OIO"
            )

    # -- Nose protocol ------------------------------------------------------------------------

    def read(self) -> list[SensorSample]:
        """All samples parsed since the previous call, oldest first."""
        with self._lock:
            out, self._samples = self._samples, []
        if not out and self._error is not None:
            raise self._error
        return out

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        with contextlib.suppress(Exception):  # the port may be gone
            self._port.write(bp.encode_command("STOP"))
        if threading.current_thread() is not self._thread and self._thread.is_alive():
            self._thread.join(timeout=1.0)
        pending = self._splitter.pending
        if pending:
            self._keep_raw(self._clock(), pending)
        with contextlib.suppress(Exception):
            self._port.close()

    # -- extra API ----------------------------------------------------------------------------

    def drain_raw(self) -> list[tuple[float, bytes]]:
        """Every received line since the previous call as (t_host_s, bytes), oldest first."""
        with self._lock:
            out, self._raw = self._raw, []
        return out

    def __enter__(self) -> SerialNose:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reader thread ------------------------------------------------------------------------

    def _open_and_start(self):
        port = open_port(
            self.url,
            baudrate=self.config.baudrate,
            timeout_s=self.config.read_timeout_s,
            dtr=False,
            rts=False,
        )
        try:
            port.write(bp.encode_command("START"))
        except PORT_ERRORS as e:
            port.close()
            raise PortLostError(f"cannot write START to {self.url}: {e}") from e
        return port

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                n = self._port.in_waiting
                data = self._port.read(max(1, min(n, 4096)))
            except _READ_ERRORS as e:
                if self._stop.is_set():
                    return
                self.stats.port_losses += 1
                logger.error("sensor board port %s lost: %s; reconnecting", self.url, e)
                if not self._reconnect():
                    return
                continue
            if data:
                self._feed(data)

    def _reconnect(self) -> bool:
        pending = self._splitter.pending
        if pending:
            self._keep_raw(self._clock(), pending)
        self._splitter = bp.LineSplitter()
        with contextlib.suppress(Exception):
            self._port.close()
        deadline = time.monotonic() + self.config.reconnect_timeout_s
        last: Exception | None = None
        while not self._stop.is_set():
            try:
                self._expect_hello = True
                self._port = self._open_and_start()
                self.stats.reconnects += 1
                logger.warning("sensor board port %s reconnected", self.url)
                return True
            except DeviceError as e:
                last = e
            if time.monotonic() >= deadline:
                self._error = PortLostError(
                    f"sensor board port {self.url} is gone and did not come back within "
                    f"{self.config.reconnect_timeout_s} s ({last}); replug it and restart"
                )
                logger.error("%s", self._error)
                return False
            self._stop.wait(self.config.reconnect_interval_s)
        return False

    def _keep_raw(self, t_host: float, line: bytes) -> None:
        if self._on_raw is not None:
            try:
                self._on_raw(t_host, line)
            except Exception:  # noqa: BLE001 - a logger bug must not kill the reader
                logger.exception("on_raw callback failed")
        if self.config.keep_raw:
            with self._lock:
                self._raw.append((t_host, line))

    def _feed(self, data: bytes) -> None:
        self.stats.bytes += len(data)
        before = self._splitter.n_overlong
        lines = self._splitter.feed(data)
        self.stats.overlong_lines += self._splitter.n_overlong - before
        for line in lines:
            t_host = self._clock()
            self.stats.lines += 1
            self._keep_raw(t_host, line)
            self._handle_line(t_host, line)

    def _handle_line(self, t_host: float, line: bytes) -> None:
        try:
            rec = bp.decode_record(line)
        except ProtocolError as e:
            if "CRC" in str(e):
                self.stats.crc_errors += 1
            else:
                self.stats.parse_errors += 1
            logger.debug("dropped board line %r: %s", line[:80], e)
            return
        self.stats.records += 1
        if isinstance(rec, bp.Hello):
            self._on_hello(rec)
        elif self.hello is None:
            self.stats.before_hello += 1
            if self.stats.before_hello == 1:
                logger.warning(
                    "sensor board streams before START (no hello yet): dropping its "
                    "records until the hello line; raw lines are kept"
                )
            return
        self._track_seq(rec.seq)
        backwards = self._unwrap.n_backwards
        t_board = self._unwrap.unwrap(rec.t_mcu_us)
        self.stats.clock_backwards += self._unwrap.n_backwards - backwards
        self.aligner.add(t_board, t_host)
        if isinstance(rec, bp.ThRecord):
            self._th[rec.idx] = (rec.t_centi_c / 100.0, rec.rh_centi_pct / 100.0)
        elif isinstance(rec, bp.ErrRecord):
            self.stats.board_errors += 1
            logger.warning("sensor board error %d: %s", rec.code, rec.text)
        elif isinstance(rec, (bp.MoxRecord, bp.EcRecord)):
            sample = self._to_sample(rec, self.aligner.to_host(t_board))
            if sample is not None:
                self.stats.samples += 1
                with self._lock:
                    self._samples.append(sample)

    def _on_hello(self, rec: bp.Hello) -> None:
        self.stats.hellos += 1
        if rec.protocol != bp.PROTOCOL_VERSION:
            logger.warning(
                "board speaks protocol %d, this host %d", rec.protocol, bp.PROTOCOL_VERSION
            )
        if self.hello is not None and not self._expect_hello:
            self.stats.board_restarts += 1
            logger.warning("sensor board said hello again (restart?): resetting its clock map")
        self._expect_hello = False
        self.hello = rec
        self._unwrap.reset()
        self.aligner.reset()
        self._last_seq = None
        self._hello_event.set()

    def _track_seq(self, seq: int) -> None:
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) % bp.UINT32
            if 0 < gap < bp.UINT32 // 2:
                self.stats.seq_gaps += 1
                self.stats.lost_records += gap
                logger.debug("board seq gap: %d records lost", gap)
        self._last_seq = seq

    def _to_sample(self, rec, t_s: float) -> SensorSample | None:
        t_c, rh = self._th.get(rec.idx, (math.nan, math.nan))
        if isinstance(rec, bp.MoxRecord):
            if self.config.mox_channel >= len(rec.vrl_mv):
                self.stats.parse_errors += 1
                logger.debug("MOX record has no channel %d", self.config.mox_channel)
                return None
            return SensorSample(
                t_s=t_s,
                sensor_id=rec.idx,
                kind="mox",
                value=rec.vrl_mv[self.config.mox_channel] * 1e-3,
                temperature_c=t_c,
                humidity_pct=rh,
            )
        return SensorSample(
            t_s=t_s,
            sensor_id=rec.idx,
            kind="ec",
            value=rec.current_na * 1e-9,
            temperature_c=t_c,
            humidity_pct=rh,
            t_step_s=rec.t_since_step_us * 1e-6,
            step_id=rec.step_id,
        )
