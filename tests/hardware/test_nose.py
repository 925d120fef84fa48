"""SerialNose over real pyserial against SimBoard (pty and oiosim://), with faults."""

from __future__ import annotations

import math
import threading
import time

import pytest

from oio_slam.devices import Nose
from oio_slam.errors import DeviceError, DeviceTimeoutError
from oio_slam.hardware import board as bp
from oio_slam.hardware.bus import PortLostError
from oio_slam.hardware.nose import SerialNose, SerialNoseConfig
from oio_slam.hardware.sim_board import SimBoard, SimBoardConfig
from oio_slam.hardware.sim_device import SimDeviceBase
from oio_slam.types import SensorSample

pytestmark = pytest.mark.timeout(60)

CFG = SerialNoseConfig(reconnect_interval_s=0.05, reconnect_timeout_s=3.0, hello_timeout_s=2.0)


class Feed:
    """A sample source the test pushes into (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._q: list[SensorSample] = []

    def push(self, *samples: SensorSample) -> None:
        with self._lock:
            self._q.extend(samples)

    def __call__(self) -> list[SensorSample]:
        with self._lock:
            out, self._q = self._q, []
        return out


def mox(t, i=0, v=1.234, tc=25.0, rh=40.0):
    return SensorSample(t_s=t, sensor_id=i, kind="mox", value=v, temperature_c=tc, humidity_pct=rh)


def ec(t, i=1, a=2.5e-7, step=3, ts=0.5):
    return SensorSample(t_s=t, sensor_id=i, kind="ec", value=a, t_step_s=ts, step_id=step)


def collect(nose, n, timeout_s=3.0):
    out = []
    t_end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < t_end:
        out += nose.read()
        time.sleep(0.002)
    return out


@pytest.fixture
def feed():
    return Feed()


def make(serve, feed, config=None, nose_cfg=CFG, rng=None):
    board = SimBoard(feed, config, rng=rng)
    nose = SerialNose(serve(board), nose_cfg)
    return board, nose


def test_contract_and_fields(serve, feed):
    board, nose = make(serve, feed)
    with nose:
        assert isinstance(nose, Nose)
        assert nose.hello is not None and nose.hello.board_id == "sim"
        assert board.commands == ["START"]
        feed.push(ec(0.0, a=-3e-8), mox(0.01), ec(0.02), mox(0.03, v=0.5, tc=26.5, rh=41.25))
        got = collect(nose, 4)
        assert [s.kind for s in got] == ["ec", "mox", "ec", "mox"]
        assert got[0].value == pytest.approx(-3e-8) and math.isnan(got[0].temperature_c)
        assert got[1].value == pytest.approx(1.234) and got[1].temperature_c == 25.0
        assert got[1].humidity_pct == 40.0 and got[1].step_id == -1
        assert got[2].t_step_s == pytest.approx(0.5) and got[2].step_id == 3
        assert got[3].temperature_c == 26.5 and got[3].humidity_pct == 41.25
        assert all(b.t_s >= a.t_s for a, b in zip(got, got[1:], strict=False))
        assert nose.read() == []
    assert board.commands[-1] == "STOP"


def test_raw_lines_kept_including_corrupt(serve, feed):
    raw_cb = []
    board = SimBoard(feed)
    nose = SerialNose(serve(board), CFG, on_raw=lambda t, b: raw_cb.append(b))
    with nose:
        board.faults.corrupt_next = 1
        nan = math.nan
        feed.push(mox(0.0, tc=nan), mox(0.01, tc=nan), mox(0.02, tc=nan))
        got = collect(nose, 2)
        time.sleep(0.05)
        assert len(got) == 2 and nose.stats.crc_errors == 1
        raw = nose.drain_raw()
    lines = [b for _, b in raw]
    assert lines == raw_cb
    assert len(lines) == 1 + 3  # hello, 3 MOX (one corrupt)
    assert sum(1 for b in lines if b.startswith(b"$OIO,H,")) == 1
    assert all(t2 >= t1 for (t1, _), (t2, _) in zip(raw, raw[1:], strict=False))


def test_dropped_lines_are_seq_gaps(serve, feed):
    board, nose = make(serve, feed)
    with nose:
        feed.push(mox(0.0))
        collect(nose, 1)
        board.faults.drop_next = 2
        feed.push(mox(0.01), mox(0.02), mox(0.03), mox(0.04))
        got = collect(nose, 2)
        assert [s.t_s for s in got] == sorted(s.t_s for s in got) and len(got) == 2
        assert nose.stats.seq_gaps == 1 and nose.stats.lost_records == 2


def test_garbage_is_counted_and_skipped(serve, feed):
    board, nose = make(serve, feed, rng=None)
    with nose:
        board.faults.garbage_next = 3
        feed.push(mox(0.0), mox(0.01), mox(0.02), mox(0.03))
        assert len(collect(nose, 4)) == 4
        assert nose.stats.crc_errors + nose.stats.parse_errors == 3


def test_clock_wrap_and_drift(serve, feed):
    cfg = SimBoardConfig(clock_offset_us=bp.UINT32 - 150_000, drift_ppm=200.0)
    board, nose = make(serve, feed, cfg)
    with nose:
        t0 = time.monotonic()
        k = 0
        got = []
        while time.monotonic() - t0 < 0.6:  # the board clock wraps 0.15 s in
            t = time.monotonic() - t0
            while k * 0.01 <= t:
                feed.push(mox(k * 0.01))
                k += 1
            got += nose.read()
            time.sleep(0.003)
        got += collect(nose, k - len(got), 1.0)
        assert len(got) == k
        ts = [s.t_s for s in got]
        assert all(b > a for a, b in zip(ts, ts[1:], strict=False))  # unwrapped, monotonic
        assert nose._unwrap._wraps == 1
        # spacing stays ~10 ms through the wrap (aligned to the host clock, drift removed)
        gaps = [b - a for a, b in zip(ts, ts[1:], strict=False)]
        assert max(gaps) < 0.02 and min(gaps) > 0.0


def test_hello_timeout(serve):
    class Mute(SimDeviceBase):
        def receive(self, data):
            return b""

        def poll(self):
            return b""

    with pytest.raises(DeviceTimeoutError, match="hello"):
        SerialNose(serve(Mute()), SerialNoseConfig(hello_timeout_s=0.2))


def test_port_disappears_and_comes_back(serve, feed):
    board, nose = make(serve, feed)
    with nose:
        feed.push(mox(0.0))
        assert len(collect(nose, 1)) == 1
        board.disappear()
        t_end = time.monotonic() + 3
        while nose.stats.port_losses == 0 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert nose.stats.port_losses == 1
        board.reappear()
        t_end = time.monotonic() + 3
        while nose.stats.reconnects == 0 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert nose.stats.reconnects == 1
        # the host restarted the stream; the board's thread reads the command asynchronously
        t_end = time.monotonic() + 3
        while board.commands.count("START") < 2 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert board.commands.count("START") == 2
        feed.push(mox(1.0), ec(1.01))
        assert len(collect(nose, 2)) == 2
        assert nose.stats.board_restarts == 0


def test_port_gone_for_good(serve, feed):
    board, nose = make(
        serve, feed, nose_cfg=SerialNoseConfig(reconnect_interval_s=0.05, reconnect_timeout_s=0.2)
    )
    with nose:
        board.disappear()
        with pytest.raises(PortLostError):
            t_end = time.monotonic() + 3
            while time.monotonic() < t_end:
                nose.read()
                time.sleep(0.01)
        assert isinstance(nose._error, DeviceError)


def test_board_err_records_and_missing_channel(serve, feed):
    board, nose = make(serve, feed, nose_cfg=SerialNoseConfig(mox_channel=2))
    with nose:
        nose._port.write(b"$OIO,REBOOT*0000\r\n")  # the board answers ERR,1,BAD_COMMAND
        feed.push(mox(0.0, tc=math.nan))  # one channel only: channel 2 is missing
        t_end = time.monotonic() + 3
        while (
            nose.stats.board_errors == 0 or nose.stats.parse_errors == 0
        ) and time.monotonic() < t_end:
            nose.read()
            time.sleep(0.01)
        assert nose.stats.board_errors == 1 and nose.stats.parse_errors == 1
        assert nose.read() == []


def test_board_streaming_before_start_is_a_counted_drop(serve_sim, feed):
    """Records before the hello are not samples (their clock is not anchored); raw is kept."""
    board = SimBoard(feed)
    board.faults.stream_before_start = True
    feed.push(mox(0.0), mox(0.01), mox(0.02))  # in flight when START reaches the board
    nose = SerialNose(serve_sim(board), CFG)
    with nose:
        feed.push(mox(0.03), mox(0.04))
        got = collect(nose, 2)
        time.sleep(0.05)
        assert len(got) + len(nose.read()) == 2
        assert nose.stats.before_hello == 4 and nose.stats.samples == 2  # TH + 3 MOX
        assert got[0].temperature_c == 25.0  # TH is sent again after START
        lines = [b for _, b in nose.drain_raw()]
    assert sum(1 for b in lines if b.startswith(b"$OIO,MOX,")) == 5  # nothing received is lost
    assert sum(1 for b in lines if b.startswith(b"$OIO,H,")) == 1
