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

Candidate measurement models (``model``), each a stated likelihood:

- ``inflated``: the readings independent, each at the model's effective sigma (its
  single-reading sigma inflated by sqrt of the readings' correlation time, what the
  estimators use);
- ``independent``: the readings independent at the single-reading sigma, an over-confident
  posterior that shows where the readings point when taken at face value;
- ``ar1``: first-order Gauss-Markov residuals per chain of readings (one per sensor, or one
  for the nose: ``ar1_chain``), prewhitened exactly; non-detections break the chain
  (:class:`oio_slam.estimation.belief.GridBelief`, ``residuals="ar1"``).

``lag_steps`` attaches the observations of action k to the sensor positions of action
k - lag_steps (the sensor reports air it sampled earlier); ``fit_lag`` instead runs one
posterior per lag 0..max_lag_steps and, after every action, scores the one whose readings so
far have the largest marginal likelihood (the lag fitted online, from the past only).
``response = "forward"`` instead predicts each reading through the sensor's rise/decay
response (:mod:`oio_slam.models.response`) applied to the predicted air along the sensor's
path, the path between two logged actions interpolated linearly on ``response_substeps``
grid times (:func:`response_predictions`); the time constants are the frontend's
``[frontend.dynamics]`` ones of the log's sensor kind.

The plume's drift (``drift``): the mean model's advection-diffusion term w (RssiModel.drift_per_m,
w = V / (2 D) for a mean flow V and eddy diffusivity D):

- ``none``: w = 0, the isotropic log-distance mean (the estimators' model today);
- ``marginal``: w marginalised over a small grid of horizontal drifts (w = 0 with prior mass
  ``drift_zero_mass``, the rest shared by ``drift_magnitudes_per_m`` x ``drift_directions``
  equally spaced directions), one posterior per drift, mixed by prior times evidence;
- ``oracle``: the world's mean wind V (the log's scenario) and the stated
  ``drift_diffusivity_m2_s`` D, w = V / (2 D): an upper bound of what knowing the flow gives;
- ``fixed``: the given ``drift_fixed_per_m`` (e.g. a drift fitted to other trials' readings,
  scripts/fit_drift.py).

The declaration rule "mass within radius_m of the peak >= declare_mass" is scored too: when it
would first fire and whether the peak was then within radius_m of the truth.

Both fingertip sensors at once (logs of a nose that reads every sensor in every action,
``NoseConfig.read_mode = "all"``): ``readings = "alternate"`` keeps only sensor k mod S of
action k (the alternating nose's share of the same path); ``pair`` chooses how the two
simultaneous readings z0, z1 of an action enter (:class:`PairPosterior`, noise
:class:`PairNoise` calibrated on other logs by :func:`calibrate_pair_noise`):

- ``none``: each reading on its own under ``model`` (both sensors independent);
- ``pair``: their mean (z0 + z1) / 2 about the mean prediction, at the common-mode sigma, and
  their difference z0 - z1 about the predicted difference (the source strength cancels), at
  the difference sigma, the two independent; with one non-detection the detection's term
  and the non-detection's one-sided term conditional on it (the bivariate normal the two
  terms imply), with two the nearer sensor's one-sided term;
- ``difference``: the difference of two detections alone (actions with a non-detection, or
  one reading, add nothing).

The application layer: this module reads trial logs; it does not print.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from oio_slam.errors import ConfigError, LogError, MeasurementError
from oio_slam.estimation.belief import AR1_CHAINS
from oio_slam.models.pair import PairNoise, pair_rows
from oio_slam.models.rssi import STILL_RADIUS_M, StillTracker

if TYPE_CHECKING:
    from oio_slam.estimation.belief import GridBelief

logger = logging.getLogger(__name__)

MODELS = ("inflated", "independent", "ar1")
OBSERVATION_SOURCES = ("logged", "frontend")
DRIFTS = ("none", "marginal", "oracle", "fixed")
#: IdealPosteriorConfig.readings: every logged reading, or the alternating nose's share
READINGS = ("logged", "alternate")
#: IdealPosteriorConfig.pair: how the two sensors' simultaneous readings enter
PAIR_MODELS = ("none", "pair", "difference")
#: IdealPosteriorConfig.response: the reading at the sensor's position, or the forward model
RESPONSES = ("none", "forward")


