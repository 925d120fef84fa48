"""Fixtures: simulated devices reached through real pyserial (pty pair or oiosim://)."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import pytest

from oio_slam.hardware.sim_device import ByteDevice
from oio_slam.testing import protocol_oiosim
from oio_slam.testing.pty import PtyDevice

DATA = Path(__file__).parent / "data"
_names = itertools.count()
TRANSPORTS = ["oiosim"] + (["pty"] if sys.platform.startswith(("linux", "darwin")) else [])


class Serve:
    """serve(device) -> URL, torn down at the end of the test."""

    def __init__(self, transport: str) -> None:
        self.transport = transport
        self._ptys: list[PtyDevice] = []
        self._names: list[str] = []

    def __call__(self, device: ByteDevice) -> str:
        if self.transport == "pty":
            pty = PtyDevice(device, name=f"d{next(_names)}").start()
            self._ptys.append(pty)
            return pty.path
        name = f"test{next(_names)}"
        self._names.append(name)
        return protocol_oiosim.register(name, device)

    def close(self) -> None:
        for p in self._ptys:
            p.stop()
        for n in self._names:
            protocol_oiosim.unregister(n)


@pytest.fixture(params=TRANSPORTS)
def serve(request):
    s = Serve(request.param)
    yield s
    s.close()


@pytest.fixture
def serve_pty():
    if "pty" not in TRANSPORTS:
        pytest.skip("no pty on this platform")
    s = Serve("pty")
    yield s
    s.close()


@pytest.fixture
def serve_sim():
    s = Serve("oiosim")
    yield s
    s.close()
