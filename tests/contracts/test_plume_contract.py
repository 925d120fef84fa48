"""The world protocol against the built-in plumes (puff, steady), the recorded plume, and a
plume wrapped in CheckedPlume as SimWorld wraps an external one."""

from __future__ import annotations

import pytest

from contracts.plume_contract import PlumeContract
from oio_slam.sim import recorded
from oio_slam.sim.loader import CheckedPlume
from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import build_plume

pytestmark = pytest.mark.timeout(60)


class TestPuffPlume(PlumeContract):
    def make(self, seed):
        return build_plume(load_scenario("default"), seed)


class TestSteadyPlume(PlumeContract):
    def make(self, seed):
        scenario = load_scenario("steady")
        assert scenario.plume_model == "steady"
        return build_plume(scenario, seed)


class TestRecordedPlume(PlumeContract):
    def make(self, seed):
        return recorded.factory(seed)


class TestCheckedPlume(PlumeContract):
    def make(self, seed):
        return CheckedPlume(build_plume(load_scenario("default"), seed), name="checked puff")
