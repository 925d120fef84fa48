"""The ideal-posterior check: how much a trial's readings tell about where the source is.

Whatever the estimator, the best it can know about the source after a trial is the Bayes
posterior of the source position given the readings, under the measurement model the
estimators use. This module rebuilds that posterior from a trial log:

- the per-action observations (the frontend's readings as logged, or the current frontend
  re-run on the logged raw samples) and the sensor positions at each action (forward
  kinematics of the logged encoder readings, :class:`oio_slam.kinematics.ArmModel`);
- the calibrated range model of the log's sensor and scenario, loaded as the trial loaded it
  (:func:`oio_slam.trial.load_range_model`);
- a :class:`oio_slam.estimation.belief.GridBelief` over the reachable workspace
  (:func:`oio_slam.trial.workspace_for`) on a fine grid, the source strength marginalised,
  updated action by action.

After every action it scores the posterior against the logged ground truth: the peak's error,
the mass within ``radius_m`` of the peak, and the ``hdr_mass`` highest-density region (the
fewest cells holding that much mass): whether the truth's cell lies in it, and its volume.

Two sigmas: ``honest`` is the model's effective sigma (its single-reading sigma inflated by the
readings' correlation time, what the estimators use); ``independent`` takes the readings as
independent (the single-reading sigma), an over-confident posterior that shows where the
readings point when taken at face value. ``lag_steps`` attaches the observations of action k
to the sensor positions of action k - lag_steps (the sensor reports air it sampled earlier).

The application layer: this module reads trial logs; it does not print.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from oio_slam.errors import ConfigError, LogError

if TYPE_CHECKING:
    from oio_slam.estimation.belief import GridBelief

logger = logging.getLogger(__name__)

SIGMAS = ("honest", "independent")
OBSERVATION_SOURCES = ("logged", "frontend")


@dataclass(frozen=True, slots=True, kw_only=True)
class IdealPosteriorConfig:
    """sigma: "honest" (the model's effective sigma, correlation counted) or "independent"
    (the single-reading sigma). lag_steps: observations of action k go to the sensor
    positions of action k - lag_steps (the first actions' to action 0). resolution_m: grid
    spacing [m]. margin_m: how far the grid reaches beyond the workspace [m] (sources may sit
    just outside the arm's reach). strength_offsets_db: source strengths marginalised, as
    offsets from the calibrated A [dB]; strength_prior_sigma_db: their Gaussian prior [dB].
    radius_m: the "near" radius for the peak's error and the mass about the peak [m].
    hdr_mass: the mass of the highest-density region. concentrated_mass: the mass within
    radius_m of the peak that counts as concentrated."""

    sigma: str = "honest"
    lag_steps: int = 0
    resolution_m: float = 0.02
    margin_m: float = 0.05
    strength_offsets_db: tuple[float, ...] = tuple(float(v) for v in range(-24, 25, 2))
    strength_prior_sigma_db: float = 6.0
    radius_m: float = 0.10
    hdr_mass: float = 0.90
    concentrated_mass: float = 0.90

    def __post_init__(self) -> None:
        if self.sigma not in SIGMAS:
            raise ConfigError(f"sigma must be one of {SIGMAS}, got {self.sigma!r}")
        if not (isinstance(self.lag_steps, int) and self.lag_steps >= 0):
            raise ConfigError(f"lag_steps must be an integer >= 0, got {self.lag_steps!r}")
        for name in ("resolution_m", "radius_m", "strength_prior_sigma_db"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"IdealPosteriorConfig.{name} must be positive, got {v!r}")
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise ConfigError(f"IdealPosteriorConfig.margin_m must be >= 0, got {self.margin_m!r}")
        for name in ("hdr_mass", "concentrated_mass"):
            v = getattr(self, name)
            if not (0.0 < v < 1.0):
                raise ConfigError(f"IdealPosteriorConfig.{name} must be in (0, 1), got {v!r}")


@dataclass(frozen=True, slots=True)
class TrialReadings:
    """What one trial's log gives the check.

    name: the log's file stem. sensor, scenario, seed: from the log's config (scenario
    "default" when the log names none). t_s: (K,) time of each action [s].
    sensors_m: (K, S, 3) sensor positions at each action [m] (FK of the encoder readings).
    obs_action: (M,) action index of each observation; obs_sensor: (M,) its sensor id;
    obs_rssi: (M,) its rssi [dB]. source_m: (3,) the true target source [m].
    n_dropped: observations left out (not finite, or an unknown sensor id).
    """

    name: str
    sensor: str
    scenario: str
    seed: int | None
    t_s: np.ndarray
    sensors_m: np.ndarray
    obs_action: np.ndarray
    obs_sensor: np.ndarray
    obs_rssi: np.ndarray
    source_m: np.ndarray
    n_dropped: int = 0


@dataclass(frozen=True, slots=True)
class StepScore:
    """The posterior after one action. t_s [s]; peak_m (3,) [m]; peak_error_m: peak to the
    true source [m]; mass_near_peak: mass within radius_m of the peak; truth_in_hdr: the
    truth's cell lies in the highest-density region; hdr_volume_m3: that region's volume
    [m^3]; n_readings: readings used so far."""

    t_s: float
    peak_m: np.ndarray
    peak_error_m: float
    mass_near_peak: float
    truth_in_hdr: bool
    hdr_volume_m3: float
    n_readings: int


@dataclass(frozen=True, slots=True)
class TrialResult:
    """The check on one trial: its readings' identity, the per-action scores, the first
    time [s] each event happened and the time from which it held to the end of the trial
    (None: never / not at the end). The events: the peak within radius_m of the truth
    ("peak_near"), the mass within radius_m of the peak >= concentrated_mass
    ("concentrated"), the truth in the highest-density region ("truth_in_hdr"; true at the
    flat prior, so its held-from time is the informative one). truth_to_grid_m: distance
    from the truth to its nearest cell [m] (at most about 0.9 cell inside the grid)."""

    name: str
    sensor: str
    scenario: str
    seed: int | None
    steps: tuple[StepScore, ...]
    first_peak_near_s: float | None
    first_concentrated_s: float | None
    first_truth_in_hdr_s: float | None
    held_peak_near_s: float | None
    held_concentrated_s: float | None
    held_truth_in_hdr_s: float | None
    truth_to_grid_m: float
    n_dropped: int

    @property
    def final(self) -> StepScore:
        return self.steps[-1]

    def to_dict(self) -> dict:
        """JSON-ready dict (SI units): the final scores, the first times and every step."""
        f = self.final
        return {
            "name": self.name,
            "sensor": self.sensor,
            "scenario": self.scenario,
            "seed": self.seed,
            "n_readings": f.n_readings,
            "n_dropped": self.n_dropped,
            "peak_error_m": f.peak_error_m,
            "mass_near_peak": f.mass_near_peak,
            "truth_in_hdr": f.truth_in_hdr,
            "hdr_volume_m3": f.hdr_volume_m3,
            "peak_m": [float(v) for v in f.peak_m],
            "first_peak_near_s": self.first_peak_near_s,
            "first_concentrated_s": self.first_concentrated_s,
            "first_truth_in_hdr_s": self.first_truth_in_hdr_s,
            "held_peak_near_s": self.held_peak_near_s,
            "held_concentrated_s": self.held_concentrated_s,
            "held_truth_in_hdr_s": self.held_truth_in_hdr_s,
            "truth_to_grid_m": self.truth_to_grid_m,
            "steps": [
                {
                    "t_s": s.t_s,
                    "peak_error_m": s.peak_error_m,
                    "mass_near_peak": s.mass_near_peak,
                    "truth_in_hdr": s.truth_in_hdr,
                    "hdr_volume_m3": s.hdr_volume_m3,
                    "n_readings": s.n_readings,
                }
                for s in self.steps
            ],
        }


# -- reading a log --------------------------------------------------------------------------
def read_trial(path: str | Path, observations: str = "logged") -> TrialReadings:
    """The readings of one trial log (MCAP).

    observations: "logged" takes the frontend observations recorded in the log; "frontend"
    re-runs today's frontend (the trial's sensor and scenario configuration) on the logged raw
    samples, as ``oio-slam replay`` does. Each observation belongs to the action whose joint
    state precedes it in the log. Raises LogError for a log without joint states or ground
    truth."""
    from oio_slam.io import TrialLogReader
    from oio_slam.kinematics import ArmModel
    from oio_slam.types import JointState, Observation, SensorSample

    if observations not in OBSERVATION_SOURCES:
        raise ConfigError(
            f"observations must be one of {OBSERVATION_SOURCES}, got {observations!r}"
        )
    path = Path(path)
    reader = TrialLogReader(path)
    if not reader.has_truth:
        raise LogError(f"{path} holds no ground truth: the check needs a simulated trial")
    cfg = reader.config or {}
    sensor = str(cfg.get("sensor", "mox"))
    scenario = cfg.get("scenario")
    scenario = "default" if scenario in (None, "None", "") else str(scenario)
    seed = cfg.get("seed")
    frontend = None
    if observations == "frontend":
        from oio_slam.frontend import Frontend
        from oio_slam.trial import frontend_config

        frontend = Frontend(frontend_config(sensor, scenario))
    joints: list[JointState] = []
    obs: list[tuple[int, Observation]] = []
    samples: list[SensorSample] = []

    def flush_samples() -> None:
        if frontend is not None and joints:
            for o in frontend.feed_many(samples) + frontend.flush():
                obs.append((len(joints) - 1, o))
        samples.clear()

    for entry in reader.records():
        rec = entry.value
        if isinstance(rec, JointState):
            flush_samples()
            joints.append(rec)
        elif isinstance(rec, SensorSample):
            samples.append(rec)
        elif isinstance(rec, Observation) and frontend is None and joints:
            obs.append((len(joints) - 1, rec))
    flush_samples()
    if not joints:
        raise LogError(f"{path} holds no joint states: nothing to check")
    arm = ArmModel.default()
    sensors = np.array([arm.positions(js.q_rad)[1:] for js in joints])  # (K, S, 3)
    keep = [(k, o) for k, o in obs if 0 <= o.sensor_id < sensors.shape[1] and math.isfinite(o.rssi)]
    n_dropped = len(obs) - len(keep)
    if n_dropped:
        logger.warning(
            "%s: %d observations dropped (rssi not finite or unknown sensor)", path.name, n_dropped
        )
    return TrialReadings(
        name=path.stem,
        sensor=sensor,
        scenario=scenario,
        seed=None if seed is None else int(seed),
        t_s=np.array([js.t_s for js in joints], dtype=np.float64),
        sensors_m=sensors,
        obs_action=np.array([k for k, _ in keep], dtype=np.intp),
        obs_sensor=np.array([o.sensor_id for _, o in keep], dtype=np.intp),
        obs_rssi=np.array([o.rssi for _, o in keep], dtype=np.float64),
        source_m=np.asarray(reader.truth.sources_m, dtype=np.float64)[0].copy(),
        n_dropped=n_dropped,
    )


# -- the posterior --------------------------------------------------------------------------
def posterior_model(model, sigma: str):
    """The range model the posterior uses: ``model`` itself for "honest"; for "independent"
    the same model with its readings taken as independent (correlation time 1)."""
    if sigma == "honest":
        return model
    if sigma == "independent":
        return dataclasses.replace(model, correlation_readings=1.0)
    raise ConfigError(f"sigma must be one of {SIGMAS}, got {sigma!r}")


def make_belief(model, config: IdealPosteriorConfig, workspace=None):
    """A fresh GridBelief over the workspace (default: the SO-101's, as the trials use) with
    the check's grid and strength marginal, and the sigma config.sigma asks for."""
    from oio_slam.estimation.belief import GridBelief, GridBeliefConfig

    if workspace is None:
        from oio_slam.kinematics import ArmModel
        from oio_slam.trial import workspace_for

        workspace = workspace_for(ArmModel.default())
    cfg = GridBeliefConfig(
        resolution_m=config.resolution_m,
        margin_m=config.margin_m,
        strength_offsets_db=config.strength_offsets_db,
        strength_prior_sigma_db=config.strength_prior_sigma_db,
    )
    return GridBelief.for_workspace(workspace, posterior_model(model, config.sigma), cfg)


def hdr_mask(weights: np.ndarray, mass: float) -> np.ndarray:
    """(N,) bool: the highest-density region of cell weights (N,) summing to 1, the fewest
    cells (largest first) whose mass reaches ``mass`` (ties at the boundary all kept)."""
    w = np.asarray(weights, dtype=np.float64)
    order = np.argsort(w)[::-1]
    cum = np.cumsum(w[order])
    n = int(np.searchsorted(cum, mass * cum[-1])) + 1
    n = min(n, w.size)
    return w >= w[order[n - 1]]


def score(
    belief, source_m: np.ndarray, config: IdealPosteriorConfig, t_s: float, truth_cell: int
) -> StepScore:
    """The posterior's scores against the true source (3,) [m] whose nearest cell is
    truth_cell."""
    w = belief.weights()
    peak = belief.peak()
    region = hdr_mask(w, config.hdr_mass)
    return StepScore(
        t_s=float(t_s),
        peak_m=peak,
        peak_error_m=float(np.linalg.norm(peak - source_m)),
        mass_near_peak=belief.mass_within(peak, config.radius_m),
        truth_in_hdr=bool(region[truth_cell]),
        hdr_volume_m3=float(np.count_nonzero(region)) * config.resolution_m**3,
        n_readings=int(belief.n_readings),
    )


def run_check(
    readings: TrialReadings, model, config: IdealPosteriorConfig, belief=None
) -> TrialResult:
    """The ideal posterior of one trial, action by action. model: the calibrated range model
    (the honest one; config.sigma chooses the sigma). belief: a GridBelief at its prior to
    reuse (its .fresh() is taken; None builds one with :func:`make_belief`)."""
    b = make_belief(model, config) if belief is None else belief.fresh()
    src = np.asarray(readings.source_m, dtype=np.float64)
    d_truth = np.linalg.norm(b.cells_m - src, axis=1)
    truth_cell = int(np.argmin(d_truth))
    steps: list[StepScore] = []
    order = np.argsort(readings.obs_action, kind="stable")
    acts, sens, rssi = (
        readings.obs_action[order],
        readings.obs_sensor[order],
        readings.obs_rssi[order],
    )
    lo = 0
    for k, t in enumerate(readings.t_s):
        hi = int(np.searchsorted(acts, k, side="right"))
        if hi > lo:
            kp = max(k - config.lag_steps, 0)
            b.update(rssi[lo:hi], readings.sensors_m[kp, sens[lo:hi]])
        lo = hi
        steps.append(score(b, src, config, float(t), truth_cell))
    if not steps:
        raise LogError(f"{readings.name}: no actions to check")
    t_all = np.array([s.t_s for s in steps])
    near = _first_and_held(t_all, [s.peak_error_m <= config.radius_m for s in steps])
    conc = _first_and_held(t_all, [s.mass_near_peak >= config.concentrated_mass for s in steps])
    inside = _first_and_held(t_all, [s.truth_in_hdr for s in steps])
    return TrialResult(
        name=readings.name,
        sensor=readings.sensor,
        scenario=readings.scenario,
        seed=readings.seed,
        steps=tuple(steps),
        first_peak_near_s=near[0],
        first_concentrated_s=conc[0],
        first_truth_in_hdr_s=inside[0],
        held_peak_near_s=near[1],
        held_concentrated_s=conc[1],
        held_truth_in_hdr_s=inside[1],
        truth_to_grid_m=float(d_truth[truth_cell]),
        n_dropped=readings.n_dropped,
    )


def _first_and_held(t_s: np.ndarray, hits: Sequence[bool]) -> tuple[float | None, float | None]:
    """(first time [s] of a hit, time from which every later action is a hit), None where
    there is none (held: the last action is not a hit)."""
    h = np.asarray(hits, dtype=bool)
    if not h.any():
        return None, None
    first = float(t_s[int(np.argmax(h))])
    if not h[-1]:
        return first, None
    misses = np.flatnonzero(~h)
    return first, float(t_s[0 if misses.size == 0 else int(misses[-1]) + 1])


def check_logs(
    paths: Iterable[str | Path], config: IdealPosteriorConfig, observations: str = "logged"
) -> list[TrialResult]:
    """:func:`run_check` on every log, each with the range model its trial loaded
    (:func:`oio_slam.trial.load_range_model` for the log's sensor and scenario)."""
    from oio_slam.trial import load_range_model

    beliefs: dict[tuple[str, str], GridBelief] = {}
    out = []
    for p in paths:
        r = read_trial(p, observations)
        key = (r.sensor, r.scenario)
        if key not in beliefs:
            beliefs[key] = make_belief(load_range_model(r.sensor, r.scenario), config)
        b = beliefs[key]
        out.append(run_check(r, b.likelihood.model, config, belief=b))
    return out


# -- summaries ------------------------------------------------------------------------------
def _stats(values: Sequence[float]) -> dict:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if v.size == 0:
        return {"median": None, "mean": None, "n": 0}
    return {"median": float(np.median(v)), "mean": float(np.mean(v)), "n": int(v.size)}


def summarise(results: Sequence[TrialResult]) -> list[dict]:
    """One row per (scenario, sensor): n logs, median/mean of the final peak error [m], mass
    near the peak and 90 % region volume [m^3], the fraction with the truth in that region,
    and per event how many logs reached it and the median/mean time [s] among those."""
    groups: dict[tuple[str, str], list[TrialResult]] = {}
    for r in results:
        groups.setdefault((r.scenario, r.sensor), []).append(r)
    rows = []
    for (scenario, sensor), rs in sorted(groups.items()):
        row = {
            "scenario": scenario,
            "sensor": sensor,
            "n": len(rs),
            "peak_error_m": _stats([r.final.peak_error_m for r in rs]),
            "mass_near_peak": _stats([r.final.mass_near_peak for r in rs]),
            "truth_in_hdr_fraction": float(np.mean([r.final.truth_in_hdr for r in rs])),
            "hdr_volume_m3": _stats([r.final.hdr_volume_m3 for r in rs]),
        }
        for key in (
            "first_peak_near_s",
            "first_concentrated_s",
            "first_truth_in_hdr_s",
            "held_peak_near_s",
            "held_concentrated_s",
            "held_truth_in_hdr_s",
        ):
            row[key] = _stats([getattr(r, key) for r in rs])
        rows.append(row)
    return rows


def _f(v, spec: str, scale: float = 1.0) -> str:
    return "-" if v is None else f"{v * scale:{spec}}"


def format_results(results: Sequence[TrialResult], config: IdealPosteriorConfig) -> str:
    """Plain-text table: one line per log, then the summary rows (volumes in litres). Event
    times read "first/held-from" [s], "-" for never."""
    r_cm = f"{100 * config.radius_m:.0f} cm"
    hdr = f"{100 * config.hdr_mass:.0f} %"

    def ev(r: TrialResult, name: str) -> str:
        return f"{_f(getattr(r, 'first_' + name), '.0f')}/{_f(getattr(r, 'held_' + name), '.0f')}"

    title = (
        f"ideal posterior: sigma {config.sigma}, lag {config.lag_steps} actions, "
        f"{100 * config.resolution_m:.0f} cm grid; events: peak within {r_cm} of the "
        f"truth (near), mass within {r_cm} of the peak >= {config.concentrated_mass:.2f} "
        f"(conc), truth in the {hdr} region (in), as first/held-from time [s]"
    )
    columns = (
        f"{'log':32s} {'seed':>4s} {'peak err':>8s} {'m@peak':>6s} {'truth':>5s} "
        f"{'vol L':>6s} {'near':>7s} {'conc':>7s} {'in':>7s}"
    )
    lines = [title, columns]
    for r in results:
        f = r.final
        lines.append(
            f"{r.name:32s} {'-' if r.seed is None else str(r.seed):>4s} {f.peak_error_m:8.3f} "
            f"{f.mass_near_peak:6.2f} {'in' if f.truth_in_hdr else 'out':>5s} "
            f"{1e3 * f.hdr_volume_m3:6.2f} {ev(r, 'peak_near_s'):>7s} "
            f"{ev(r, 'concentrated_s'):>7s} {ev(r, 'truth_in_hdr_s'):>7s}"
        )
    lines += [
        "",
        (
            "summary: median / mean at the end; per event the logs where it held at "
            "the end, and the median held-from time [s] among them"
        ),
    ]
    lines.append(
        f"{'scenario':10s} {'sensor':6s} {'n':>3s} {'peak err m':>13s} "
        f"{'m@peak':>11s} {'in':>5s} {'vol L':>13s} {'near':>9s} {'conc':>9s} "
        f"{'in':>9s}"
    )
    for row in summarise(results):

        def mm(st: dict, spec: str, scale: float = 1.0) -> str:
            return f"{_f(st['median'], spec, scale)} / {_f(st['mean'], spec, scale)}"

        def held(st: dict) -> str:
            return f"{st['n']}, {_f(st['median'], '.0f')}"

        lines.append(
            f"{row['scenario']:10s} {row['sensor']:6s} {row['n']:3d} "
            f"{mm(row['peak_error_m'], '.3f'):>13s} {mm(row['mass_near_peak'], '.2f'):>11s} "
            f"{row['truth_in_hdr_fraction']:5.2f} {mm(row['hdr_volume_m3'], '.1f', 1e3):>13s} "
            f"{held(row['held_peak_near_s']):>9s} {held(row['held_concentrated_s']):>9s} "
            f"{held(row['held_truth_in_hdr_s']):>9s}"
        )
    return "\n".join(lines)


def results_json(results: Sequence[TrialResult], config: IdealPosteriorConfig) -> dict:
    """{"config": ..., "logs": [...], "summary": [...]} for json.dump (SI units)."""
    cfg = dataclasses.asdict(config)
    cfg["strength_offsets_db"] = list(cfg["strength_offsets_db"])
    return {"config": cfg, "logs": [r.to_dict() for r in results], "summary": summarise(results)}
