"""The Nose contract (oio_slam.devices.Nose), run against every implementation.

A subclass provides the ``nose`` fixture (an open nose whose sensors are of kind
``self.kind``) and :meth:`NoseContract.collect`, which lets the sensors measure for a while and
returns what each read() call gave meanwhile.
"""

from __future__ import annotations

import math

import pytest

from oio_slam.devices import Nose
from oio_slam.types import SensorSample


def _nan_or_finite(x: float) -> bool:
    return math.isnan(x) or math.isfinite(x)


class NoseContract:
    """Base class of the Nose contract tests; subclasses name themselves ``Test...``."""

    #: sensor kind of the fingertip ("mox" or "ec"); subclasses parametrise it
    kind: str = "mox"

    @pytest.fixture
    def nose(self) -> Nose:
        raise NotImplementedError("a contract subclass provides the nose fixture")

    def collect(self, nose: Nose, seconds: float) -> list[list[SensorSample]]:
        """Let the sensors measure for ``seconds``; every read() result meanwhile, in order."""
        raise NotImplementedError

    def test_is_a_nose(self, nose):
        assert isinstance(nose, Nose)

    def test_read_gives_samples_oldest_first(self, nose):
        batches = self.collect(nose, 2.0)
        for b in batches:
            assert isinstance(b, list | tuple)
            assert all(isinstance(s, SensorSample) for s in b)
        samples = [s for b in batches for s in b]
        assert len(samples) >= 10, f"2 s of sensing gave {len(samples)} samples"
        t = [s.t_s for s in samples]
        assert all(math.isfinite(x) for x in t)
        assert all(b >= a for a, b in zip(t, t[1:], strict=False)), t

    def test_fields_follow_the_sample_documentation(self, nose):
        samples = [s for b in self.collect(nose, 2.0) for s in b]
        assert samples
        for s in samples:
            assert s.kind == self.kind
            assert isinstance(s.sensor_id, int) and s.sensor_id >= 0
            assert math.isfinite(s.value), s  # a reading is a number; missing T/RH is NaN
            assert _nan_or_finite(s.temperature_c) and _nan_or_finite(s.humidity_pct), s
            if s.kind == "ec":
                assert math.isfinite(s.t_step_s) and s.t_step_s >= 0.0, s
                assert s.step_id >= 0, s
            else:
                assert math.isnan(s.t_step_s) and s.step_id == -1, s
        assert any(math.isfinite(s.temperature_c) for s in samples), "no T/RH at all"

    def test_a_sample_is_read_once(self, nose):
        first = [s for b in self.collect(nose, 1.0) for s in b]
        assert first
        assert list(nose.read()) == []

    def test_close_is_idempotent(self, nose):
        self.collect(nose, 0.5)
        nose.close()
        nose.close()
        left = nose.read()
        assert isinstance(left, list | tuple)
