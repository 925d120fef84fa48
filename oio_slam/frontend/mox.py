"""MOX channel inverse: divider voltage -> R_s -> compensated ratio -> concentration.

Uses the shared forward/inverse maps of :mod:`oio_slam.models.sensors` (the simulator uses
the same ones forward). The compensated ratio is R0(T, RH) / R_s with
R0(T, RH) = R0 * g(T, RH): 1 in clean air at any temperature and humidity, growing with
concentration (the paper's "resistance ratio", larger = closer). Vectorised, no state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oio_slam.models.sensors import (
    MoxParams,
    env_factor,
    mox_concentration,
    mox_resistance_from_voltage,
)


@dataclass(frozen=True, slots=True)
class MoxReading:
    """One MOX reading inverted.

    r_s_ohm: sensor resistance [ohm]; ratio: R0(T, RH) / R_s [-]; c_ppm: concentration [ppm].
    """

    r_s_ohm: float
    ratio: float
    c_ppm: float


def mox_baseline_resistance(t_c, rh_pct, p: MoxParams):
    """Clean-air resistance R0(T, RH) = R0 * g(T, RH) [ohm] (the T/RH-compensated baseline)."""
    return p.r0_ohm * env_factor(p.k_t_per_c, p.k_rh_per_pct, t_c, rh_pct, p.t_ref_c, p.rh_ref_pct)


def mox_ratio(r_s_ohm, t_c, rh_pct, p: MoxParams):
    """Compensated ratio R0(T, RH) / R_s [-] (>= 1 in gas, 1 in clean air)."""
    return mox_baseline_resistance(t_c, rh_pct, p) / np.asarray(r_s_ohm, dtype=np.float64)


def invert_mox(v, t_c, rh_pct, p: MoxParams) -> MoxReading:
    """Divider voltage v [V] (0 < v < V_c; the caller validates) at T [C], RH [%] -> reading."""
    r_s = float(mox_resistance_from_voltage(float(v), p))
    return MoxReading(
        r_s_ohm=r_s,
        ratio=float(mox_ratio(r_s, t_c, rh_pct, p)),
        c_ppm=float(mox_concentration(r_s, t_c, rh_pct, p)),
    )