@dataclass(frozen=True, slots=True, kw_only=True)
class IdealPosteriorConfig:
    """model: the measurement model, "inflated", "independent" or "ar1" (module docstring).
    ar1_chain: with "ar1", "sensor" (one chain per sensor) or "nose" (one chain over all
    readings in time order). ar1_phi: the AR(1) coefficient per action (None: from the
    model's correlation time). lag_steps: observations of action k go to the sensor positions
    of action k - lag_steps (the first actions' to action 0). fit_lag: choose the lag online
    among 0..max_lag_steps by marginal likelihood (lag_steps is then ignored).
    resolution_m: grid spacing [m]. margin_m: how far the grid reaches beyond the workspace
    [m] (sources may sit just outside the arm's reach). strength_offsets_db: source strengths
    marginalised, as offsets from the calibrated A [dB]; strength_prior_sigma_db: their
    Gaussian prior [dB]. radius_m: the "near" radius for the peak's error and the mass about
    the peak [m]. hdr_mass: the mass of the highest-density region. concentrated_mass: the
    mass within radius_m of the peak that counts as concentrated. declare_mass: the mass
    within radius_m of the peak at which the declaration rule fires. sigma_profile: "model"
    (each cell at the sigma of its distance when the range model's sigma grows with
    distance) or "constant" (the far-field sigma everywhere; GridBeliefConfig.sigma_profile).
    drift: "none", "marginal" or "oracle" (module docstring). drift_magnitudes_per_m: with
    "marginal", the non-zero drift magnitudes |w| [1/m]; drift_directions: how many equally
    spaced horizontal directions each takes (the first along +x); drift_zero_mass: the prior
    mass on w = 0. drift_diffusivity_m2_s: with "oracle", the eddy diffusivity D [m^2/s] in
    w = V / (2 D). drift_fixed_per_m: with "fixed", the drift w (3,) [1/m].
    readings: "logged" (every reading) or "alternate" (sensor k mod S of action k only).
    pair: "none", "pair" or "difference" (module docstring; the last two need a PairNoise,
    model "inflated" and drift "none"). response: "none" (each reading predicted at its
    sensor position, lag_steps) or "forward" (through the sensor's response along its path;
    lag 0, no pair). response_substeps: grid times per action of the forward model (10: the
    MOX samples of a 1 s action). response_tau_scale: the response's time constants are the
    frontend's times this (1: the sensor's own; other values probe what the readings prefer)."""

    model: str = "inflated"
    ar1_chain: str = "sensor"
    ar1_phi: float | None = None
    lag_steps: int = 0
    fit_lag: bool = False
    max_lag_steps: int = 6
    resolution_m: float = 0.02
    margin_m: float = 0.05
    strength_offsets_db: tuple[float, ...] = tuple(float(v) for v in range(-24, 25, 2))
    strength_prior_sigma_db: float = 6.0
    radius_m: float = 0.10
    hdr_mass: float = 0.90
    concentrated_mass: float = 0.90
    declare_mass: float = 0.95
    sigma_profile: str = "model"
    drift: str = "none"
    # 8 and 25 /m: about 15 and 46 dB between straight up- and downwind at 10 cm
    drift_magnitudes_per_m: tuple[float, ...] = (8.0, 25.0)
    drift_directions: int = 8
    drift_zero_mass: float = 0.5
    # fitted to the `default` world's mean field (docs/results/drift.md): |w| = 25 /m at 7 cm/s
    drift_diffusivity_m2_s: float = 1.4e-3
    drift_fixed_per_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    readings: str = "logged"
    pair: str = "none"
    response: str = "none"
    response_substeps: int = 10
    response_tau_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.response not in RESPONSES:
            raise ConfigError(f"response must be one of {RESPONSES}, got {self.response!r}")
        if not (isinstance(self.response_substeps, int) and self.response_substeps >= 1):
            raise ConfigError(
                f"response_substeps must be an integer >= 1, got {self.response_substeps!r}"
            )
        if not (math.isfinite(self.response_tau_scale) and self.response_tau_scale > 0):
            raise ConfigError(
                f"response_tau_scale must be a positive number, got {self.response_tau_scale!r}"
            )
        if self.response == "forward" and (
            self.lag_steps != 0 or self.fit_lag or self.pair != "none"
        ):
            raise ConfigError(
                "the forward response places each reading in time itself: use it with lag 0, "
                "no fitted lag and pair 'none'"
            )
        if self.readings not in READINGS:
            raise ConfigError(f"readings must be one of {READINGS}, got {self.readings!r}")
        if self.pair not in PAIR_MODELS:
            raise ConfigError(f"pair must be one of {PAIR_MODELS}, got {self.pair!r}")
        if self.pair != "none" and (self.model != "inflated" or self.drift != "none"):
            raise ConfigError(
                f"pair {self.pair!r} needs model 'inflated' and drift 'none' "
                f"(got {self.model!r}, {self.drift!r})"
            )
        if self.drift not in DRIFTS:
            raise ConfigError(f"drift must be one of {DRIFTS}, got {self.drift!r}")
        mags = self.drift_magnitudes_per_m
        if not mags or not all(math.isfinite(v) and v > 0 for v in mags):
            raise ConfigError(
                f"drift_magnitudes_per_m must be positive finite numbers [1/m], got {mags!r}"
            )
        if not (isinstance(self.drift_directions, int) and self.drift_directions >= 1):
            raise ConfigError(
                f"drift_directions must be an integer >= 1, got {self.drift_directions!r}"
            )
        if not (0.0 < self.drift_zero_mass < 1.0):
            raise ConfigError(f"drift_zero_mass must be in (0, 1), got {self.drift_zero_mass!r}")
        if not (math.isfinite(self.drift_diffusivity_m2_s) and self.drift_diffusivity_m2_s > 0):
            raise ConfigError(
                "drift_diffusivity_m2_s must be a positive finite number [m^2/s], "
                f"got {self.drift_diffusivity_m2_s!r}"
            )
        fixed = tuple(self.drift_fixed_per_m)
        if len(fixed) != 3 or not all(math.isfinite(v) for v in fixed):
            raise ConfigError(f"drift_fixed_per_m must be three finite numbers, got {fixed!r}")
        if self.model not in MODELS:
            raise ConfigError(f"model must be one of {MODELS}, got {self.model!r}")
        for name in ("lag_steps", "max_lag_steps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ConfigError(f"{name} must be an integer >= 0, got {v!r}")
        for name in ("resolution_m", "radius_m", "strength_prior_sigma_db"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"IdealPosteriorConfig.{name} must be positive, got {v!r}")
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise ConfigError(f"IdealPosteriorConfig.margin_m must be >= 0, got {self.margin_m!r}")
        for name in ("hdr_mass", "concentrated_mass", "declare_mass"):
            v = getattr(self, name)
            if not (0.0 < v < 1.0):
                raise ConfigError(f"IdealPosteriorConfig.{name} must be in (0, 1), got {v!r}")
        if self.ar1_chain not in AR1_CHAINS:
            raise ConfigError(f"ar1_chain must be one of {AR1_CHAINS}, got {self.ar1_chain!r}")
        belief_config(self)  # the grid's own checks (ar1_phi)

    @property
    def label(self) -> str:
        """A short name of the model and lag: "ar1/sensor, lag fit<=6", "inflated, lag 2"."""
        m = self.model
        if m == "ar1":
            phi = "" if self.ar1_phi is None else f" phi {self.ar1_phi:g}"
            m = f"ar1/{self.ar1_chain}{phi}"
        lag = f"fit<={self.max_lag_steps}" if self.fit_lag else str(self.lag_steps)
        pair = "" if self.pair == "none" else f", {self.pair}"
        alt = ", alternate readings" if self.readings == "alternate" else ""
        if self.response == "forward":
            tau = "" if self.response_tau_scale == 1.0 else f" tau x{self.response_tau_scale:g}"
            return f"{m}, response forward{tau}{drift_label(self)}{alt}"
        return f"{m}{pair}, lag {lag}{drift_label(self)}{alt}"


def drift_label(config: IdealPosteriorConfig) -> str:
    """The drift part of a label: ", drift marginal", ", drift oracle D 0.0014" or ""."""
    if config.drift == "none":
        return ""
    if config.drift == "oracle":
        return f", drift oracle D {config.drift_diffusivity_m2_s:g}"
    if config.drift == "fixed":
        return ", drift fixed ({:.1f}, {:.1f}, {:.1f})".format(*config.drift_fixed_per_m)
    return ", drift marginal"


@dataclass(frozen=True, slots=True)
class DriftHypotheses:
    """The drifts a check's posterior mixes: drifts_per_m (H, 3) [1/m] and their log prior
    (H,) [nats] (normalised)."""

    drifts_per_m: np.ndarray
    log_prior: np.ndarray


def _vec3(v) -> tuple[float, float, float]:
    """A (3,) vector as a tuple of floats."""
    x, y, z = (float(c) for c in np.asarray(v, dtype=np.float64).reshape(3))
    return (x, y, z)


def drift_hypotheses(
    config: IdealPosteriorConfig, wind_mps: Sequence[float] | np.ndarray | None = None
) -> DriftHypotheses:
    """The drift hypotheses of config.drift: w = 0 alone ("none"), the grid of
    horizontal drifts ("marginal"), V / (2 D) of the world's mean wind wind_mps (3,) [m/s]
    ("oracle"; ConfigError without a wind), or drift_fixed_per_m ("fixed")."""
    if config.drift == "none":
        return DriftHypotheses(np.zeros((1, 3)), np.zeros(1))
    if config.drift == "fixed":
        return DriftHypotheses(np.asarray(config.drift_fixed_per_m, float)[None, :], np.zeros(1))
    if config.drift == "oracle":
        if wind_mps is None:
            raise ConfigError("the oracle drift needs the world's mean wind (a known scenario)")
        w = np.asarray(wind_mps, dtype=np.float64).reshape(3) / (
            2.0 * config.drift_diffusivity_m2_s
        )
        return DriftHypotheses(w[None, :], np.zeros(1))
    k = config.drift_directions
    ang = 2.0 * math.pi * np.arange(k) / k
    unit = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(k)])
    mags = np.asarray(config.drift_magnitudes_per_m, dtype=np.float64)
    drifts = np.vstack([np.zeros((1, 3)), (mags[:, None, None] * unit[None]).reshape(-1, 3)])
    rest = (1.0 - config.drift_zero_mass) / (drifts.shape[0] - 1)
    prior = np.concatenate([[config.drift_zero_mass], np.full(drifts.shape[0] - 1, rest)])
    return DriftHypotheses(drifts, np.log(prior))


