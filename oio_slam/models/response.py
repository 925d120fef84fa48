"""The sensor's rise/decay response as a forward model of the reading.

A MOX surface or an electrochemical cell follows the air concentration c at the sensor through
a first-order lag with a faster rise than decay::

    dy/dt = (c - y) / tau,    tau = tau_rise while c > y, else tau_decay

so on a moving arm a reading reports air the sensor passed seconds ago. The frontend can
*invert* the lag (oio_slam.frontend.dynamics), which differentiates noisy readings; the forward
model here does the opposite: it applies the lag to the *predicted* concentration along the
sensor's recent path, so no reading is differentiated and no noise is amplified.

The discrete form is the simulator's (oio_slam.sim.sensors): on a time grid t_0 < t_1 < ...,
with the air held at its new value over each step (the target of step j is c_j)::

    y_0 = c_0  (the sensor starts at equilibrium with the air it sits in)
    y_j = c_j + (y_(j-1) - c_j) a_j,   a_j = exp(-(t_j - t_(j-1)) / tau_j),
    tau_j = tau_rise if c_j > y_(j-1) else tau_decay

The lag is positively homogeneous of degree 1 (scaling c by s > 0 scales y by s: the choice of
tau depends on the sign of c - y only) and commutes with adding a constant. So the log-distance
model's linear quantity 10^(rssi / 10) = c + floor can be lagged as it is, and the source
strength A stays an additive dB offset of the lagged prediction: the prediction is computed
once at A = 0 dB and A is added after, as for the static model.

A reading is the sensor's state read out over its sensing action (:class:`SensorResponse`):
``"mean"`` (MOX: the frontend averages the action's samples, the state at each grid time
within the action) or ``"start"`` (EC: a potential step reads the cell's state at the start of
the action). The conversion to dB happens once, after the readout; the near field and the
drift are part of the predicted concentration (``RssiModel.predict_offsets``), censoring
belongs to the likelihood that compares the predicted reading with the logged one.

Derivatives: away from the switching instants (c_j = y_(j-1), a set of measure zero) the lag
is linear in c with the weights of :func:`lag_weights`, so the dB prediction's gradient is a
convex combination of the gradients of the path's static predictions, each point weighed by
its share of the read-out state (:func:`forward_prediction`).

Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import ConfigError, MeasurementError

#: SensorResponse.readout: how a sensing action reads the sensor's state
READOUTS = ("mean", "start")
_TEN_OVER_LN10 = 10.0 / math.log(10.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorResponse:
    """The response of one sensor kind and how an action reads it.

    tau_rise_s / tau_decay_s: first-order time constants while the air is above / below the
    sensor's state [s] (sensor properties, from a datasheet: the frontend's
    ``[frontend.dynamics.mox]`` / ``[frontend.dynamics.ec]``). readout: "mean" (the mean of the
    state at the action's grid times after its start, the MOX frontend's average of its
    samples) or "start" (the state at the action's start, an EC potential step).
    """

    tau_rise_s: float
    tau_decay_s: float
    readout: str = "mean"

    def __post_init__(self) -> None:
        for name in ("tau_rise_s", "tau_decay_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"SensorResponse.{name} must be a finite number > 0, got {v!r}")
        if self.readout not in READOUTS:
            raise ConfigError(
                f"SensorResponse.readout must be one of {READOUTS}, got {self.readout!r}"
            )

    @classmethod
    def for_kind(cls, kind: str, tau_rise_s: float, tau_decay_s: float) -> SensorResponse:
        """The response of sensor kind "mox" (readout "mean") or "ec" (readout "start")."""
        if kind not in ("mox", "ec"):
            raise ConfigError(f"sensor kind must be 'mox' or 'ec', got {kind!r}")
        readout = "mean" if kind == "mox" else "start"
        return cls(tau_rise_s=tau_rise_s, tau_decay_s=tau_decay_s, readout=readout)


def _check_grid(t_s: np.ndarray, c: np.ndarray) -> None:
    if t_s.ndim != 1 or t_s.size == 0 or c.shape[:1] != t_s.shape:
        raise MeasurementError(
            f"the lag needs times (T,) and concentrations (T, ...), got {t_s.shape} and {c.shape}"
        )
    if not (np.all(np.isfinite(t_s)) and np.all(np.diff(t_s) >= 0.0)):
        raise MeasurementError("the lag's times must be finite and non-decreasing")
    if not (np.all(np.isfinite(c)) and np.all(c >= 0.0)):
        raise MeasurementError("the lag's concentrations must be finite and >= 0")


def lag_states(t_s, c, response: SensorResponse, y0=None) -> np.ndarray:
    """The sensor's state y (T, ...) at times t_s (T,) [s] for the air c (T, ...) [any linear
    unit, >= 0] at the sensor at those times (module docstring; trailing axes are independent
    hypotheses, e.g. one per grid cell). y0 (...): the state at t_s[0] (None: c[0], the
    sensor at equilibrium). Raises MeasurementError for bad input."""
    t = np.asarray(t_s, dtype=np.float64)
    cc = np.asarray(c, dtype=np.float64)
    _check_grid(t, cc)
    y = np.empty_like(cc)
    y[0] = cc[0] if y0 is None else np.asarray(y0, dtype=np.float64)
    for j in range(1, t.size):
        dt = t[j] - t[j - 1]
        rise, decay = math.exp(-dt / response.tau_rise_s), math.exp(-dt / response.tau_decay_s)
        a = np.where(cc[j] > y[j - 1], rise, decay)
        y[j] = cc[j] + (y[j - 1] - cc[j]) * a
    return y


def lag_weights(t_s, c, response: SensorResponse) -> tuple[np.ndarray, np.ndarray]:
    """(y (T,), W (T, T)): the states of :func:`lag_states` (from equilibrium, y_0 = c_0) for
    one path's air c (T,) at times t_s (T,) [s], and the weights with y_j = sum_i W[j, i] c_i
    (lower triangular, each row summing to 1: y_j is a weighted average of the air so far).
    They are the exact derivative dy_j / dc_i away from the instants where c_j = y_(j-1)."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    cc = np.asarray(c, dtype=np.float64).reshape(-1)
    _check_grid(t, cc)
    n = t.size
    y = np.empty(n)
    w = np.zeros((n, n))
    y[0] = cc[0]
    w[0, 0] = 1.0
    for j in range(1, n):
        tau = response.tau_rise_s if cc[j] > y[j - 1] else response.tau_decay_s
        a = math.exp(-(t[j] - t[j - 1]) / tau)
        y[j] = cc[j] + (y[j - 1] - cc[j]) * a
        w[j, :j] = a * w[j - 1, :j]
        w[j, j] = 1.0 - a
    return y, w


