"""PtyDevice: serve a ByteDevice on a pseudo-terminal so real pyserial can open it.

Rules (each one bites otherwise): the slave is made raw right after openpty (a cooked pty
echoes, buffers lines, swallows XOFF/^C and maps CR); the slave fd stays open in here for the
whole life of the device so the client may close and reopen the port (EIO on the master,
which happens when no slave fd is open, is treated as EOF); a select loop thread moves bytes,
and the device's output waits in a queue while the pty is full, so that a client that stops
reading (one that has exited) never stops the device from reading its last command.

The client opens ``path``, a symlink to the current /dev/pts/N (like /dev/serial/by-id/...).
When the device's ``present`` goes False the pty is torn down (the client's reads and writes
fail) and the symlink removed; when it comes back a new pty is made and the symlink updated.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import sys
import tempfile
import threading
import tty

from oio_slam.errors import DeviceError
from oio_slam.hardware.sim_device import ByteDevice

logger = logging.getLogger(__name__)


class PtyDevice:
    """Serve ``device`` on a pty; a context manager. ``path`` is what pyserial opens.

    tick_s: poll period of the select loop [s] (how often ``device.poll()`` runs).
    """

    def __init__(self, device: ByteDevice, *, name: str = "dev", tick_s: float = 0.002) -> None:
        if not sys.platform.startswith(("linux", "darwin")):
            raise DeviceError("PtyDevice needs a POSIX pty (Linux/macOS); use oiosim:// instead")
        self.device = device
        self.tick_s = tick_s
        self._dir = tempfile.mkdtemp(prefix="oio-pty-")
        self.path = os.path.join(self._dir, name)
        self._master: int | None = None
        self._slave: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.n_rx_bytes = 0
        self.n_tx_bytes = 0
        self.n_ptys = 0
        self._idle = threading.Condition()
        self._out = bytearray()  # device output the pty has not taken yet
        self._idle_passes = 0  # loop passes that found nothing to read

    @property
    def tty_path(self) -> str:
        """The current /dev/pts/N behind ``path`` (it changes when the device is replugged)."""
        if self._slave is None:
            raise DeviceError(f"{self.path}: the simulated device is unplugged")
        return os.ttyname(self._slave)

    # -- pty lifecycle ------------------------------------------------------------------------

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        self.n_ptys += 1
        logger.debug("pty %s -> %s", self.path, os.ttyname(slave))

    def _close_pty(self) -> None:
        if os.path.lexists(self.path):
            os.unlink(self.path)
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        self._out.clear()  # what an unplugged line had not sent is lost

    def start(self) -> PtyDevice:
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name=f"pty-{self.path}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_pty()
        with contextlib.suppress(OSError):
            os.rmdir(self._dir)

    def drain(self, timeout_s: float = 30.0) -> None:
        """Wait until the device has received every byte written to the pty before this call
        (the loop found the pty empty twice since, so a pass that began after the call saw
        it empty). A client's last command, e.g. one a process sent just before it exited, is
        then in the device's state, however busy the machine. DeviceError after timeout_s."""
        with self._idle:
            n = self._idle_passes
            if not self._idle.wait_for(lambda: self._idle_passes >= n + 2, timeout_s):
                raise DeviceError(f"pty {self.path}: not drained within {timeout_s} s")

    def __enter__(self) -> PtyDevice:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- loop ---------------------------------------------------------------------------------

    def _send(self) -> None:
        """Write what the pty takes of the device's pending output (never blocks: a client
        that does not read, e.g. one that has exited, cannot stop the device from reading)."""
        while self._out and self._master is not None:
            try:
                n = os.write(self._master, self._out)
            except BlockingIOError:
                return  # the pty is full: the rest goes when the client reads
            except OSError as e:
                if e.errno == errno.EIO:
                    self._out.clear()  # no reader: bytes are lost as on an unplugged line
                    return
                raise
            self.n_tx_bytes += n
            del self._out[:n]

    def _passed_idle(self) -> None:
        with self._idle:
            self._idle_passes += 1
            self._idle.notify_all()

    def _run(self) -> None:
        while not self._stop.is_set():
            present = self.device.present
            if not present and self._master is not None:
                logger.debug("pty %s: device unplugged", self.path)
                self._close_pty()
            elif present and self._master is None:
                self._open_pty()
            if self._master is None:
                self._passed_idle()
                self._stop.wait(self.tick_s)
                continue
            writing = [self._master] if self._out else []
            try:
                ready, _, _ = select.select([self._master], writing, [], self.tick_s)
            except (OSError, ValueError):
                continue
            if self._master in ready:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError as e:
                    if e.errno != errno.EIO:
                        logger.warning("pty %s read failed: %s", self.path, e)
                    data = b""  # EIO: no slave open, i.e. EOF for now
                    self._stop.wait(self.tick_s)
                if data:
                    self.n_rx_bytes += len(data)
                    self._out += self.device.receive(data) or b""
            else:
                self._passed_idle()
            self._out += self.device.poll() or b""
            self._send()


def main(argv: list[str] | None = None) -> int:
    """``python -m oio_slam.testing.pty [--ids 1-5]``: serve a simulated SO-101 bus on a pty
    and print its path (then e.g. ``oio-slam hw scan --port PATH``); Ctrl-C to stop."""
    import argparse
    import time

    from oio_slam.hardware.cli import parse_ids
    from oio_slam.hardware.sim_servo import SimServoBus

    parser = argparse.ArgumentParser(prog="python -m oio_slam.testing.pty")
    parser.add_argument("--ids", default="1-5")
    args = parser.parse_args(argv)
    with PtyDevice(SimServoBus(parse_ids(args.ids)), name="so101") as pty:
        sys.stdout.write(f"{pty.path}\n")
        sys.stdout.flush()
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
