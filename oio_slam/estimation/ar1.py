"""AR(1) residual chains: which earlier reading each detected reading is conditioned on.

With ``RssiModel.residual_model = "ar1"`` the residual of landmark j's detected readings is a
first-order Gauss-Markov sequence in the order the estimator receives the readings
(:meth:`oio_slam.models.rssi.RssiModel.ar1_phi`): r_n = phi r_(n-1) + w_n. Its exact
likelihood is a product of conditionals, so each detected reading n of landmark j enters as
r_n - c r_m with c = phi^(n - m) and 1-sigma sigma_db sqrt(1 - c^2), m the landmark's
previous detected reading (the readings in between, of other landmarks or censored, are
marginalised out exactly by the power of phi); the first reading of a chain has the stationary
sigma_db. The chain runs over one landmark's readings of **every** sensor: the calibration
measures tau on the interleaved reading stream, and the sensors of one fingertip, centimetres
apart, share the plume's meander (measured in the default plume: the residuals of the two
sensors one reading apart correlate at 0.93, those of one sensor two readings apart at 0.87),
so one chain per sensor would count that shared error twice.

This module holds the bookkeeping (the reading index n of each (step, sensor), and each
landmark's last detected reading); the iSAM2 graph and the EKF use the same, so they run one
model. Non-detections do not enter a chain (they keep the inflated one-sided residual).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oio_slam.errors import MeasurementError
from oio_slam.models.rssi import RssiModel


@dataclass(frozen=True, slots=True)
class ChainEnd:
    """A detected reading a chain can continue from: reading index n, step k, sensor i, the
    sensor position (3,) [m] and rssi [dB]."""

    n: int
    k: int
    i: int
    position_m: np.ndarray
    rssi: float


@dataclass(frozen=True, slots=True)
class Ar1Link:
    """How one detected reading enters: r - coefficient * r_prev with 1-sigma sigma_db [dB];
    prev None (coefficient 0): the first reading of a chain, stationary sigma."""

    coefficient: float
    sigma_db: float
    prev: ChainEnd | None


class ReadingClock:
    """The reading index n of each usable observation: its position in the stream of usable
    observations (all sensors), the unit of RssiModel.correlation_readings."""

    def __init__(self) -> None:
        self._k0: int | None = None
        self._first: list[int] = []  # n of step k0 + q's first usable observation
        self._sensors: list[tuple[int, ...]] = []  # its usable observations' sensors, in order
        self.n_readings = 0

    def add_step(self, k: int, sensor_ids: tuple[int, ...]) -> None:
        """Step k's usable observations, by sensor, in the order the estimator takes them."""
        if self._k0 is None:
            self._k0 = k
        if k != self._k0 + len(self._first):
            raise MeasurementError(f"reading clock: step {k} is not the next step")
        self._first.append(self.n_readings)
        self._sensors.append(sensor_ids)
        self.n_readings += len(sensor_ids)

    def n(self, k: int, i: int) -> int:
        """The reading index of sensor i's usable observation at step k."""
        q = -1 if self._k0 is None else k - self._k0
        if not (0 <= q < len(self._first)) or i not in self._sensors[q]:
            raise MeasurementError(f"reading clock: no usable reading of sensor {i} at step {k}")
        return self._first[q] + self._sensors[q].index(i)


class Ar1Chains:
    """Each landmark's last detected reading, and the link of its next one."""

    def __init__(self, model: RssiModel) -> None:
        self.model = model
        self._ends: dict[int, ChainEnd] = {}

    def link(self, j: int, n: int) -> Ar1Link:
        """The link of landmark j's detected reading n (not recorded: see :meth:`advance`)."""
        end = self._ends.get(j)
        if end is None:
            return Ar1Link(0.0, self.model.sigma_db, None)
        if n <= end.n:
            raise MeasurementError(f"AR(1) chain of landmark {j}: reading {n} after {end.n}")
        c = self.model.ar1_coefficient(n - end.n)
        return Ar1Link(c, self.model.ar1_sigma_db(c), end if c > 0.0 else None)

    def advance(self, j: int, end: ChainEnd) -> None:
        """Landmark j's chain continues from end (a reading just used)."""
        self._ends[j] = end

    def forget(self, j: int) -> None:
        self._ends.pop(j, None)


def chained_jacobian(
    model: RssiModel, source_m: np.ndarray, positions_m: np.ndarray, links: list[Ar1Link]
) -> np.ndarray:
    """Whitened Jacobian (M, 4) in (source position, A) of M chained detected readings at
    sensor positions (M, 3) [m], source at source_m (3,) [m]: row q is
    (g_q - c_q g_prev, 1 - c_q) / sigma_q, g the gradient of predict in the source position
    (the clamped d_eff, never zeroed): the information a fit of these readings carries under
    the AR(1) model."""
    p = np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
    c = np.array([lk.coefficient for lk in links])
    s = np.array([lk.sigma_db for lk in links])
    prev = np.array([p[q] if lk.prev is None else lk.prev.position_m for q, lk in enumerate(links)])
    g = model.gradient(source_m - p, zero_clamped=False)
    gp = model.gradient(source_m - prev.reshape(-1, 3), zero_clamped=False)
    return np.hstack([g - c[:, None] * gp, (1.0 - c)[:, None]]) / s[:, None]
