"""Input checks and counters shared by the estimators, the per-reading sigma of a
heteroscedastic RSSI model (:func:`reading_sigma_db`), and the two sensors' pair of an action
(:func:`paired_readings`)."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import MeasurementError
from oio_slam.models.pair import PairModel
from oio_slam.models.rssi import RssiModel
from oio_slam.types import Observation, Step

logger = logging.getLogger(__name__)


@dataclass(slots=True)
class InputCounters:
    """Counted drops: cold (warm=False), bad observations, bad odometry, GTSAM failures, and
    non-detections (EstimatorConfig.rssi.censor_db) no landmark took: they give no sphere, so
    they do not enter the initialisation pool."""

    n_steps: int = 0
    n_observations: int = 0
    n_cold: int = 0
    n_bad_observations: int = 0
    n_bad_odometry: int = 0
    n_failures: int = 0
    n_censored_unassociated: int = 0


def observation_problem(obs: Observation, n_sensors: int) -> str | None:
    """Why obs is unusable, or None when it is fine: an unknown sensor, or a non-finite time,
    value, rssi, range or range sigma (a NaN must not reach a factor, a gate or a fit)."""
    if not (0 <= obs.sensor_id < n_sensors):
        return f"unknown sensor_id {obs.sensor_id} (config has {n_sensors} mounts)"
    if not math.isfinite(obs.t_s):
        return f"t_s is {obs.t_s}"
    if not math.isfinite(obs.value):
        return f"value is {obs.value}"
    if not math.isfinite(obs.rssi):
        return f"rssi is {obs.rssi}"
    if not (math.isfinite(obs.range_m) and obs.range_m > 0.0):
        return f"range_m is {obs.range_m} (must be finite and > 0)"
    if not (math.isfinite(obs.range_sigma_m) and obs.range_sigma_m > 0.0):
        return f"range_sigma_m is {obs.range_sigma_m} (must be finite and > 0)"
    return None


def usable_observations(step: Step, n_sensors: int, counters: InputCounters) -> list[Observation]:
    """Warm, valid observations of step; the rest are counted and logged."""
    out = []
    for obs in step.observations:
        counters.n_observations += 1
        if not obs.warm:
            counters.n_cold += 1
            continue
        why = observation_problem(obs, n_sensors)
        if why is not None:
            counters.n_bad_observations += 1
            logger.warning(
                "step %d: dropped observation of sensor %d: %s", step.k, obs.sensor_id, why
            )
            continue
        out.append(obs)
    return out


def check_step_time(step: Step, last_k: int | None, last_t: float | None) -> None:
    """MeasurementError unless k follows last_k by one, t_s increases and the fingertip pose
    is finite (a NaN pose would reach GTSAM or the multilateration's SVD)."""
    if not math.isfinite(step.t_s):
        raise MeasurementError(f"step {step.k}: t_s is {step.t_s}; time stamps must be finite")
    if not np.all(np.isfinite(step.world_T_ee.matrix())):
        raise MeasurementError(
            f"step {step.k}: the fingertip pose is not finite; check the joint readings"
        )
    if last_k is not None and step.k != last_k + 1:
        raise MeasurementError(f"step k={step.k} after k={last_k}: steps must be consecutive")
    if last_t is not None and step.t_s <= last_t:
        raise MeasurementError(
            f"step {step.k}: time {step.t_s} s does not increase past {last_t} s"
        )


# -- the per-reading sigma of a heteroscedastic RSSI model ---------------------------------
#: per-reading sigmas of a heteroscedastic model are rounded up to a multiple of this [dB]:
#: one GTSAM noise model per distinct value, not per factor (rounded up: conservative)
SIGMA_STEP_DB = 0.05


def reading_sigmas_db(model: RssiModel, d_m, var_m2, still_s=math.inf):
    """The weight-carrying sigma [dB] of readings at sensor-landmark distance(s) d_m [m] from
    a landmark whose position variance (trace of its 3x3 covariance) is var_m2 [m^2], taken
    after their sensor held still for still_s [s] (Observation.still_s; a moving reading keeps
    the far sigma): :meth:`RssiModel.factor_sigma_at`, rounded up to SIGMA_STEP_DB. Exactly
    model.factor_sigma_db (not rounded) without a near sigma, so a constant model weighs as
    before. var_m2 inf (no usable covariance) gives the far sigma. Floats in, float out;
    arrays broadcast."""
    if not model.heteroscedastic:
        if np.ndim(d_m) == 0 and np.ndim(var_m2) == 0:
            return model.factor_sigma_db
        return np.full(
            np.broadcast(np.asarray(d_m), np.asarray(var_m2)).shape, model.factor_sigma_db
        )
    if np.ndim(d_m) == 0 and np.ndim(var_m2) == 0 and np.ndim(still_s) == 0:
        s = model.factor_sigma_at(float(d_m), float(var_m2), float(still_s))
        return math.ceil(s / SIGMA_STEP_DB - 1e-9) * SIGMA_STEP_DB
    s = np.asarray(
        model.factor_sigma_at(
            np.asarray(d_m, float), np.asarray(var_m2, float), np.asarray(still_s, float)
        )
    )
    return np.ceil(s / SIGMA_STEP_DB - 1e-9) * SIGMA_STEP_DB


def reading_sigma_db(
    model: RssiModel,
    sensor_m: np.ndarray,
    landmark_m: np.ndarray | None,
    var_m2: float,
    still_s: float = math.inf,
) -> float:
    """:func:`reading_sigmas_db` of one reading at sensor position sensor_m (3,) [m] on a
    landmark estimated at landmark_m (3,) [m] with position variance var_m2 [m^2], fixed when
    the reading arrives (a weight, not a function of the state). landmark_m None (no estimate
    yet): the far sigma."""
    if not model.heteroscedastic:
        return model.factor_sigma_db
    if landmark_m is None:
        return float(reading_sigmas_db(model, math.inf, 0.0))
    diff = np.asarray(sensor_m, dtype=np.float64) - np.asarray(landmark_m, dtype=np.float64)
    return float(
        reading_sigmas_db(model, math.sqrt(float(diff @ diff)), float(var_m2), float(still_s))
    )


def paired_readings(
    usable: list[Observation], sensors: tuple[int, int], pair: PairModel
) -> tuple[tuple[int, int] | None, bool]:
    """(the indices in usable of the action's pair: one detection of each of sensors, in that
    order, or None; whether either paired sensor gave a reading at all). Without a pair the
    action's readings go one by one (oio_slam.models.pair)."""
    ia = [q for q, obs in enumerate(usable) if obs.sensor_id == sensors[0]]
    ib = [q for q, obs in enumerate(usable) if obs.sensor_id == sensors[1]]
    if len(ia) == 1 and len(ib) == 1 and pair.both_detected(usable[ia[0]].rssi, usable[ib[0]].rssi):
        return (ia[0], ib[0]), True
    return None, bool(ia or ib)


def paired_entries(entries: Sequence, sensors: tuple[int, int], pair: PairModel):
    """The readings that start a landmark (PoolEntry-like: k, i, position_m, rssi) as the
    pairs of the actions that gave one detection of each of sensors (tuples in that order) and
    the rest (each on its own), both in the entries' order (:func:`paired_readings`' rule)."""
    by_k: dict[int, list] = {}
    for e in entries:
        by_k.setdefault(e.k, []).append(e)
    pairs, rest = [], []
    for group in by_k.values():
        a = [e for e in group if e.i == sensors[0]]
        b = [e for e in group if e.i == sensors[1]]
        if len(a) == 1 and len(b) == 1 and pair.both_detected(a[0].rssi, b[0].rssi):
            pairs.append((a[0], b[0]))
            rest += [e for e in group if e is not a[0] and e is not b[0]]
        else:
            rest += group
    return pairs, rest
