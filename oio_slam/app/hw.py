"""The ``oio-slam hw`` commands: ``scan``, ``health`` and ``sim``.

Each command is a function with typed arguments that writes its table to ``out`` and returns
the exit status (0 ok, 1 a clean error or an out-of-range servo); errors that a person must
act on are raised as OioSlamError and printed as one line by the CLI.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from oio_slam.errors import DeviceError, DeviceTimeoutError

ALL_IDS = tuple(range(0, 253))


# --- hw scan -------------------------------------------------------------------------------------


def format_scan(found: Sequence, n_pinged: int, port: str, baud: int) -> str:
    """The scan table (one row per servo) and one summary line."""
    from oio_slam.hardware.feetech import describe_status
    from oio_slam.hardware.health import model_name

    rows = [f"{'id':>3}  {'model':<16}  {'position':>8}  status"]
    for s in found:
        model = f"{s.model} ({model_name(s.model)})"
        rows.append(f"{s.servo_id:>3}  {model:<16}  {s.position:>8}  {describe_status(s.error)}")
    ids = ",".join(str(s.servo_id) for s in found) or "none"
    rows.append(
        f"{len(found)} servo(s) answered on {port} at {baud} baud "
        f"(ids {ids}; {n_pinged} ids pinged)"
    )
    return "\n".join(rows)


def scan(
    port: str,
    *,
    ids: Sequence[int] = ALL_IDS,
    baud: int = 1_000_000,
    timeout_s: float = 0.01,
    out: TextIO,
    err: TextIO,
) -> int:
    """Ping ``ids`` on ``port``; print the servos found. 1 when none answered.

    timeout_s: wait per id [s]; an absent id costs this much, a present one answers in ~1 ms.
    """
    from oio_slam.hardware.bus import scan as scan_bus

    found = scan_bus(port, ids=tuple(ids), baud=baud, timeout_s=timeout_s)
    if not found:
        print(
            format_scan(found, len(ids), port, baud).splitlines()[-1]
            + ": check power, wiring and the baud rate",
            file=err,
        )
        return 1
    print(format_scan(found, len(ids), port, baud), file=out)
    return 0


# --- hw health -----------------------------------------------------------------------------------


def format_health(
    healths: Sequence, missing: Sequence[int] = (), expected_model: int | None = 777
) -> tuple[str, bool]:
    """(table, all_ok): one row per servo, its problems in the last column."""
    from oio_slam.hardware.feetech import describe_status

    head = (
        f"{'id':>3}  {'model':>5}  {'fw':>5}  {'position':>8}  {'voltage':>13}  "
        f"{'temp':>9}  {'load':>7}  {'current':>8}  {'errors':<8}  problems"
    )
    rows = [head]
    ok = not missing
    for h in healths:
        problems = h.problems(expected_model)
        ok &= not problems
        volts = f"{h.voltage_v:4.1f} V {h.min_voltage_v:.0f}-{h.max_voltage_v:.0f}"
        temp = f"{h.temperature_c:3.0f}/{h.max_temperature_c:.0f} C"
        rows.append(
            f"{h.servo_id:>3}  {h.model:>5}  {h.firmware_text:>5}  {h.position:>8}  {volts:>13}  "
            f"{temp:>9}  {h.load_pct:6.1f}%  {h.current_ma:5.0f} mA  "
            f"{describe_status(h.status):<8}  {'; '.join(problems) or 'ok'}"
        )
    for i in missing:
        rows.append(
            f"{i:>3}  {'-':>5}  {'-':>5}  {'-':>8}  {'-':>13}  {'-':>9}  {'-':>7}  "
            f"{'-':>8}  {'-':<8}  no reply"
        )
    return "\n".join(rows), ok


def health(
    port: str,
    *,
    ids: Sequence[int] | None = None,
    baud: int = 1_000_000,
    timeout_s: float = 0.02,
    watch_s: float | None = None,
    count: int | None = None,
    expected_model: int | None = 777,
    out: TextIO,
    err: TextIO,
) -> int:
    """Print each servo's health; 1 when one is out of its own EEPROM limits or reports errors.

    ids: None scans 0-252 first. watch_s: refresh every watch_s seconds until Ctrl-C (or
    ``count`` tables); the status is that of the last table.
    """
    from oio_slam.hardware.bus import FeetechBus, scan_bus
    from oio_slam.hardware.health import read_health
    from oio_slam.hardware.transport import open_port

    port_obj = open_port(port, baudrate=baud, timeout_s=timeout_s)
    try:
        bus = FeetechBus(port_obj, timeout_s=timeout_s, retries=1)
        if ids is None:
            ids = [s.servo_id for s in scan_bus(bus, ALL_IDS, timeout_s=0.01)]
            if not ids:
                print(
                    f"no servo answered on {port} at {baud} baud: check power, wiring and "
                    "the baud rate",
                    file=err,
                )
                return 1
        clear = watch_s is not None and out.isatty()
        n = 0
        while True:
            healths, missing = [], []
            for i in ids:
                try:
                    healths.append(read_health(bus, i))
                except DeviceTimeoutError:
                    missing.append(i)
            table, ok = format_health(healths, missing, expected_model)
            if clear:
                out.write("\x1b[H\x1b[J")
            stamp = f"{time.strftime('%H:%M:%S')}  " if watch_s is not None else ""
            print(
                f"{stamp}{port}: {len(healths)} servo(s), "
                f"{'all in range' if ok else 'OUT OF RANGE'}",
                file=out,
            )
            print(table, file=out)
            out.flush()
            n += 1
            if watch_s is None or (count is not None and n >= count):
                return 0 if ok else 1
            try:
                time.sleep(watch_s)
            except KeyboardInterrupt:
                return 0 if ok else 1
    finally:
        port_obj.close()


# --- hw sim --------------------------------------------------------------------------------------


class _RealTimeWorld:
    """A SimWorld stepped to the wall clock by a thread; its nose samples queue for the board."""

    def __init__(self, seed: int, lock: threading.RLock) -> None:
        from oio_slam.sim.world import SimWorld

        self.world = SimWorld(seed=seed)
        self.lock = lock
        self._pending: list = []
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="hw-sim-world", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        dt = self.world.dt_s
        while not self._stop.wait(dt):
            with self.lock:
                self.world.clock.sleep_until(time.monotonic() - self._t0)
                self._pending.extend(self.world.nose.read())

    def samples(self) -> list:
        with self.lock:
            out, self._pending = self._pending, []
        return out


def sim(
    *,
    seed: int = 0,
    calibration: Path | None = None,
    out: TextIO,
    ready: threading.Event | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Serve a simulated SO-101 servo bus and sensor board on two ptys until Ctrl-C.

    The servos follow a SimWorld arm stepped in real time and the board streams that world's
    sensor readings, so ``run --arm serial://ARM --nose serial://NOSE`` seeks its source.
    Prints ``arm: /dev/pts/N`` and ``nose: /dev/pts/M``. ready / stop: for callers in-process.
    """
    import sys

    if not sys.platform.startswith(("linux", "darwin")):
        raise DeviceError(
            "hw sim needs POSIX ptys (Linux/macOS); on Windows use oiosim:// "
            "URLs from oio_slam.testing.protocol_oiosim"
        )
    from oio_slam.hardware.calibration import ArmCalibration
    from oio_slam.hardware.sim_board import SimBoard
    from oio_slam.hardware.sim_servo import sim_bus_for_arm
    from oio_slam.testing.pty import PtyDevice

    cal = (
        ArmCalibration.from_lerobot_json(calibration)
        if calibration is not None
        else ArmCalibration()
    )
    lock = threading.RLock()
    world = _RealTimeWorld(seed, lock)
    bus = sim_bus_for_arm(world.world.arm, cal, world_lock=lock)
    board = SimBoard(world.samples)
    stop = stop or threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        with PtyDevice(bus, name="arm") as arm_pty, PtyDevice(board, name="nose") as nose_pty:
            world.start()
            print(f"arm: {arm_pty.tty_path}", file=out)
            print(f"nose: {nose_pty.tty_path}", file=out)
            out.flush()
            if ready is not None:
                ready.set()
            try:
                while not stop.wait(0.2):
                    pass
            except KeyboardInterrupt:
                pass
            world.stop()
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0