def scenario_wind(scenario: str) -> np.ndarray | None:
    """(3,) the mean wind [m/s] of a scenario (name or path) by its plume model, None when
    it cannot be loaded."""
    from oio_slam.errors import OioSlamError
    from oio_slam.sim.scenario import load_scenario

    try:
        sc = load_scenario(scenario)
    except (OioSlamError, OSError) as e:
        logger.warning("no mean wind for scenario %r: %s", scenario, e)
        return None
    cfg = sc.puff if sc.plume_model == "puff" else sc.steady
    return np.asarray(cfg.wind_mps, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class TrialReadings:
    """What one trial's log gives the check.

    name: the log's file stem. sensor, scenario, seed: from the log's config (scenario
    "default" when the log names none). t_s: (K,) time of each action [s].
    sensors_m: (K, S, 3) sensor positions at each action [m] (FK of the encoder readings).
    obs_action: (M,) action index of each observation; obs_sensor: (M,) its sensor id;
    obs_rssi: (M,) its rssi [dB]. source_m: (3,) the true target source [m].
    n_dropped: observations left out (not finite, or an unknown sensor id). algo: the
    trial's policy (None when the log names none).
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
    algo: str | None = None

    @property
    def simultaneous(self) -> bool:
        """Some action holds readings of two different sensors (a nose that reads every
        sensor in every action)."""
        for k in np.unique(self.obs_action):
            if np.unique(self.obs_sensor[self.obs_action == k]).size > 1:
                return True
        return False


@dataclass(frozen=True, slots=True)
class StepScore:
    """The posterior after one action. t_s [s]; peak_m (3,) [m]; peak_error_m: peak to the
    true source [m]; mass_near_peak: mass within radius_m of the peak; truth_in_hdr: the
    truth's cell lies in the highest-density region; hdr_volume_m3: that region's volume
    [m^3]; n_readings: readings used so far; lag_steps: the sensor lag of this posterior
    [actions] (the fitted one with fit_lag); log_evidence: the log marginal likelihood of the
    readings so far under it [nats]; drift_per_m: the posterior mean of the drift (3,) [1/m]
    (0 without one)."""

    t_s: float
    peak_m: np.ndarray
    peak_error_m: float
    mass_near_peak: float
    truth_in_hdr: bool
    hdr_volume_m3: float
    n_readings: int
    lag_steps: int = 0
    log_evidence: float = 0.0
    drift_per_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class TrialResult:
    """The check on one trial: its readings' identity, the per-action scores, the first
    time [s] each event happened and the time from which it held to the end of the trial
    (None: never / not at the end). The events: the peak within radius_m of the truth
    ("peak_near"), the mass within radius_m of the peak >= concentrated_mass
    ("concentrated"), the truth in the highest-density region ("truth_in_hdr"; true at the
    flat prior, so its held-from time is the informative one). truth_to_grid_m: distance
    from the truth to its nearest cell [m] (at most about 0.9 cell inside the grid).
    declared_s: when the declaration rule (mass within radius_m of the peak >= declare_mass)
    would first fire [s] (None: never); declared_error_m: the peak's error then [m];
    declared_right: that error is within radius_m (None without a declaration)."""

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
    declared_s: float | None = None
    declared_error_m: float | None = None
    declared_right: bool | None = None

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
            "declared_s": self.declared_s,
            "declared_error_m": self.declared_error_m,
            "declared_right": self.declared_right,
            "lag_steps": f.lag_steps,
            "log_evidence": f.log_evidence,
            "drift_per_m": list(f.drift_per_m),
            "steps": [
                {
                    "t_s": s.t_s,
                    "peak_error_m": s.peak_error_m,
                    "mass_near_peak": s.mass_near_peak,
                    "truth_in_hdr": s.truth_in_hdr,
                    "hdr_volume_m3": s.hdr_volume_m3,
                    "n_readings": s.n_readings,
                    "lag_steps": s.lag_steps,
                    "log_evidence": s.log_evidence,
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
        algo=None if cfg.get("algo") is None else str(cfg.get("algo")),
    )


# -- the posterior --------------------------------------------------------------------------
def posterior_model(model, config: IdealPosteriorConfig):
    """The range model the posterior uses: ``model`` itself, except for "independent": the
    same model with its readings taken as independent (correlation time 1)."""
    if config.model == "independent":
        return dataclasses.replace(model, correlation_readings=1.0)
    return model


def belief_config(config: IdealPosteriorConfig):
    """The GridBeliefConfig of the check's grid, strength marginal and residual model."""
    from oio_slam.estimation.belief import GridBeliefConfig

    return GridBeliefConfig(
        resolution_m=config.resolution_m,
        margin_m=config.margin_m,
        strength_offsets_db=config.strength_offsets_db,
        strength_prior_sigma_db=config.strength_prior_sigma_db,
        residuals="ar1" if config.model == "ar1" else "inflated",
        ar1_chain=config.ar1_chain,
        ar1_phi=config.ar1_phi,
        sigma_profile=config.sigma_profile,
    )


def make_belief(model, config: IdealPosteriorConfig, workspace=None):
    """A fresh GridBelief over the workspace (default: the SO-101's, as the trials use) with
    the check's grid, strength marginal and measurement model (config.model)."""
    from oio_slam.estimation.belief import GridBelief

    if workspace is None:
        from oio_slam.kinematics import ArmModel
        from oio_slam.trial import workspace_for

        workspace = workspace_for(ArmModel.default())
    return GridBelief.for_workspace(
        workspace, posterior_model(model, config), belief_config(config)
    )


def make_beliefs(
    model,
    config: IdealPosteriorConfig,
    drifts: DriftHypotheses,
    workspace=None,
    pair_noise: PairNoise | None = None,
):
    """One fresh GridBelief per drift hypothesis (:func:`make_belief` of the model with that
    drift; the model itself for a zero drift when it has none), on the same cells. With
    config.pair "pair" or "difference", one :class:`PairPosterior` with pair_noise instead
    (ConfigError without it)."""
    if config.pair != "none":
        if pair_noise is None:
            raise ConfigError(
                f"pair {config.pair!r} needs the pair noise (calibrate_pair_noise on other logs)"
            )
        return [PairPosterior(make_belief(model, config, workspace), pair_noise, config.pair)]
    out = []
    for w in drifts.drifts_per_m:
        if not np.any(w) and not getattr(model, "has_drift", False):
            m = model
        else:
            m = dataclasses.replace(model, drift_per_m=tuple(float(v) for v in w))
        out.append(make_belief(m, config, workspace))
    return out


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
    belief,
    source_m: np.ndarray,
    config: IdealPosteriorConfig,
    t_s: float,
    truth_cell: int,
    lag_steps: int = 0,
) -> StepScore:
    """The posterior's scores against the true source (3,) [m] whose nearest cell is
    truth_cell; lag_steps: the lag the belief was updated with [actions]."""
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
        lag_steps=int(lag_steps),
        log_evidence=float(belief.log_evidence),
    )


