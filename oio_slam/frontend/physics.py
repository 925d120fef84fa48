"""Re-export of :mod:`oio_slam.models.sensors` (the sensor physics moved there); kept for one
release."""

from oio_slam.models.sensors import (  # noqa: F401
    FARADAY_C_PER_MOL,
    EcParams,
    MoxParams,
    Topology,
    cottrell_concentration,
    cottrell_current,
    cottrell_slope,
    env_factor,
    mox_concentration,
    mox_resistance,
    mox_resistance_from_voltage,
    mox_voltage,
)
