"""The two fingertip sensors: averaged reading and the paper's belief-map uncertainty window.

The paper averages the two sensors and keeps their disparity as a window around the belief
sphere: the larger range is the upper bound, the smaller the lower bound, the average the
radius. :func:`range_window` builds it from one observation of each sensor;
:class:`StereoPairer` does it online for alternating sensors (the paper samples them in turn).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from oio_slam.errors import MeasurementError
from oio_slam.types import Observation


@dataclass(frozen=True, slots=True, kw_only=True)
class RangeWindow:
    """Belief-map window from the two fingertip sensors.

    t_s: the later observation's time [s]. lower_m / mid_m / upper_m: smaller, mean and larger
    of the two ranges [m]. rssi: mean rssi [dB]. value: mean olfactory value [-].
    sensor_ids: the pair. bout: either sensor's bout flag. warm: both warm.
    """

    t_s: float
    lower_m: float
    mid_m: float
    upper_m: float
    rssi: float
    value: float
    sensor_ids: tuple[int, int]
    bout: bool
    warm: bool

    @property
    def half_width_m(self) -> float:
        """(upper - lower) / 2 [m]: the disparity as an uncertainty radius."""
        return 0.5 * (self.upper_m - self.lower_m)


def range_window(a: Observation, b: Observation) -> RangeWindow:
    """Window from one observation of each of two different sensors."""
    if a.sensor_id == b.sensor_id:
        raise MeasurementError(
            f"a range window needs two different sensors, got {a.sensor_id} twice"
        )
    for o in (a, b):
        if not (math.isfinite(o.range_m) and math.isfinite(o.rssi)):
            raise MeasurementError(
                f"observation of sensor {o.sensor_id} has a non-finite range/rssi"
            )
    return RangeWindow(
        t_s=max(a.t_s, b.t_s),
        lower_m=min(a.range_m, b.range_m),
        mid_m=0.5 * (a.range_m + b.range_m),
        upper_m=max(a.range_m, b.range_m),
        rssi=0.5 * (a.rssi + b.rssi),
        value=0.5 * (a.value + b.value),
        sensor_ids=(min(a.sensor_id, b.sensor_id), max(a.sensor_id, b.sensor_id)),
        bout=a.bout or b.bout,
        warm=a.warm and b.warm,
    )


class StereoPairer:
    """Online pairing: each new observation pairs with the other sensor's latest one if they
    are at most max_dt_s apart. ``add(obs) -> RangeWindow | None``."""

    def __init__(self, sensor_ids: tuple[int, int], max_dt_s: float) -> None:
        if len(sensor_ids) != 2 or sensor_ids[0] == sensor_ids[1]:
            raise MeasurementError(
                f"a stereo pair needs two distinct sensor ids, got {sensor_ids!r}"
            )
        self.sensor_ids = (int(sensor_ids[0]), int(sensor_ids[1]))
        self.max_dt_s = float(max_dt_s)
        self._latest: dict[int, Observation] = {}

    def add(self, obs: Observation) -> RangeWindow | None:
        if obs.sensor_id not in self.sensor_ids:
            return None
        other_id = self.sensor_ids[1] if obs.sensor_id == self.sensor_ids[0] else self.sensor_ids[0]
        self._latest[obs.sensor_id] = obs
        other = self._latest.get(other_id)
        if other is None or abs(obs.t_s - other.t_s) > self.max_dt_s:
            return None
        return range_window(other, obs)