def score_mixture(
    beliefs: Sequence,
    drifts: DriftHypotheses,
    source_m: np.ndarray,
    config: IdealPosteriorConfig,
    t_s: float,
    truth_cell: int,
    lag_steps: int = 0,
) -> StepScore:
    """:func:`score` of the mixture of beliefs (one per drift hypothesis, on the same cells),
    each weighed by its prior times its evidence; one belief is scored as it is."""
    if len(beliefs) == 1:
        out = score(beliefs[0], source_m, config, t_s, truth_cell, lag_steps)
        return dataclasses.replace(out, drift_per_m=_vec3(drifts.drifts_per_m[0]))
    lw = drifts.log_prior + np.array([b.log_evidence for b in beliefs])
    top = float(lw.max())
    post = np.exp(lw - top)
    log_evidence = top + math.log(float(post.sum()))
    post /= post.sum()
    w = np.zeros(beliefs[0].cells_m.shape[0])
    for pw, b in zip(post, beliefs, strict=True):
        w += pw * b.weights()
    cells = beliefs[0].cells_m
    peak = cells[int(np.argmax(w))].copy()
    near = np.linalg.norm(cells - peak, axis=1) <= config.radius_m
    region = hdr_mask(w, config.hdr_mass)
    return StepScore(
        t_s=float(t_s),
        peak_m=peak,
        peak_error_m=float(np.linalg.norm(peak - source_m)),
        mass_near_peak=float(w[near].sum()),
        truth_in_hdr=bool(region[truth_cell]),
        hdr_volume_m3=float(np.count_nonzero(region)) * config.resolution_m**3,
        n_readings=int(beliefs[0].n_readings),
        lag_steps=int(lag_steps),
        log_evidence=float(log_evidence),
        drift_per_m=_vec3(post @ drifts.drifts_per_m),
    )


def still_times(readings: TrialReadings, radius_m: float = STILL_RADIUS_M) -> np.ndarray:
    """(K, S) how long each sensor had held still for a reading arriving at action k [s]
    (:class:`~oio_slam.models.rssi.StillTracker`, as the trial's estimators see it)."""
    tracker = StillTracker(radius_m)
    n_sensors = readings.sensors_m.shape[1]
    out = np.zeros((readings.t_s.size, n_sensors))
    for k, t in enumerate(readings.t_s):
        tracker.add(float(t), readings.sensors_m[k])
        out[k] = [tracker.still_s(i) for i in range(n_sensors)]
    return out


def lagged_updates(readings: TrialReadings, lag_steps: int, still: np.ndarray | None = None):
    """Per action k of the trial: (its readings (R,) [dB], the sensor positions of action
    k - lag_steps (R, 3) [m] (action 0's for the first actions), their sensor ids (R,), how
    long their sensors had held still (R,) [s]). still: :func:`still_times` of the readings
    when the caller has it (None: computed here)."""
    if still is None:
        still = still_times(readings)
    order = np.argsort(readings.obs_action, kind="stable")
    acts, sens, rssi = (
        readings.obs_action[order],
        readings.obs_sensor[order],
        readings.obs_rssi[order],
    )
    lo = 0
    for k in range(readings.t_s.size):
        hi = int(np.searchsorted(acts, k, side="right"))
        kp = max(k - lag_steps, 0)
        yield rssi[lo:hi], readings.sensors_m[kp, sens[lo:hi]], sens[lo:hi], still[k, sens[lo:hi]]
        lo = hi


def sensor_response(kind: str, tau_scale: float = 1.0):
    """The :class:`~oio_slam.models.response.SensorResponse` of sensor kind "mox" or "ec":
    the frontend's ``[frontend.dynamics]`` time constants of that kind (the simulator's),
    times tau_scale."""
    from oio_slam.frontend.config import DynamicsConfig
    from oio_slam.models.response import SensorResponse

    if kind not in ("mox", "ec"):
        raise ConfigError(f"no sensor response for kind {kind!r}: 'mox' or 'ec'")
    r = DynamicsConfig().response(kind)
    return SensorResponse.for_kind(kind, tau_scale * r.tau_rise_s, tau_scale * r.tau_decay_s)


def response_predictions(
    readings: TrialReadings, model, response, substeps: int, sources_m: np.ndarray
) -> np.ndarray:
    """(K, S, N) the forward model's predicted reading [dB, at source strength 0 dB] of every
    sensor at every action for a source at each of sources_m (N, 3) [m].

    The air at each sensor is the model's static prediction (``predict_offsets``: near field,
    drift) along its path, the path between two logged actions a straight line on substeps + 1
    evenly spaced grid times; the sensors start at equilibrium with the air at action 0 (as the
    simulator's do). A reading logged with action k was taken over the action before it (the
    nose's samples between the joint states of k - 1 and k), so it is the response's readout
    of that interval (:class:`oio_slam.models.response.ResponseTracker`); action 0's is the
    equilibrium state."""
    from oio_slam.models.response import ResponseTracker

    src = np.asarray(sources_m, dtype=np.float64).reshape(-1, 3)
    pos = readings.sensors_m
    n_act, n_sens = pos.shape[:2]
    t = readings.t_s
    if n_act > 1 and not np.all(np.diff(t) > 0.0):
        raise LogError(f"{readings.name}: action times must increase for the forward response")

    def static(p: np.ndarray) -> np.ndarray:  # (S, 3) sensor positions -> (S, N) [dB]
        off = (p[:, None, :] - src[None, :, :]).reshape(-1, 3)
        return np.asarray(model.predict_offsets(off, a_db=0.0)).reshape(n_sens, src.shape[0])

    tracker = ResponseTracker(response, substeps)
    out = np.empty((n_act, n_sens, src.shape[0]))
    prev = static(pos[0])
    tracker.start(prev)
    out[0] = prev
    frac = np.arange(substeps + 1, dtype=np.float64) / substeps
    for k in range(1, n_act):
        grid = np.empty((substeps + 1, n_sens, src.shape[0]))
        grid[0] = prev
        for j in range(1, substeps + 1):
            grid[j] = static(pos[k - 1] + frac[j] * (pos[k] - pos[k - 1]))
        prev = grid[-1]
        out[k] = tracker.action(grid, float(t[k] - t[k - 1]) / substeps)
    return out


def lag_evidence(readings: TrialReadings, belief, lags: Sequence[int]) -> np.ndarray:
    """(len(lags), K) the log marginal likelihood [nats] of the readings of actions 0..k
    under each sensor lag [actions], from fresh copies of belief (at its prior)."""
    out = np.zeros((len(lags), readings.t_s.size))
    still = still_times(readings)
    for j, lag in enumerate(lags):
        b = belief.fresh()
        for k, (z, p, ids, st) in enumerate(lagged_updates(readings, lag, still)):
            b.update(z, p, sensor_ids=ids, step=k, still_s=st)
            out[j, k] = b.log_evidence
    return out


def fit_lag(readings: TrialReadings, belief, max_lag_steps: int) -> int:
    """The sensor lag [actions] in 0..max_lag_steps of largest marginal likelihood of all the
    trial's readings (belief: at its prior, with the model to use)."""
    ev = lag_evidence(readings, belief, range(max_lag_steps + 1))
    return int(np.argmax(ev[:, -1]))


