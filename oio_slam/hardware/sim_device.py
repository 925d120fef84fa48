"""The byte-level interface every simulated device implements.

A transport (oio_slam.testing.pty.PtyDevice, or the in-process ``oiosim://`` URL handler)
moves bytes between a pyserial client and a device:

- ``receive(data)``: bytes the host wrote; returns the bytes the device answers right away;
- ``poll()``: bytes the device sends on its own (a streaming board), b"" if none;
- ``present``: False while the device is "unplugged" (the transport makes the port vanish).

Both calls may come from a transport thread: implementations guard their state with a lock.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np


@runtime_checkable
class ByteDevice(Protocol):
    present: bool

    def receive(self, data: bytes) -> bytes: ...

    def poll(self) -> bytes: ...


class SimDeviceBase:
    """Lock and plug state shared by the simulated devices."""

    #: set by the subclass: its fault switches (one-shot counters read by name) and its draws
    faults: Any
    rng: np.random.Generator

    def _fault_hit(self, counter: str, prob: float) -> bool:
        """Whether the fault named ``counter`` fires now: a pending one-shot count on
        ``self.faults`` (decremented), or a random draw with probability ``prob``."""
        n = getattr(self.faults, counter)
        if n > 0:
            setattr(self.faults, counter, n - 1)
            return True
        return prob > 0 and bool(self.rng.random() < prob)

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.present = True
        self.n_unplugs = 0

    def disappear(self) -> None:
        """Unplug: the port vanishes until reappear()."""
        with self.lock:
            if self.present:
                self.n_unplugs += 1
            self.present = False

    def reappear(self) -> None:
        with self.lock:
            self.present = True
            self.on_replug()

    def on_replug(self) -> None:
        """Hook: what a device does at power-up after a replug."""
