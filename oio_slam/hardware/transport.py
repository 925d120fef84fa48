"""Opening serial ports by URL (the only place besides oio_slam.testing that imports pyserial).

Accepted: ``serial:///dev/ttyACM0`` (our scheme, stripped to the device path), plain device
paths (``/dev/serial/by-id/...`` is best: ttyACM0/1 can swap between boots), and every pyserial
URL (``socket://``, ``loop://``, ``spy://``, ``hwgrep://``), plus ``oiosim://NAME`` for an
in-process simulated device registered with :mod:`oio_slam.testing.protocol_oiosim`.
"""

from __future__ import annotations

import logging

import serial

from oio_slam.errors import ConfigError, DeviceError

logger = logging.getLogger(__name__)

_HANDLER_PACKAGE = "oio_slam.testing"

try:  # termios.error is not an OSError: pyserial lets it escape from tcflush on a vanished tty
    import termios

    _TERMIOS_ERRORS: tuple[type[BaseException], ...] = (termios.error,)
except ImportError:  # Windows
    _TERMIOS_ERRORS = ()

#: What a pyserial call raises when the port fails underneath it (USB unplugged).
PORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, *_TERMIOS_ERRORS)

#: what opening a port raises on a bad target
_OPEN_ERRORS: tuple[type[BaseException], ...] = (*PORT_ERRORS, ValueError)


def _register_handlers() -> None:
    if _HANDLER_PACKAGE not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(_HANDLER_PACKAGE)


def normalize_url(url: str) -> str:
    """``serial:///dev/x`` -> ``/dev/x``; anything else unchanged."""
    if not isinstance(url, str) or not url:
        raise ConfigError(f"a port URL must be a non-empty string, got {url!r}")
    if url.lower().startswith("serial://"):
        path = url[len("serial://") :]
        if not path:
            raise ConfigError(f"{url!r} names no device; use e.g. serial:///dev/ttyACM0")
        return path
    return url


def open_port(
    url: str,
    *,
    baudrate: int,
    timeout_s: float,
    exclusive: bool = True,
    dtr: bool | None = None,
    rts: bool | None = None,
) -> serial.SerialBase:
    """Open ``url`` and return the pyserial object.

    timeout_s: read timeout [s] (a read returns b"" or a short result when it expires).
    dtr / rts: when not None, set before opening (avoids resetting Arduino/ESP32 boards).
    Raises DeviceError when the port cannot be opened.
    """
    _register_handlers()
    target = normalize_url(url)
    if not (timeout_s >= 0):
        raise ConfigError(f"timeout_s must be >= 0, got {timeout_s}")
    try:
        port = serial.serial_for_url(
            target,
            baudrate=baudrate,
            timeout=timeout_s,
            write_timeout=max(timeout_s, 0.5),
            do_not_open=True,
        )
        if exclusive and isinstance(port, serial.Serial) and "://" not in target:
            port.exclusive = True
        if dtr is not None:
            port.dtr = dtr
        if rts is not None:
            port.rts = rts
        port.open()
    except _OPEN_ERRORS as e:
        raise DeviceError(
            f"cannot open serial port {url!r}: {e}. Check the cable, the path "
            "(prefer /dev/serial/by-id/...) and that you may use it (Linux: the dialout group)."
        ) from e
    logger.info("opened %s at %d baud", url, baudrate)
    return port
