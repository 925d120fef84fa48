"""SimBoard: a simulated fingertip sensor board that streams real $OIO lines (a ByteDevice).

It waits for the host's START (pyserial's open() flushes input, so a board that talks first
loses its first lines), answers with a hello line, then on every poll() turns the samples
``sample_source()`` returns (oio_slam.types.SensorSample, the world's side) into lines:
a TH line when a sensor's T/RH changed, then MOX (V_RL in mV) or EC (current in nA). The board
clock is t_mcu_us = clock_offset_us + t_s * 1e6 * (1 + drift_ppm * 1e-6) mod 2**32, from each
sample's time, so it wraps and drifts on request. Fault knobs: corrupt / drop / garbage the
next N lines or with a probability (injected Generator); ``stream_before_start``;
disappear()/reappear().
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import ConfigError, ProtocolError
from oio_slam.hardware import board as bp
from oio_slam.hardware.sim_device import SimDeviceBase
from oio_slam.types import SensorSample

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, kw_only=True)
class SimBoardConfig:
    """Identity and clock of the simulated board. vc_mv: MOX divider supply [mV]."""

    board_id: str = "sim"
    firmware: str = "0.1.0"
    clock_offset_us: int = 0
    drift_ppm: float = 0.0
    vc_mv: int = 5000

    def __post_init__(self) -> None:
        if not 0 <= self.clock_offset_us < bp.UINT32:
            raise ConfigError(f"clock_offset_us must be a uint32, got {self.clock_offset_us}")
        if not (math.isfinite(self.drift_ppm) and abs(self.drift_ppm) < 1e5):
            raise ConfigError(f"drift_ppm must be finite and small, got {self.drift_ppm}")
        if self.vc_mv <= 0:
            raise ConfigError(f"vc_mv must be > 0, got {self.vc_mv}")


@dataclass(slots=True)
class BoardFaults:
    """Mutable fault knobs; ``*_next`` count down per line, ``p_*`` draw from rng."""

    corrupt_next: int = 0
    drop_next: int = 0
    garbage_next: int = 0
    p_corrupt: float = 0.0
    p_drop: float = 0.0
    p_garbage: float = 0.0
    #: misbehave like a board that streams from power-up, without waiting for START
    stream_before_start: bool = False


class SimBoard(SimDeviceBase):
    """Simulated sensor board. sample_source: returns the samples taken since its last call."""

    def __init__(
        self,
        sample_source: Callable[[], list[SensorSample]],
        config: SimBoardConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        super().__init__()
        self.sample_source = sample_source
        self.config = config or SimBoardConfig()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.faults = BoardFaults()
        self.streaming = False
        self._seq = 0
        self._t_last_us = self.config.clock_offset_us
        self._rx = bp.LineSplitter()
        self._th_sent: dict[int, tuple[int, int]] = {}
        self.n_lines = 0
        self.n_faults_injected = 0
        self.commands: list[str] = []

    def t_mcu_us(self, t_s: float) -> int:
        c = self.config
        return int(c.clock_offset_us + round(t_s * 1e6 * (1.0 + c.drift_ppm * 1e-6))) % bp.UINT32

    def _next_seq(self) -> int:
        s = self._seq
        self._seq = (self._seq + 1) % bp.UINT32
        return s

    def hello_line(self) -> bytes:
        return bp.encode_record(
            bp.Hello(
                self._next_seq(),
                self._t_last_us,
                bp.PROTOCOL_VERSION,
                self.config.firmware,
                self.config.board_id,
            )
        )

    # -- ByteDevice ---------------------------------------------------------------------------

    def receive(self, data: bytes) -> bytes:
        with self.lock:
            if not self.present:
                return b""
            out = bytearray()
            for line in self._rx.feed(data):
                try:
                    cmd = bp.decode_command(line)
                except ProtocolError as e:
                    logger.debug("sim board: bad command %r: %s", line, e)
                    out += bp.encode_record(
                        bp.ErrRecord(self._next_seq(), self._t_last_us, 1, "BAD_COMMAND")
                    )
                    continue
                self.commands.append(cmd)
                if cmd == "START":
                    if self.faults.stream_before_start and not self.streaming:
                        # lines such a board had already sent when START reached it
                        for sample in self.sample_source():
                            for line in self.lines_for(sample):
                                out += self._apply_faults(line)
                    self.streaming = True
                    self._th_sent.clear()
                    out += self.hello_line()
                elif cmd == "STOP":
                    self.streaming = False
                else:
                    out += self.hello_line()
            return bytes(out)

    def poll(self) -> bytes:
        with self.lock:
            if not (self.present and (self.streaming or self.faults.stream_before_start)):
                return b""
            out = bytearray()
            for sample in self.sample_source():
                for line in self.lines_for(sample):
                    out += self._apply_faults(line)
            return bytes(out)

    def on_replug(self) -> None:
        self.streaming = False  # a power-cycled board waits for START again
        self._rx = bp.LineSplitter()

    # -- encoding -----------------------------------------------------------------------------

    def lines_for(self, s: SensorSample) -> list[bytes]:
        """The line(s) a board sends for one sample (TH first when T/RH changed)."""
        t_us = self.t_mcu_us(s.t_s)
        self._t_last_us = t_us
        lines = []
        if math.isfinite(s.temperature_c) and math.isfinite(s.humidity_pct):
            th = (round(s.temperature_c * 100), round(s.humidity_pct * 100))
            if self._th_sent.get(s.sensor_id) != th:
                self._th_sent[s.sensor_id] = th
                lines.append(
                    bp.encode_record(bp.ThRecord(self._next_seq(), t_us, s.sensor_id, *th))
                )
        rec: bp.MoxRecord | bp.EcRecord
        if s.kind == "mox":
            rec = bp.MoxRecord(
                self._next_seq(), t_us, s.sensor_id, self.config.vc_mv, (round(s.value * 1000.0),)
            )
        elif s.kind == "ec":
            rec = bp.EcRecord(
                self._next_seq(),
                t_us,
                s.sensor_id,
                max(s.step_id, 0),
                max(0, round(s.t_step_s * 1e6)) if math.isfinite(s.t_step_s) else 0,
                round(s.value * 1e9),
            )
        else:
            raise ConfigError(f"SimBoard cannot encode sensor kind {s.kind!r}")
        lines.append(bp.encode_record(rec))
        self.n_lines += len(lines)
        return lines

    def _apply_faults(self, line: bytes) -> bytes:
        f = self.faults

        if self._fault_hit("drop_next", f.p_drop):
            self.n_faults_injected += 1
            return b""
        if self._fault_hit("corrupt_next", f.p_corrupt):
            self.n_faults_injected += 1
            k = int(self.rng.integers(1, max(2, len(line) - 7)))
            b = bytearray(line)
            b[k] = ord("0") + (b[k] - ord("0") + 1) % 10 if chr(b[k]).isdigit() else ord("#")
            line = bytes(b)
        if self._fault_hit("garbage_next", f.p_garbage):
            self.n_faults_injected += 1
            junk = bytes(self.rng.integers(0, 256, size=12, dtype=np.uint8)).replace(b"\n", b"?")
            line = junk + b"\r\n" + line
        return line
