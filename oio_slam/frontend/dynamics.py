"""Response inversion: undo a sensor's first-order lag before the range model.

A MOX surface or an electrochemical cell follows the air concentration c through a
first-order lag with a faster rise than decay,

    dy/dt = (c - y) / tau,    tau = tau_rise when c > y, else tau_decay,

so the steady-state inverse of a reading gives y, the air of a few seconds ago. The
inverse of the lag is c = y + tau dy/dt, with tau chosen by the sign of dy/dt (c > y
exactly when y rises). The derivative comes from a least-squares line through the recent
points of one sensor (its raw samples for MOX, its per-step estimates for EC): the slope of
a line fitted to evenly spaced points is the derivative at their centre for any quadratic
signal, and averages the white noise of every point instead of differencing two.

Noise: the derivative multiplies the points' noise by tau; :func:`invert_lag` returns the
standard error of c from the points' own standard errors (or, without them, from the
residual scatter about the line), so the observation's sigma grows with it.

Pure functions, no state: the frontend keeps each sensor's recent points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import MeasurementError


@dataclass(frozen=True, slots=True)
class LagInversion:
    """The result of :func:`invert_lag`.

    c_ppm: air concentration estimate [ppm], clipped to >= 0. c_se_ppm: its standard error
    [ppm]. slope_ppm_s: the fitted dy/dt [ppm/s]. tau_s: the time constant used [s].
    n_points: points in the derivative fit.
    """

    c_ppm: float
    c_se_ppm: float
    slope_ppm_s: float
    tau_s: float
    n_points: int


def lag_time_constant(slope_ppm_s: float, tau_rise_s: float, tau_decay_s: float) -> float:
    """The time constant [s] the lag runs with: tau_rise while y rises (c > y), else
    tau_decay (a flat y is at equilibrium, either constant gives c = y)."""
    return tau_rise_s if slope_ppm_s > 0.0 else tau_decay_s


def invert_lag(
    t_s,
    y_ppm,
    value_weights,
    *,
    tau_rise_s: float,
    tau_decay_s: float,
    se_ppm=None,
) -> LagInversion:
    """Air concentration from the lagged points (t_s, y_ppm) of one sensor.

    t_s, y_ppm: (N,) times [s] and steady-state inverted readings [ppm] of one sensor, the
    derivative window. value_weights: (N,) weights, summing to 1, of the reading the
    inversion corrects (the action's mean: 1/n on the action's points, 0 elsewhere; the
    latest point alone: 0, ..., 0, 1). Returns c = sum(w y) + tau * slope, clipped to >= 0.
    se_ppm: (N,) standard error of each point [ppm]; None estimates one common sigma from
    the residuals about the line (needs N >= 3).

    Raises MeasurementError when the points cannot give a slope (fewer than 2, or 2 without
    se_ppm, or all at one time) or are not finite.
    """
    t = np.asarray(t_s, dtype=np.float64).ravel()
    y = np.asarray(y_ppm, dtype=np.float64).ravel()
    a = np.asarray(value_weights, dtype=np.float64).ravel()
    n = t.size
    if y.size != n or a.size != n:
        raise MeasurementError(f"invert_lag: t ({n}), y ({y.size}), weights ({a.size}) differ")
    need = 2 if se_ppm is not None else 3
    if n < need:
        raise MeasurementError(
            f"the derivative needs at least {need} points in its window, got {n}"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y)) and np.all(np.isfinite(a))):
        raise MeasurementError("invert_lag needs finite times, readings and weights")
    dt = t - t.mean()
    sxx = float(dt @ dt)
    if sxx <= 1e-12 * max(1.0, float(np.max(np.abs(t)))) ** 2:
        raise MeasurementError("the derivative window's points all share one time")
    w = dt / sxx  # slope = w @ y
    slope = float(w @ y)
    tau = lag_time_constant(slope, tau_rise_s, tau_decay_s)
    coef = a + tau * w  # c = coef @ y
    if se_ppm is None:
        resid = y - (float(y.mean()) + slope * dt)
        var = float(resid @ resid) / (n - 2) * np.ones(n)
    else:
        se = np.asarray(se_ppm, dtype=np.float64).ravel()
        if se.size != n or not np.all(np.isfinite(se)) or np.any(se < 0):
            raise MeasurementError("invert_lag: se_ppm must be (N,) finite and >= 0")
        var = se * se
    c = float(a @ y) + tau * slope
    return LagInversion(
        c_ppm=max(c, 0.0),
        c_se_ppm=math.sqrt(float(coef * coef @ var)),
        slope_ppm_s=slope,
        tau_s=tau,
        n_points=n,
    )


def noise_gain(t_s, value_weights, tau_s: float) -> float:
    """How much the inversion multiplies white noise of one sigma on every point [-]:
    ||a + tau w|| / ||a|| for the points' times t_s (N,) and the value weights (N,)
    (the standard error of c over that of the uncorrected reading)."""
    t = np.asarray(t_s, dtype=np.float64).ravel()
    a = np.asarray(value_weights, dtype=np.float64).ravel()
    dt = t - t.mean()
    w = dt / float(dt @ dt)
    return float(np.linalg.norm(a + tau_s * w) / np.linalg.norm(a))
