"""Batch fit of several sources' positions and strengths from readings at known sensor
positions, under two measurement models, to compare them:

* ``"sum"``: every reading is the sum in concentration of all sources' contributions
  (:meth:`oio_slam.models.rssi.RssiModel.residual_sum`): what a sensor actually reads;
* ``"one"``: every reading is explained by exactly one source, the one that predicts the
  strongest reading at the current estimate (re-associated after each solve until the
  association settles): the one-landmark-per-reading model of the online estimators.

Sensor positions are taken as known (the forward-kinematics positions of a trial: the
landmark part of the problem alone). Weak Gaussian priors about the initial guess
(``prior_sigma_m``, ``prior_sigma_db``) keep an unobserved source from drifting away.
Levenberg-Marquardt by scipy.optimize.least_squares with the model's exact Jacobians.

The online estimators under the summed measurement (the joint EKF, oio_slam.estimation.ekf_sum,
and the iSAM2 graph with isam2.measurement = "sum", oio_slam.estimation.graph) share the rule
that decides, for one reading, which landmarks it is weighed against (:func:`summed_reading`:
a landmark contributes when its share of the summed concentration is at least
10^(-contribute_db / 10)), when a detection is left unexplained (:func:`is_unexplained`) and
the excess that then goes to the initialisation pool (:func:`excess_entry`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from oio_slam.errors import MeasurementError
from oio_slam.estimation.landmarks import PoolEntry
from oio_slam.models.rssi import RssiModel
from oio_slam.types import Observation

Association = Literal["sum", "one"]


@dataclass(frozen=True, slots=True)
class SourceFit:
    """A fit's result: positions_m (J, 3) [m], strengths_db (J,) [dB], cost (half the sum of
    squared whitened residuals), rounds (solves: 1 for "sum"; association rounds for
    "one")."""

    positions_m: np.ndarray
    strengths_db: np.ndarray
    cost: float
    rounds: int


def _solve(
    model: RssiModel,
    sensors_m: np.ndarray,
    z_db: np.ndarray,
    p0: np.ndarray,
    a0: np.ndarray,
    assoc: np.ndarray | None,
    prior: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray, float]:
    from scipy.optimize import least_squares

    j = len(a0)
    sig = model.factor_sigma_db
    sp, sa = prior
    theta0 = np.concatenate([p0.ravel(), a0])

    def split(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return theta[: 3 * j].reshape(j, 3), theta[3 * j :]

    def fun_jac(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, a = split(theta)
        m = len(z_db)
        jac = np.zeros((m + 4 * j, 4 * j))
        if assoc is None:
            r, d_src, d_a, _ = model.residual_sum(sensors_m, p, a, z_db)
            jac[:m, : 3 * j] = d_src.reshape(m, 3 * j) / sig
            jac[:m, 3 * j :] = d_a / sig
        else:
            diff = p[assoc] - sensors_m
            pred = model.predict_sq(np.einsum("mk,mk->m", diff, diff), a[assoc])
            r, dr = model.residual(np.asarray(pred), z_db)
            g = np.asarray(dr)[:, None] * model.gradient(diff)
            rows = np.arange(m)
            for k in range(3):
                jac[rows, 3 * assoc + k] = g[:, k] / sig
            jac[rows, 3 * j + assoc] = np.asarray(dr) / sig
        res = np.concatenate([np.asarray(r) / sig, (p - p0).ravel() / sp, (a - a0) / sa])
        jac[m : m + 3 * j, : 3 * j] = np.eye(3 * j) / sp
        jac[m + 3 * j :, 3 * j :] = np.eye(j) / sa
        return res, jac

    sol = least_squares(
        lambda t: fun_jac(t)[0], theta0, jac=lambda t: fun_jac(t)[1], method="lm", xtol=1e-10
    )
    p, a = split(sol.x)
    return p.copy(), a.copy(), float(sol.cost)


def fit_sources(
    model: RssiModel,
    sensors_m: object,
    z_db: object,
    positions0_m: object,
    strengths0_db: object,
    *,
    association: Association = "sum",
    prior_sigma_m: float = 0.10,
    prior_sigma_db: float = 10.0,
    max_rounds: int = 10,
) -> SourceFit:
    """Fit J sources to readings z_db (M,) [dB] taken at sensors_m (M, 3) [m], from the
    initial guess positions0_m (J, 3) [m] / strengths0_db (J,) [dB] (see the module
    docstring for the two associations)."""
    x = np.asarray(sensors_m, dtype=np.float64).reshape(-1, 3)
    z = np.asarray(z_db, dtype=np.float64).reshape(-1)
    p0 = np.asarray(positions0_m, dtype=np.float64).reshape(-1, 3)
    a0 = np.asarray(strengths0_db, dtype=np.float64).reshape(-1)
    if z.shape != (x.shape[0],) or a0.shape != (p0.shape[0],) or p0.shape[0] == 0:
        raise MeasurementError(
            f"fit_sources: {z.size} readings for {x.shape[0]} sensor positions, "
            f"{a0.size} strengths for {p0.shape[0]} sources (J >= 1)"
        )
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(z))):
        raise MeasurementError("fit_sources: sensor positions and readings must be finite")
    prior = (float(prior_sigma_m), float(prior_sigma_db))
    if association == "sum":
        p, a, cost = _solve(model, x, z, p0, a0, None, prior)
        return SourceFit(p, a, cost, 1)
    if association != "one":
        raise MeasurementError(f"association must be 'sum' or 'one', got {association!r}")
    p, a = p0, a0
    assoc = None
    cost = float("nan")
    rounds = 0
    while rounds < max_rounds:
        d_sq = np.einsum("mjk,mjk->mj", p[None] - x[:, None], p[None] - x[:, None])
        new = np.argmax(model.predict_sq(d_sq, a[None, :]), axis=1)
        if assoc is not None and np.array_equal(new, assoc):
            break
        assoc = new
        p, a, cost = _solve(model, x, z, p0, a0, assoc, prior)
        rounds += 1
    return SourceFit(p, a, cost, rounds)


# -- one reading under the summed model (the online estimators) ------------------------------


@dataclass(frozen=True, slots=True)
class SummedReading:
    """One reading under the summed model of J landmarks.

    r: pred - z [dB] (one-sided for a non-detection); H: (1, 4J) d r / d x in the stacked
    order [t_j (3) m, A_j dB], zero outside the contributing landmarks; shares: (J,) each
    landmark's share of the summed concentration (zeros when the reading is not informative);
    contributes: (J,) bool; informative: False for a non-detection predicted at or below the
    level (no update); background_db: the summed prediction of the landmarks that do not
    contribute [dB] (None when every landmark contributes)."""

    r: float
    H: np.ndarray
    shares: np.ndarray
    contributes: np.ndarray
    informative: bool
    background_db: float | None = None


def summed_reading(
    model: RssiModel, sensor_m: np.ndarray, X: np.ndarray, z_db: float, contribute_db: float
) -> SummedReading:
    """The reading z_db [dB] at sensor_m (3,) [m] under the summed model of landmarks X
    (J, 4) [t (3) m, A dB], by RssiModel.residual_sum. A landmark contributes when its share
    is at least 10^(-contribute_db / 10); for a non-detection predicted below the level (no
    share), when its own prediction is within contribute_db of the level."""
    r, d_src, d_a, _ = model.residual_sum(
        sensor_m[None, :], X[:, :3], X[:, 3], np.array([z_db], dtype=np.float64)
    )
    shares = d_a[0]
    informative = bool(np.any(shares > 0.0))
    own = np.asarray(model.predict(np.linalg.norm(X[:, :3] - sensor_m, axis=1), X[:, 3]))
    if informative:
        mask = shares >= 10.0 ** (-contribute_db / 10.0)
    else:  # only a non-detection carries no information (the model has a level)
        level = -math.inf if model.censor_db is None else model.censor_db
        mask = own >= level - contribute_db
    H = (np.concatenate([d_src[0], shares[:, None]], axis=1) * mask[:, None]).reshape(1, -1)
    background = None
    if not np.all(mask):
        rest = own[~mask]
        top = float(np.max(rest))
        background = top + 10.0 * math.log10(float(np.sum(10.0 ** ((rest - top) / 10.0))))
    return SummedReading(float(r[0]), H, shares.copy(), mask, informative, background)


def is_unexplained(
    model: RssiModel, z_db: float, r_db: float, sigma_db: float, n_sigma: float
) -> bool:
    """A detection z_db [dB] whose summed prediction (residual r_db = pred - z) falls short
    by more than n_sigma per-reading sigmas (sigma_db: the reading's factor sigma [dB], the
    correlation time taken out); never a non-detection."""
    if model.is_censored(z_db):
        return False
    return -r_db > n_sigma * sigma_db / math.sqrt(model.correlation_readings)


def excess_entry(
    model: RssiModel, k: int, t_s: float, obs: Observation, sensor_m: np.ndarray, pred_db: float
) -> PoolEntry:
    """The pool entry of an unexplained detection obs (step k at t_s [s], sensor at sensor_m
    (3,) [m]): its excess over the summed prediction pred_db [dB], the concentration the
    landmarks leave unexplained, 10 log10(10^(z / 10) - 10^(pred / 10)), as its rssi, with
    the model's range sphere for it."""
    excess_db = obs.rssi + 10.0 * math.log10(1.0 - 10.0 ** ((pred_db - obs.rssi) / 10.0))
    rng = model.range_from_rssi(excess_db)
    return PoolEntry(k, t_s, obs.sensor_id, sensor_m, excess_db, rng.range_m, rng.sigma_m)