def readout_index(response: SensorResponse, substeps: int) -> np.ndarray:
    """(m,) the grid indices, within one action's substeps + 1 grid times (index 0: the
    action's start, index substeps: its end), whose states make the reading (readout)."""
    if not (isinstance(substeps, int) and substeps >= 1):
        raise ConfigError(f"substeps must be an integer >= 1, got {substeps!r}")
    if response.readout == "start":
        return np.zeros(1, dtype=np.intp)
    return np.arange(1, substeps + 1, dtype=np.intp)


@dataclass(frozen=True, slots=True)
class ForwardPrediction:
    """A reading predicted by the forward response model and its derivative.

    pred_db: the predicted reading at A = 0 dB [dB] (add the source strength A). weights: (T,)
    d pred / d (static prediction at path point i) [-], >= 0, summing to 1: the share of each
    path point's air in the reading."""

    pred_db: float
    weights: np.ndarray


def forward_prediction(
    static_db, t_s, response: SensorResponse, read_from: int
) -> ForwardPrediction:
    """The forward model on one path: static_db (T,) the static predictions [dB] at A = 0 at
    the path's times t_s (T,) [s] (oldest first; the sensor at equilibrium at t_s[0]); the
    reading is the mean of the states at grid indices read_from..T-1 (readout "mean") or the
    state at read_from (readout "start"). Returns the reading [dB] and its weights over the
    path's static predictions (module docstring)."""
    g = np.asarray(static_db, dtype=np.float64).reshape(-1)
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    if not (0 <= read_from < g.size):
        raise MeasurementError(f"read_from {read_from} outside the path's {g.size} points")
    top = float(g.max())
    c = np.power(10.0, (g - top) / 10.0)  # scaled: the lag is homogeneous
    y, w = lag_weights(t, c, response)
    last = g.size if response.readout == "mean" else read_from + 1
    rows = slice(read_from, last)
    r = y[rows].mean()
    share = w[rows].mean(axis=0) * c / r
    return ForwardPrediction(pred_db=top + 10.0 * math.log10(r), weights=share)


class ResponseTracker:
    """The forward model run along a trial, one lag state per sensor and hypothesis.

    For a grid posterior: every cell is a source hypothesis, every sensor has its own state
    (a sensor that is not read still follows the air). Feed it, per sensing action, the static
    predictions at A = 0 [dB] (S, N) at the action's grid times (:meth:`action`); it returns
    the predicted reading of each sensor and cell [dB] (S, N) by the response's readout.
    """

    def __init__(self, response: SensorResponse, substeps: int) -> None:
        self.response = response
        self.substeps = int(substeps)
        self._read = {int(j) for j in readout_index(response, self.substeps)}
        self._y: np.ndarray | None = None  # (S, N) the states, 10^(rssi / 10) at A = 0

    def start(self, static_db: np.ndarray) -> None:
        """The sensors at equilibrium with the air of static_db (S, N) [dB at A = 0]."""
        g = np.asarray(static_db, dtype=np.float64)
        self._y = np.power(10.0, g / 10.0)

    def action(self, static_db: np.ndarray, dt_s: float) -> np.ndarray:
        """One action: static_db (substeps + 1, S, N) [dB at A = 0] at its grid times (index
        0 its start, where the previous action ended; the grid dt_s [s] apart). Returns the
        predicted readings (S, N) [dB at A = 0]."""
        g = np.asarray(static_db, dtype=np.float64)
        if g.shape[0] != self.substeps + 1:
            raise MeasurementError(
                f"an action needs {self.substeps + 1} grid times, got {g.shape[0]}"
            )
        if self._y is None:
            self._y = np.power(10.0, g[0] / 10.0)
        if self._y.shape != g.shape[1:]:
            raise MeasurementError(f"state {self._y.shape} for predictions {g.shape[1:]}")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise MeasurementError(f"the grid step must be > 0 [s], got {dt_s!r}")
        rise = math.exp(-dt_s / self.response.tau_rise_s)
        decay = math.exp(-dt_s / self.response.tau_decay_s)
        acc = np.zeros_like(self._y)
        y = self._y
        if 0 in self._read:
            acc += y
        for j in range(1, g.shape[0]):
            c = np.power(10.0, g[j] / 10.0)
            a = np.where(c > y, rise, decay)
            y = c + (y - c) * a
            if j in self._read:
                acc += y
        self._y = y
        return 10.0 * np.log10(acc / len(self._read))