def run_check(
    readings: TrialReadings,
    model,
    config: IdealPosteriorConfig,
    belief=None,
    drifts: DriftHypotheses | None = None,
    pair_noise: PairNoise | None = None,
) -> TrialResult:
    """The ideal posterior of one trial, action by action. model: the calibrated range model
    (config.model chooses the likelihood). belief: a GridBelief at its prior to reuse, or a
    sequence of them, one per drift hypothesis (their .fresh() are taken; None builds them
    with :func:`make_beliefs`, with pair_noise for config.pair). drifts: the drift hypotheses
    (None: :func:`drift_hypotheses` of config.drift, the oracle's wind from the log's
    scenario). With config.readings "alternate" the readings are first thinned to the
    alternating nose's (:func:`alternate_readings`). With config.fit_lag the
    scored posterior after action k is that of the lag with the largest marginal likelihood
    of the readings up to k (the drift mixture's, with a drift)."""
    if config.readings == "alternate":
        readings = alternate_readings(readings)
    if drifts is None:
        wind = scenario_wind(readings.scenario) if config.drift == "oracle" else None
        drifts = drift_hypotheses(config, wind)
    if belief is None:
        templates = make_beliefs(model, config, drifts, pair_noise=pair_noise)
    else:
        templates = list(belief) if isinstance(belief, Sequence) else [belief]
    if len(templates) != drifts.drifts_per_m.shape[0]:
        raise ConfigError(
            f"{len(templates)} beliefs for {drifts.drifts_per_m.shape[0]} drift hypotheses"
        )
    src = np.asarray(readings.source_m, dtype=np.float64)
    d_truth = np.linalg.norm(templates[0].cells_m - src, axis=1)
    truth_cell = int(np.argmin(d_truth))
    lags = list(range(config.max_lag_steps + 1)) if config.fit_lag else [config.lag_steps]
    beliefs = [[t.fresh() for t in templates] for _ in lags]
    still = still_times(readings)
    streams = [lagged_updates(readings, lag, still) for lag in lags]
    given = None
    if config.response == "forward":
        resp = sensor_response(readings.sensor, config.response_tau_scale)
        given = [
            response_predictions(
                readings, t.likelihood.model, resp, config.response_substeps, t.cells_m
            )
            for t in templates
        ]
    steps: list[StepScore] = []
    for k, t in enumerate(readings.t_s):
        for group, stream in zip(beliefs, streams, strict=True):
            z, p, ids, st = next(stream)
            for h, b in enumerate(group):
                if given is None:
                    b.update(z, p, sensor_ids=ids, step=k, still_s=st)
                else:
                    b.update(
                        z, p, sensor_ids=ids, step=k, still_s=st, predicted_db=given[h][k, ids]
                    )
        scores = [
            score_mixture(group, drifts, src, config, float(t), truth_cell, lag)
            for group, lag in zip(beliefs, lags, strict=True)
        ]
        steps.append(scores[int(np.argmax([s.log_evidence for s in scores]))])
    if not steps:
        raise LogError(f"{readings.name}: no actions to check")
    t_all = np.array([s.t_s for s in steps])
    near = _first_and_held(t_all, [s.peak_error_m <= config.radius_m for s in steps])
    conc = _first_and_held(t_all, [s.mass_near_peak >= config.concentrated_mass for s in steps])
    inside = _first_and_held(t_all, [s.truth_in_hdr for s in steps])
    fired = [s for s in steps if s.mass_near_peak >= config.declare_mass]
    declared = fired[0] if fired else None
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
        declared_s=None if declared is None else declared.t_s,
        declared_error_m=None if declared is None else declared.peak_error_m,
        declared_right=None if declared is None else declared.peak_error_m <= config.radius_m,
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
    paths: Iterable[str | Path],
    config: IdealPosteriorConfig,
    observations: str = "logged",
    range_calibration: str | Path | None = None,
    pair_noise: Mapping[tuple[str, str], PairNoise] | None = None,
) -> list[TrialResult]:
    """:func:`run_check` on every log, each with the range model its trial loaded
    (:func:`oio_slam.trial.load_range_model` for the log's sensor and scenario), or the one of
    the calibration TOML range_calibration for every log (a file that names its sensor kind
    must match each log's: ConfigError otherwise). pair_noise: with config.pair, the
    :class:`PairNoise` of each (scenario, sensor) (ConfigError for a log without one)."""
    from oio_slam.app.pipeline import load_calibration
    from oio_slam.trial import load_range_model

    beliefs: dict[tuple[str, str], tuple[list, DriftHypotheses]] = {}
    out = []
    for p in paths:
        r = read_trial(p, observations)
        key = (r.sensor, r.scenario)
        if key not in beliefs:
            model = (
                load_range_model(r.sensor, r.scenario)
                if range_calibration is None
                else load_calibration(r.sensor, r.scenario, path=range_calibration)
            )
            wind = scenario_wind(r.scenario) if config.drift == "oracle" else None
            drifts = drift_hypotheses(config, wind)
            noise = None if pair_noise is None else pair_noise.get(key)
            beliefs[key] = (make_beliefs(model, config, drifts, pair_noise=noise), drifts)
        bs, drifts = beliefs[key]
        out.append(run_check(r, bs[0].likelihood.model, config, belief=bs, drifts=drifts))
    return out


# -- both sensors at once -------------------------------------------------------------------
def alternate_readings(readings: TrialReadings) -> TrialReadings:
    """The readings an alternating nose would have had on the same path: of action k, only
    sensor k mod S's (S sensors)."""
    n_sensors = readings.sensors_m.shape[1]
    keep = readings.obs_sensor == readings.obs_action % n_sensors
    return dataclasses.replace(
        readings,
        obs_action=readings.obs_action[keep],
        obs_sensor=readings.obs_sensor[keep],
        obs_rssi=readings.obs_rssi[keep],
    )


def _log_normal(x, sigma: float):
    """log N(x; 0, sigma^2), elementwise."""
    return -0.5 * (x / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2.0 * math.pi)


def _log_phi(x):
    from scipy.special import log_ndtr

    return log_ndtr(x)


