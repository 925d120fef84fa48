"""A software emergency stop: a key in the terminal that ends a run at once.

:class:`EStop` watches a file descriptor (the terminal ``oio-slam run`` was started from) in a
thread. On a terminal the stop keys are ``q`` and space, read one at a time (the terminal is
put in cbreak mode: no Enter needed, Ctrl-C still works; its settings are restored when the
watch ends). On a pipe, where keys only arrive with Enter, a line (or a ``q`` or space in it)
stops the run; a pipe is watched only when asked (``mode="stdin"``), since a run whose input
is a pipe usually does not expect one.

A stop interrupts the main thread the way Ctrl-C does (SIGINT), so the run unwinds through the
same path: the arm's torque goes off, the sensor board is stopped and the trial log is closed;
the caller then sees :attr:`EStop.triggered` and ends with an
:class:`~oio_slam.errors.EStopError`
instead of the Ctrl-C exit.

The stop does not rest on that signal alone: a run's waits (the hardware clock's
``sleep_until``, a simulated run's progress) call :meth:`EStop.check`, which raises the same
KeyboardInterrupt once the stop has fired, so a signal that is lost (handled while the main
thread runs a finaliser, where Python only prints the exception) still ends the run within one
wait.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import signal
import sys
import threading
import time
from typing import Literal

from oio_slam.errors import ConfigError, EStopError

logger = logging.getLogger(__name__)

__all__ = ["ESTOP_MODES", "EStop", "EStopError", "EStopMode"]

#: auto: watch a terminal only; stdin: watch stdin even when it is a pipe; off: never.
ESTOP_MODES = ("auto", "stdin", "off")
EStopMode = Literal["auto", "stdin", "off"]
_KEYS = b"qQ "
_POLL_S = 0.05


def _fileno(stream: object) -> int | None:
    try:
        return int(stream.fileno())  # type: ignore[attr-defined]
    except (AttributeError, OSError, ValueError):  # no stream, or a captured one
        return None


class EStop:
    """Watch ``stream`` (default: sys.stdin) for the stop key; a context manager.

    mode: one of :data:`ESTOP_MODES`. ``active``: whether a watch is running.
    ``triggered``: what stopped the run (e.g. "'q' pressed"), or None.
    """

    def __init__(self, mode: EStopMode = "auto", stream: object | None = None) -> None:
        if mode not in ESTOP_MODES:
            raise ConfigError(f"--estop must be one of {', '.join(ESTOP_MODES)}, got {mode!r}")
        self.mode = mode
        self._fd = _fileno(sys.stdin if stream is None else stream)
        self._is_tty = self._fd is not None and os.isatty(self._fd)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._saved_tty: list | None = None
        self._t0 = time.monotonic()
        self._fired = threading.Event()
        self.triggered: str | None = None
        self.triggered_after_s: float | None = None

    @property
    def active(self) -> bool:
        return self._thread is not None

    @property
    def hint(self) -> str:
        """What to press, for the person at the terminal ('' when not watching)."""
        if not self.active:
            return ""
        return "press q or space to stop" if self._is_tty else "send a line on stdin to stop"

    def start(self) -> EStop:
        """Begin watching (nothing happens when the mode and the stream say not to)."""
        watch = self.mode == "stdin" or (self.mode == "auto" and self._is_tty)
        if self.mode == "off" or self._fd is None or not watch or self._thread is not None:
            return self
        if threading.current_thread() is not threading.main_thread():
            logger.warning("e-stop: not watching (a stop interrupts the main thread only)")
            return self
        if self._is_tty:
            import termios
            import tty

            try:
                self._saved_tty = termios.tcgetattr(self._fd)
                tty.setcbreak(self._fd)
            except termios.error as e:
                logger.warning("e-stop: cannot set the terminal to read keys (%s)", e)
                return self
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._watch, name="oio-estop", daemon=True)
        self._thread.start()
        logger.info("e-stop armed: %s", self.hint)
        return self

    def check(self) -> None:
        """Raise KeyboardInterrupt (what the stop's SIGINT raises) once the stop has fired."""
        if self._fired.is_set():
            raise KeyboardInterrupt(f"emergency stop ({self.triggered})")

    def wait(self, timeout_s: float) -> None:
        """Sleep up to timeout_s [s]; :meth:`check` when the stop fires or the time is up."""
        self._fired.wait(max(0.0, timeout_s))
        self.check()

    def stop(self) -> None:
        """End the watch and restore the terminal. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._saved_tty is not None and self._fd is not None:
            import termios

            with contextlib.suppress(termios.error):
                termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved_tty)
            self._saved_tty = None

    def __enter__(self) -> EStop:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _watch(self) -> None:
        fd = self._fd
        assert fd is not None  # start() watches only a stream with a descriptor
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], _POLL_S)
                if not ready:
                    continue
                data = os.read(fd, 64)
            except OSError as e:
                logger.debug("e-stop: stdin closed (%s): no longer watching", e)
                return
            if not data:  # end of input: nothing more can come
                logger.debug("e-stop: end of stdin: no longer watching")
                return
            key = next((bytes([b]) for b in data if b in _KEYS), None)
            if key is None and not self._is_tty and b"\n" in data:
                key = b"\n"
            if key is not None:
                self._trigger(key)
                return

    def _trigger(self, key: bytes) -> None:
        names = {b" ": "space pressed", b"\n": "a line received on stdin"}
        self.triggered = names.get(key, f"{key.decode()!r} pressed")
        self.triggered_after_s = time.monotonic() - self._t0
        logger.warning("e-stop: %s: stopping the run", self.triggered)
        os.kill(os.getpid(), signal.SIGINT)  # wakes the main thread even in a sleep
        # after the signal, so that a delivered signal unwinds the run before a wait sees this
        self._fired.set()
