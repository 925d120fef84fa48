"""The simulated world: plume models, sensor models, the simulated arm, scenarios.

Public names are exported lazily (importing ``oio_slam.sim.plume_base`` stays cheap):

    from oio_slam.sim import SimWorld, Scenario, load_scenario, default_scenario
    from oio_slam.sim import PuffPlume, SteadyPlume, PlumeSource, load_plume_factory
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "PlumeModel": "oio_slam.sim.plume_base",
    "PlumeSource": "oio_slam.sim.plumes",
    "PuffPlume": "oio_slam.sim.plumes",
    "PuffPlumeConfig": "oio_slam.sim.plumes",
    "SteadyPlume": "oio_slam.sim.plumes",
    "SteadyPlumeConfig": "oio_slam.sim.plumes",
    "CheckedPlume": "oio_slam.sim.loader",
    "load_plume_factory": "oio_slam.sim.loader",
    "validate_plume": "oio_slam.sim.loader",
    "MoxSensorConfig": "oio_slam.sim.sensors",
    "EcSensorConfig": "oio_slam.sim.sensors",
    "NoseConfig": "oio_slam.sim.sensors",
    "SimNose": "oio_slam.sim.sensors",
    "SimArm": "oio_slam.sim.arm",
    "Scenario": "oio_slam.sim.scenario",
    "SourcePlacement": "oio_slam.sim.scenario",
    "ProtocolConfig": "oio_slam.sim.scenario",
    "load_scenario": "oio_slam.sim.scenario",
    "default_scenario": "oio_slam.sim.scenario",
    "builtin_scenarios": "oio_slam.sim.scenario",
    "SimWorld": "oio_slam.sim.world",
    "SimClock": "oio_slam.sim.world",
    "WorldTruth": "oio_slam.sim.world",
    "build_plume": "oio_slam.sim.world",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'oio_slam.sim' has no attribute {name!r}")