class PairPosterior:
    """The grid posterior of the source position and strength when the two fingertip
    sensors' simultaneous readings enter as a pair (module docstring, ``pair``).

    template: a GridBelief at its prior: its cells, strengths, strength prior and range
    model (a constant sigma and no drift: its detections' own term, for actions with one
    reading, is the template's). noise: the pair's calibrated noise. mode: "pair" (mean and
    difference) or "difference" (the difference alone). pair_ids: the two sensors paired.
    The queries score() needs: weights, peak, mass_within, n_readings, log_evidence, cells_m,
    likelihood, fresh, and :meth:`update` with GridBelief's arguments."""

    def __init__(
        self,
        template: GridBelief,
        noise: PairNoise,
        mode: str = "pair",
        pair_ids: tuple[int, int] = (0, 1),
    ) -> None:
        if mode not in PAIR_MODELS[1:]:
            raise ConfigError(f"PairPosterior mode must be 'pair' or 'difference', got {mode!r}")
        if template.heteroscedastic or template.drift:
            raise ConfigError(
                "the pair posterior takes a range model with a constant sigma and no drift "
                "(sigma_profile 'constant', or a model without a near sigma)"
            )
        self.template = template.fresh()
        self.noise = noise
        self.mode = mode
        self.pair_ids = (int(pair_ids[0]), int(pair_ids[1]))
        self.cells_m = template.cells_m
        self.likelihood = template.likelihood
        self.strengths_db = template.strengths_db
        cfg = template.config
        off = np.asarray(cfg.strength_offsets_db, dtype=np.float64)
        prior_a = -0.5 * (off / cfg.strength_prior_sigma_db) ** 2
        prior_a -= math.log(float(np.exp(prior_a).sum()))
        self._log_prior = np.broadcast_to(prior_a, (self.cells_m.shape[0], off.size)).copy()
        self.fresh_state()

    def fresh_state(self) -> None:
        self._log_post = self._log_prior.copy()
        # the difference's offset b: a factor of its own, (N, B), the difference terms
        # depend on (cell, b) only (the strength cancels), the others on (cell, A) only
        prior_b = self.noise.offset_log_prior
        self._log_diff = np.broadcast_to(prior_b, (self.cells_m.shape[0], prior_b.size)).copy()
        self._log_shift = 0.0
        self.n_readings = 0
        self.n_pairs = 0
        self._cached: tuple[np.ndarray, float] | None = None  # (cell weights, log z)

    def fresh(self) -> PairPosterior:
        out = PairPosterior.__new__(PairPosterior)
        for name in ("template", "noise", "mode", "pair_ids", "cells_m", "likelihood"):
            setattr(out, name, getattr(self, name))
        out.strengths_db = self.strengths_db
        out._log_prior = self._log_prior
        out.fresh_state()
        return out

    def _mu(self, sensor_m: np.ndarray) -> np.ndarray:
        """(N, nA) predicted rssi [dB] of a reading at sensor_m (3,) [m] per (cell, A): the
        log-distance prediction is A plus a function of the distance."""
        d = np.linalg.norm(self.cells_m - sensor_m, axis=1)
        base = np.asarray(self.likelihood.model.predict_rssi(d, 0.0), dtype=np.float64)
        return base[:, None] + self.strengths_db[None, :]

    def pair_log_likelihood(
        self, z0_db: float, z1_db: float, sensor0_m: np.ndarray, sensor1_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(the (N, nA) terms in (cell, A), the (N, B) terms in (cell, difference offset)) of
        the log-likelihood of one simultaneous pair of readings z0, z1 [dB] of the paired
        sensors at sensor0_m, sensor1_m (3,) [m] (module docstring); their sum over the
        broadcast axes is the pair's log-likelihood."""
        mu0, mu1 = self._mu(sensor0_m), self._mu(sensor1_m)
        c = self.likelihood.censor_db
        det0 = c is None or z0_db > c
        det1 = c is None or z1_db > c
        sd = self.noise.difference_factor_sigma_db
        b = self.noise.offsets_db
        no_diff = np.zeros((mu0.shape[0], b.size))
        if det0 and det1:
            mean_z, diff_z = pair_rows(z0_db, z1_db)
            # the strength cancels in the predicted difference: (N,) per offset
            pred = pair_rows(mu0[:, :1], mu1[:, :1], 0.0, b[None, :])[1]
            diff = _log_normal(diff_z - pred, sd)
            if self.mode == "difference":
                return np.zeros_like(mu0), diff
            sc = self.noise.common_factor_sigma_db
            return _log_normal(mean_z - pair_rows(mu0, mu1)[0], sc), diff
        if self.mode == "difference":
            return np.zeros_like(mu0), no_diff
        assert c is not None  # a non-detection needs a detection level
        # each residual r_i = m +- e / 2: variance V, correlation rho between the two
        var, rho = self.noise.reading_covariance
        if not (det0 or det1):
            return _log_phi((c - np.maximum(mu0, mu1)) / math.sqrt(var)), no_diff
        z_d, mu_d, mu_c = (z0_db, mu0, mu1) if det0 else (z1_db, mu1, mu0)
        r_d = z_d - mu_d
        cond_sd = math.sqrt(max(1.0 - rho * rho, 1e-12) * var)
        one = _log_normal(r_d, math.sqrt(var)) + _log_phi((c - mu_c - rho * r_d) / cond_sd)
        return one, no_diff

    def update(self, rssi, sensor_positions_m, sensor_ids=None, step=None, still_s=None) -> None:
        """Add one action's readings rssi (R,) [dB] at sensor positions (R, 3) [m] of sensors
        sensor_ids (R,): one reading of each paired sensor enters as a pair, the others
        ("pair") on their own as the template's model takes them ("difference": not at all).
        step and still_s are accepted for GridBelief's signature and not used."""
        z = np.asarray(rssi, dtype=np.float64).reshape(-1)
        p = np.asarray(sensor_positions_m, dtype=np.float64).reshape(-1, 3)
        if z.size == 0:
            return
        if sensor_ids is None:
            raise MeasurementError("the pair posterior needs each reading's sensor id")
        ids = np.asarray(sensor_ids).reshape(-1)
        if not (ids.size == z.size == p.shape[0]):
            raise MeasurementError(f"{z.size} readings, {p.shape[0]} positions, {ids.size} ids")
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(p))):
            raise MeasurementError("pair update needs finite readings and sensor positions")
        a, b = self.pair_ids
        ia, ib = np.flatnonzero(ids == a), np.flatnonzero(ids == b)
        paired = np.zeros(z.size, bool)
        if ia.size == 1 and ib.size == 1:
            i, j = int(ia[0]), int(ib[0])
            ll, ld = self.pair_log_likelihood(float(z[i]), float(z[j]), p[i], p[j])
            self._log_post += ll
            self._log_diff += ld
            paired[[i, j]] = True
            self.n_pairs += 1
        if self.mode == "pair" and not paired.all():
            self._log_post += self.template.log_likelihood(z[~paired], p[~paired])
        for name in ("_log_post", "_log_diff"):
            a = getattr(self, name)
            m = float(a.max())
            a -= m
            self._log_shift += m
        self.n_readings += int(z.size)
        self._cached = None

    def _joint(self) -> tuple[np.ndarray, float]:
        """((N, nA) normalised posterior of (cell, A), log of its normaliser): the offset
        factor summed out per cell."""
        w = np.exp(np.maximum(self._log_post, -700.0))
        w *= np.exp(np.maximum(self._log_diff, -700.0)).sum(axis=1)[:, None]
        total = float(w.sum())
        return w / total, math.log(total)

    def _cell_weights(self) -> tuple[np.ndarray, float]:
        if self._cached is None:
            joint, log_z = self._joint()
            self._cached = (joint.sum(axis=1), log_z)
        return self._cached

    @property
    def log_evidence(self) -> float:
        """The log marginal likelihood of the readings so far [nats] (0 before any)."""
        log_z = self._cell_weights()[1]
        return self._log_shift + log_z - math.log(self._log_post.shape[0])

    def weights(self) -> np.ndarray:
        """(N,) posterior mass of each cell (A marginalised)."""
        return self._cell_weights()[0]

    def peak(self) -> np.ndarray:
        """(3,) the cell of largest mass [m]."""
        return self.cells_m[int(np.argmax(self.weights()))].copy()

    def mass_within(self, point_m: np.ndarray, radius_m: float) -> float:
        """Posterior mass within radius_m [m] of point_m (3,) [m]."""
        d = np.linalg.norm(self.cells_m - np.asarray(point_m, dtype=np.float64), axis=1)
        return float(self.weights()[d <= radius_m].sum())


