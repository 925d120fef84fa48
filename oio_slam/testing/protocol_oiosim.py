"""pyserial URL handler ``oiosim://NAME``: an in-process port onto a registered ByteDevice.

No thread and no pty (works on Windows): write() hands bytes to ``device.receive`` and queues
its answer; read() also collects ``device.poll()`` output until ``size`` bytes or the timeout.
Register a device with :func:`register` (oio_slam.hardware.transport adds this package to
``serial.protocol_handler_packages``). While ``device.present`` is False the port behaves as
an unplugged USB adapter: open, read and write raise SerialException.
"""

from __future__ import annotations

import threading
import time
import urllib.parse

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, to_bytes

from oio_slam.hardware.sim_device import ByteDevice

_DEVICES: dict[str, ByteDevice] = {}
_LOCK = threading.Lock()


def register(name: str, device: ByteDevice) -> str:
    """Make ``device`` reachable as ``oiosim://name``; returns the URL."""
    with _LOCK:
        _DEVICES[name.lower()] = device
    return f"oiosim://{name.lower()}"


def unregister(name: str) -> None:
    with _LOCK:
        _DEVICES.pop(name.lower(), None)


class Serial(SerialBase):
    """In-process serial port onto a registered simulated device."""

    def __init__(self, *args, **kwargs) -> None:
        self._device: ByteDevice | None = None
        self._rx = bytearray()
        self._rx_lock = threading.Lock()  # read and write may come from different threads
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        # pyserial is untyped: SerialBase sets is_open in its __init__
        if self.is_open:  # type: ignore[has-type]
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        parts = urllib.parse.urlsplit(self._port)
        if parts.scheme.lower() != "oiosim":
            raise SerialException(f"expected oiosim://NAME, got {self._port!r}")
        name = (parts.netloc or parts.path.lstrip("/")).lower()
        with _LOCK:
            device = _DEVICES.get(name)
        if device is None:
            raise SerialException(f"no simulated device registered as {name!r}")
        if not device.present:
            raise SerialException(f"[Errno 2] simulated device {name!r} is unplugged")
        self._device = device
        self._rx.clear()
        self.is_open = True

    def close(self) -> None:
        self.is_open = False
        self._device = None
        self._rx.clear()

    def _reconfigure_port(self) -> None:
        pass

    def _dev(self) -> ByteDevice:
        if not self.is_open or self._device is None:
            raise PortNotOpenError()
        if not self._device.present:
            raise SerialException(
                "device reports readiness to read but returned no data "
                "(device disconnected or multiple access on port?)"
            )
        return self._device

    @property
    def in_waiting(self) -> int:
        dev = self._dev()
        with self._rx_lock:
            self._rx += dev.poll()
            return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        dev = self._dev()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        while True:
            with self._rx_lock:
                self._rx += dev.poll()
                n = len(self._rx)
            if n >= size or self._timeout == 0:
                break
            if deadline is not None and time.monotonic() >= deadline:
                break
            time.sleep(0.0005)
            dev = self._dev()
        with self._rx_lock:
            out = bytes(self._rx[:size])
            del self._rx[:size]
        return out

    def write(self, data) -> int:
        dev = self._dev()
        data = to_bytes(data)
        reply = dev.receive(data)
        with self._rx_lock:
            self._rx += reply
        return len(data)

    def reset_input_buffer(self) -> None:
        self._dev()
        with self._rx_lock:
            self._rx.clear()

    def reset_output_buffer(self) -> None:
        self._dev()

    @property
    def out_waiting(self) -> int:
        return 0

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
