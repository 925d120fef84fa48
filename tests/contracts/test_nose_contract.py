"""The Nose contract against SimNose and against SerialNose over the simulated board.

Both read the same simulated sensors: SerialNose gets them through SimBoard's $OIO lines.
"""

from __future__ import annotations

import threading
import time

import pytest

from contracts.nose_contract import NoseContract
from oio_slam.hardware.nose import SerialNose, SerialNoseConfig
from oio_slam.hardware.sim_board import SimBoard
from oio_slam.sim.scenario import default_scenario
from oio_slam.sim.world import SimWorld
from oio_slam.types import SensorSample

pytestmark = pytest.mark.timeout(60)

KINDS = ("mox", "ec")


def _world(kind: str) -> SimWorld:
    return SimWorld(default_scenario(kind), seed=5)


def _advance(world: SimWorld, seconds: float) -> None:
    world.clock.sleep_until(world.clock.now() + seconds)


@pytest.mark.parametrize("kind", KINDS)
class TestSimNose(NoseContract):
    @pytest.fixture
    def nose(self, kind):
        self.kind = kind
        self.world = _world(kind)
        yield self.world.nose
        self.world.close()

    def collect(self, nose, seconds):
        out = []
        for _ in range(round(seconds / 0.5)):
            _advance(self.world, 0.5)
            out.append(nose.read())
        return out


class _Feed:
    """Samples handed to the board's thread (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._q: list[SensorSample] = []

    def push(self, samples: list[SensorSample]) -> None:
        with self._lock:
            self._q.extend(samples)

    def __call__(self) -> list[SensorSample]:
        with self._lock:
            out, self._q = self._q, []
        return out


@pytest.mark.parametrize("kind", KINDS)
class TestSerialNose(NoseContract):
    @pytest.fixture
    def nose(self, kind, serve):
        self.kind = kind
        self.world = _world(kind)
        self.feed = _Feed()
        n = SerialNose(serve(SimBoard(self.feed)), SerialNoseConfig(hello_timeout_s=2.0))
        yield n
        n.close()
        self.world.close()

    def collect(self, nose, seconds):
        _advance(self.world, seconds)
        sent = self.world.nose.read()
        self.feed.push(sent)
        out, n = [], 0
        t_end = time.monotonic() + 3.0
        while n < len(sent) and time.monotonic() < t_end:
            time.sleep(0.01)
            batch = nose.read()
            n += len(batch)
            out.append(batch)
        assert n == len(sent), f"{len(sent)} samples sent through the board, {n} read"
        return out