@dataclass(frozen=True, slots=True)
class PairResiduals:
    """The simultaneous readings of the paired sensors of some trials about the model's
    prediction at the true distance (calibrated A), one row per action with both readings.

    run: (P,) log index; action: (P,) action index; distance_m: (P, 2) each sensor's true
    distance [m] (the positions of the lagged action); rssi: (P, 2) [dB]; residual: (P, 2)
    reading - prediction [dB]; detected: (P, 2) above the detection level."""

    run: np.ndarray
    action: np.ndarray
    distance_m: np.ndarray
    rssi: np.ndarray
    residual: np.ndarray
    detected: np.ndarray

    @property
    def both(self) -> np.ndarray:
        """(P,) both readings detected."""
        return np.asarray(self.detected.all(axis=1), dtype=bool)


def pair_residuals(
    readings: Sequence[TrialReadings],
    model,
    lag_steps: int = 0,
    pair_ids: tuple[int, int] = (0, 1),
) -> PairResiduals:
    """:class:`PairResiduals` of the actions where both paired sensors gave a reading, each
    at the sensor positions of action k - lag_steps (as the check places them)."""
    rows: list[tuple] = []
    for j, r in enumerate(readings):
        for k in np.unique(r.obs_action):
            sel = r.obs_action == k
            ids = r.obs_sensor[sel]
            z = r.obs_rssi[sel]
            if not (
                np.count_nonzero(ids == pair_ids[0]) == 1
                and np.count_nonzero(ids == pair_ids[1]) == 1
            ):
                continue
            kp = max(int(k) - lag_steps, 0)
            pos = r.sensors_m[kp, list(pair_ids)]
            d = np.linalg.norm(pos - r.source_m, axis=1)
            zz = np.array([z[ids == pair_ids[0]][0], z[ids == pair_ids[1]][0]])
            rows.append((j, int(k), d, zz))
    if not rows:
        raise LogError(
            "no action with a reading of both paired sensors: record the trials with "
            "NoseConfig.read_mode = 'all'"
        )
    d = np.array([row[2] for row in rows])
    z = np.array([row[3] for row in rows])
    pred = np.asarray(model.predict(d), dtype=np.float64)
    c = model.censor_db
    det = np.ones(z.shape, bool) if c is None else z > c
    return PairResiduals(
        run=np.array([row[0] for row in rows], dtype=np.intp),
        action=np.array([row[1] for row in rows], dtype=np.intp),
        distance_m=d,
        rssi=z,
        residual=z - pred,
        detected=det,
    )


def calibrate_pair_noise(res: PairResiduals, offset: bool = False) -> PairNoise:
    """The pair noise of the pairs of detections in res: RMS (about 0) of the common mode
    (r0 + r1) / 2 and of the difference r0 - r1 [dB], and their integrated autocorrelation
    times over consecutive actions of each run (:func:`residual_correlation_time`, gaps
    left by non-detections closed up). offset: the difference gets a per-run offset, its
    sigma the spread of the runs' mean differences less what their own noise explains
    (var of the means - tau var / n per run), difference_sigma_db the RMS about each run's
    mean."""
    from oio_slam.models.rssi import residual_correlation_time

    both = res.both
    if np.count_nonzero(both) < 10:
        raise LogError(f"{int(both.sum())} pairs of detections: too few to calibrate (>= 10)")
    r = res.residual[both]
    runs = res.run[both]
    common = 0.5 * (r[:, 0] + r[:, 1])
    diff = r[:, 0] - r[:, 1]
    tau_d = residual_correlation_time(diff, runs)
    sigma_d = float(np.sqrt(np.mean(diff**2)))
    offset_sigma = 0.0
    if offset:
        labels = np.unique(runs)
        means = np.array([diff[runs == u].mean() for u in labels])
        counts = np.array([np.count_nonzero(runs == u) for u in labels])
        within = np.concatenate([diff[runs == u] - diff[runs == u].mean() for u in labels])
        sigma_d = float(np.sqrt(np.mean(within**2)))
        explained = float(np.mean(tau_d * sigma_d**2 / counts))
        offset_sigma = float(math.sqrt(max(float(np.mean(means**2)) - explained, 0.0)))
    return PairNoise(
        common_sigma_db=float(np.sqrt(np.mean(common**2))),
        common_correlation_readings=residual_correlation_time(common, runs),
        difference_sigma_db=sigma_d,
        difference_correlation_readings=tau_d,
        difference_mean_db=float(np.mean(diff)),
        difference_offset_sigma_db=offset_sigma,
        n_pairs=int(both.sum()),
    )


def pair_residual_table(res: PairResiduals, edges_m: Sequence[float]) -> list[dict]:
    """Per bin of the pair's mean true distance (edges_m [m], increasing), over the pairs of
    detections: n, each sensor's residual sigma, their correlation, the common-mode and the
    difference RMS [dB], the difference's mean [dB], and the predicted difference's RMS at
    the true positions [dB] (the signal the difference carries)."""
    both = res.both
    dm = res.distance_m.mean(axis=1)
    out = []
    for lo, hi in zip(edges_m[:-1], edges_m[1:], strict=True):
        sel = both & (dm >= lo) & (dm < hi)
        n = int(sel.sum())
        row: dict = {"lo_m": float(lo), "hi_m": float(hi), "n": n}
        if n >= 3:
            r = res.residual[sel]
            pred_diff = (res.rssi[sel, 0] - r[:, 0]) - (res.rssi[sel, 1] - r[:, 1])
            row.update(
                sigma0_db=float(np.std(r[:, 0])),
                sigma1_db=float(np.std(r[:, 1])),
                correlation=float(np.corrcoef(r[:, 0], r[:, 1])[0, 1]),
                common_rms_db=float(np.sqrt(np.mean((0.5 * (r[:, 0] + r[:, 1])) ** 2))),
                difference_rms_db=float(np.sqrt(np.mean((r[:, 0] - r[:, 1]) ** 2))),
                difference_mean_db=float(np.mean(r[:, 0] - r[:, 1])),
                signal_rms_db=float(np.sqrt(np.mean(pred_diff**2))),
            )
        out.append(row)
    return out


# -- residuals about the truth ---------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class TruthResiduals:
    """The readings of some trials about the model's prediction for the true source (its
    calibrated strength), each reading either at its sensor's position lag_steps actions
    earlier or through the forward response (response "forward").

    run: (M,) log index; action: (M,) action index; sensor: (M,) sensor id; pred_db: (M,)
    the prediction [dB]; rssi: (M,) the reading [dB]; detected: (M,) above the detection
    level; residual: (M,) reading minus its expected value given detected
    (:func:`oio_slam.models.rssi.detected_residuals_at`; NaN for non-detections)."""

    run: np.ndarray
    action: np.ndarray
    sensor: np.ndarray
    pred_db: np.ndarray
    rssi: np.ndarray
    detected: np.ndarray
    residual: np.ndarray


def truth_residuals(
    readings: Sequence[TrialReadings],
    model,
    response: str = "none",
    lag_steps: int = 0,
    substeps: int = 10,
) -> TruthResiduals:
    """:class:`TruthResiduals` of the trials' readings under one range model (the
    calibrated strength; response "none" with lag_steps, or "forward" through the sensor's
    response of each log's kind, :func:`response_predictions` with substeps)."""
    from oio_slam.models.rssi import detected_residuals_at

    if response not in RESPONSES:
        raise ConfigError(f"response must be one of {RESPONSES}, got {response!r}")
    cols: list[list[np.ndarray]] = [[] for _ in range(6)]
    for j, r in enumerate(readings):
        order = np.argsort(r.obs_action, kind="stable")
        act, sen, z = r.obs_action[order], r.obs_sensor[order], r.obs_rssi[order]
        if response == "forward":
            pred = response_predictions(
                r, model, sensor_response(r.sensor), substeps, r.source_m[None, :]
            )[act, sen, 0] + float(model.a_db)
        else:
            pos = r.sensors_m[np.maximum(act - lag_steps, 0), sen]
            pred = np.asarray(model.predict(np.linalg.norm(pos - r.source_m, axis=1)))
        det, res = detected_residuals_at(model, pred, z, model.sigma_db)
        full = np.full(z.size, np.nan)
        full[det] = res
        for col, v in zip(cols, (np.full(z.size, j), act, sen, pred, z, full), strict=True):
            col.append(v)
    run, act, sen, pred, z, res = (np.concatenate(c) for c in cols)
    return TruthResiduals(
        run=run.astype(np.intp),
        action=act.astype(np.intp),
        sensor=sen.astype(np.intp),
        pred_db=pred,
        rssi=z,
        detected=np.isfinite(res),
        residual=res,
    )


def residual_statistics(res: TruthResiduals, max_lag: int = 4) -> dict:
    """The detected residuals' statistics: n, detected share, RMS about each run's mean
    [dB], the correlation of residuals g actions apart for g = 1..max_lag (pooled over runs,
    each demeaned), and the integrated autocorrelation time over consecutive detections of
    each run (:func:`oio_slam.models.rssi.residual_correlation_time`, gaps closed up)
    [readings]."""
    from oio_slam.models.rssi import residual_correlation_time

    det = res.detected
    r = res.residual.copy()
    for u in np.unique(res.run):
        sel = (res.run == u) & det
        if sel.any():
            r[sel] -= r[sel].mean()
    corr: dict[int, float | None] = {}
    for g in range(1, max_lag + 1):
        pairs: list[tuple[float, float]] = []
        for u in np.unique(res.run):
            sel = res.run == u
            by_action = dict(zip(res.action[sel].tolist(), r[sel].tolist(), strict=True))
            for k, v in by_action.items():
                w = by_action.get(k - g)
                if w is not None and math.isfinite(v) and math.isfinite(w):
                    pairs.append((v, w))
        a = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
        spread = a.shape[0] > 2 and bool(np.all(np.std(a, axis=0) > 0.0))
        corr[g] = float(np.corrcoef(a[:, 0], a[:, 1])[0, 1]) if spread else None
    return {
        "n": int(det.size),
        "detected": float(np.mean(det)) if det.size else 0.0,
        "rms_db": float(np.sqrt(np.nanmean(r[det] ** 2))) if det.any() else None,
        "correlation": corr,
        "tau_readings": residual_correlation_time(r[det], res.run[det]) if det.any() else None,
    }


# -- summaries ------------------------------------------------------------------------------
def _stats(values: Sequence[float | None]) -> dict:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if v.size == 0:
        return {"median": None, "mean": None, "n": 0}
    return {"median": float(np.median(v)), "mean": float(np.mean(v)), "n": int(v.size)}


def summarise(results: Sequence[TrialResult]) -> list[dict]:
    """One row per (scenario, sensor): n logs, median/mean of the final peak error [m], mass
    near the peak and 90 % region volume [m^3], the fraction with the truth in that region,
    per event how many logs reached it and the median/mean time [s] among those, how many
    logs the declaration rule fired in and was right in, its median/mean time [s], and the
    final lag [actions]."""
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
            "declared_n": sum(r.declared_s is not None for r in rs),
            "declared_right_n": sum(bool(r.declared_right) for r in rs),
            "declared_s": _stats([r.declared_s for r in rs]),
            "lag_steps": _stats([r.final.lag_steps for r in rs]),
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
        f"ideal posterior: {config.label} actions, "
        f"{100 * config.resolution_m:.0f} cm grid; events: peak within {r_cm} of the "
        f"truth (near), mass within {r_cm} of the peak >= {config.concentrated_mass:.2f} "
        f"(conc), truth in the {hdr} region (in), as first/held-from time [s]; "
        f"declaration rule: mass within {r_cm} of the peak >= {config.declare_mass:.2f} "
        f"(decl: time [s], + right / x wrong)"
    )
    columns = (
        f"{'log':32s} {'seed':>4s} {'peak err':>8s} {'m@peak':>6s} {'truth':>5s} "
        f"{'vol L':>6s} {'near':>7s} {'conc':>7s} {'in':>7s} {'decl':>5s} {'lag':>3s}"
    )

    def decl(r: TrialResult) -> str:
        if r.declared_s is None:
            return "-"
        return f"{r.declared_s:.0f}{'+' if r.declared_right else 'x'}"

    lines = [title, columns]
    for r in results:
        f = r.final
        lines.append(
            f"{r.name:32s} {'-' if r.seed is None else str(r.seed):>4s} {f.peak_error_m:8.3f} "
            f"{f.mass_near_peak:6.2f} {'in' if f.truth_in_hdr else 'out':>5s} "
            f"{1e3 * f.hdr_volume_m3:6.2f} {ev(r, 'peak_near_s'):>7s} "
            f"{ev(r, 'concentrated_s'):>7s} {ev(r, 'truth_in_hdr_s'):>7s} "
            f"{decl(r):>5s} {f.lag_steps:3d}"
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
        f"{'in':>9s} {'decl right/n, s':>15s}"
    )
    for row in summarise(results):

        def mm(st: dict, spec: str, scale: float = 1.0) -> str:
            return f"{_f(st['median'], spec, scale)} / {_f(st['mean'], spec, scale)}"

        def held(st: dict) -> str:
            return f"{st['n']}, {_f(st['median'], '.0f')}"

        def dec(row: dict) -> str:
            return (
                f"{row['declared_right_n']}/{row['declared_n']}, "
                f"{_f(row['declared_s']['median'], '.0f')}"
            )

        lines.append(
            f"{row['scenario']:10s} {row['sensor']:6s} {row['n']:3d} "
            f"{mm(row['peak_error_m'], '.3f'):>13s} {mm(row['mass_near_peak'], '.2f'):>11s} "
            f"{row['truth_in_hdr_fraction']:5.2f} {mm(row['hdr_volume_m3'], '.1f', 1e3):>13s} "
            f"{held(row['held_peak_near_s']):>9s} {held(row['held_concentrated_s']):>9s} "
            f"{held(row['held_truth_in_hdr_s']):>9s} "
            f"{dec(row):>15s}"
        )
    return "\n".join(lines)


def results_json(results: Sequence[TrialResult], config: IdealPosteriorConfig) -> dict:
    """{"config": ..., "logs": [...], "summary": [...]} for json.dump (SI units)."""
    cfg = dataclasses.asdict(config)
    cfg["strength_offsets_db"] = list(cfg["strength_offsets_db"])
    return {"config": cfg, "logs": [r.to_dict() for r in results], "summary": summarise(results)}
