"""Gradient following with bout detection: the paper's Experiment 1.

The policy ascends the filtered olfactory signal in fingertip space. Each sensing action gives
one raw value y_k: the mean over the sensors that reported of (RSSI - that sensor's baseline)
(RSSI is in the log domain, 10 log10 of the concentration estimate, larger = closer; the
per-sensor baselines keep the alternating sensors' offsets out of the differential, see
:class:`SensorFilters`). The paper's filter (section "Bout Detection") runs on it:

    y'_k = mean(y_{k-4} .. y_k)                 moving average, window 5 (trailing: online)
    d_k  = y'_k - y'_{k-1}
    bout = d_k > d_{k-1} and y'_k > baseline    baseline from the first five samples

Behaviour, a small state machine:

- ``baseline``: hold still for the first ``n_baseline`` sensing actions with a signal and
  record each sensor's baseline (the mean of its samples; the paper compares with "the initial
  baseline measurements"). "On the plume" means the filtered value is above the baseline by
  more than max(``detect_margin_db``, ``detect_sigmas`` x the baseline samples' spread /
  sqrt(n)), so neither one noisy sample nor a noisy sensor's clean-air scatter (EC) counts.
- ``search``: no signal above the baseline. The nose (mean sensor position; it sits
  centimetres from the fingertip frame on the SO-101) sweeps in azimuth on a ring of (radius,
  height), reversing at the azimuth limits (or when the fingertip is blocked) and moving to the
  next ring at each reversal, so the workspace is covered even when the source is behind the
  arm.
- ``ascend``: keep the current direction while the filtered signal rises (``d_k > 0`` above the
  detection level; the bout rule alone also fires during a slowing decay, a MOX sensor's
  recovery, so it is not enough); otherwise turn: back toward the best recent point when it is
  more than half a step away and better by more than ``detect_margin_db`` (the moving average
  lags, so "the best point" is the centroid of the positions behind the best average), else a
  direction not yet tried since the last rise (perpendicular ones first, chosen with the
  injected generator, the reverse last). Directions are the six unit moves of the fingertip in
  cylindrical coordinates about the base z axis (radial in/out, azimuth +/-, up/down), which
  match the arm's joints better than Cartesian axes. When the signal stays below the detection
  level for ``lost_steps`` actions, go back to the best point seen and search again.

Declaration (the rule a user of a gradient follower would use: "it stopped climbing"): the
policy declares when the filtered signal holds a **local maximum** for ``declare_hold_steps``
actions of ``ascend``: the best point seen (where the best moving average was) stays within
``declare_radius_m`` of where it was when the hold began (a new best farther away, e.g. a slow
slope climbed, restarts the hold), and the follower has moved in every direction the workspace
allows at the best point since (a maximum, not the top of the part of the slope it tried).
The nose then settles on the best point (the centroid of the nose positions behind the best
moving average; within ``settle_m`` or after ``settle_max_steps`` actions) and declares it.
A flat field never rises above the detection level, so it never declares.

Also here, reused by the other baselines: :class:`SignalFilter`, :class:`SensorFilters`,
:class:`SweepSearch`, :func:`step_signal`, :func:`cylindrical_step`, :func:`nose_position`,
:func:`ee_target_for_nose`.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.errors import ConfigError
from oio_slam.types import Observation

logger = logging.getLogger(__name__)

# Direction indices in cylindrical coordinates: (component, sign), component 0 = r, 1 = az, 2 = z.
DIRECTIONS: tuple[tuple[int, int], ...] = ((0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1))


def _reverse(d: int) -> int:
    return d ^ 1


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")


def config_from_mapping(cls, data: dict):
    """Build config dataclass ``cls`` from a parsed TOML table; unknown keys are an error."""
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown keys {unknown} for {cls.__name__}; valid keys are {sorted(names)}"
        )
    return cls(**data)


def step_signal(observations: tuple[Observation, ...]) -> tuple[float | None, int]:
    """Mean RSSI of this step's usable observations, and how many were dropped.

    Usable: warm and finite RSSI. Returns (None, n_dropped) when none is usable.
    """
    values = [o.rssi for o in observations if o.warm and math.isfinite(o.rssi)]
    dropped = len(observations) - len(values)
    if not values:
        return None, dropped
    return float(np.mean(values)), dropped


def cylindrical_step(
    p_m: np.ndarray,
    direction: int,
    *,
    step_m: float,
    max_azimuth_step_rad: float,
    workspace: Workspace,
) -> np.ndarray:
    """Fingertip target one step from p_m (3,) [m] along DIRECTIONS[direction], clipped."""
    comp, sign = DIRECTIONS[direction]
    r = max(float(np.hypot(p_m[0], p_m[1])), 1e-6)
    az = float(np.arctan2(p_m[1], p_m[0]))
    z = float(p_m[2])
    if comp == 0:
        r += sign * step_m
    elif comp == 1:
        az += sign * min(step_m / r, max_azimuth_step_rad)
    else:
        z += sign * step_m
    return workspace.clip(np.array([r * math.cos(az), r * math.sin(az), z]))


def nose_position(inp: PolicyInput) -> np.ndarray:
    """(3,) the point that smells: the mean of the finite sensor positions, else the fingertip.

    Success is scored at the sensors, which may sit centimetres from the fingertip frame, so
    policies that aim at a point aim the nose at it (see :func:`ee_target_for_nose`).
    """
    sensors = np.asarray(inp.world_t_sensors, dtype=np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(sensors), axis=1)
    if ok.any():
        return sensors[ok].mean(axis=0)
    return np.asarray(inp.world_t_ee, dtype=np.float64).reshape(3)


def ee_target_for_nose(
    inp: PolicyInput, nose_target_m: np.ndarray, workspace: Workspace
) -> np.ndarray:
    """Fingertip target that moves the nose to nose_target_m (3,) at the current offset."""
    ee = np.asarray(inp.world_t_ee, dtype=np.float64).reshape(3)
    return workspace.clip(ee + (np.asarray(nose_target_m, dtype=np.float64) - nose_position(inp)))


@dataclass(frozen=True, slots=True)
class FilterState:
    """The filter's view after one raw sample (RSSI units, dB-like)."""

    y_ma: float
    delta: float
    bout: bool
    rising: bool
    detected: bool


class SignalFilter:
    """The paper's moving average + bout detector, online, with a first-samples baseline."""

    def __init__(
        self,
        *,
        window: int = 5,
        n_baseline: int = 5,
        detect_margin_db: float = 0.5,
        detect_sigmas: float = 3.0,
    ):
        if not (math.isfinite(detect_sigmas) and detect_sigmas >= 0):
            raise ConfigError("detect_sigmas must be finite and >= 0")
        self._sigmas = detect_sigmas
        if window < 1 or n_baseline < 0:
            raise ConfigError("window must be >= 1 and n_baseline >= 0 (0: set .baseline yourself)")
        if not (math.isfinite(detect_margin_db) and detect_margin_db >= 0):
            raise ConfigError("detect_margin_db must be finite and >= 0")
        self._window = window
        self._n_baseline = n_baseline
        self._margin = detect_margin_db
        self.reset()

    def reset(self) -> None:
        self._raw: deque[float] = deque(maxlen=self._window)
        self._baseline_samples: list[float] = []
        self.baseline: float | None = None
        self.noise_sigma: float = 0.0
        self._prev_ma: float | None = None
        self._prev_delta: float | None = None

    @property
    def calibrated(self) -> bool:
        return self.baseline is not None

    @property
    def threshold(self) -> float:
        """Detection level for the current average (inf before the baseline is complete).

        baseline + max(margin, detect_sigmas * noise_sigma / sqrt(samples in the average)):
        the clean-air noise of the baseline samples, so a noisy sensor (EC) does not "detect"
        its own noise.
        """
        if self.baseline is None:
            return math.inf
        n = max(len(self._raw), 1)
        return self.baseline + max(self._margin, self._sigmas * self.noise_sigma / math.sqrt(n))

    def update(self, y: float) -> FilterState:
        if not math.isfinite(y):
            raise ConfigError("SignalFilter.update needs a finite sample; drop it before")
        if self.baseline is None and self._n_baseline > 0:
            self._baseline_samples.append(y)
            if len(self._baseline_samples) == self._n_baseline:
                self.baseline = float(np.mean(self._baseline_samples))
                self.noise_sigma = float(np.std(self._baseline_samples))
        self._raw.append(y)
        y_ma = float(np.mean(self._raw))
        delta = 0.0 if self._prev_ma is None else y_ma - self._prev_ma
        detected = bool(y_ma > self.threshold)
        bout = self._prev_delta is not None and delta > self._prev_delta and detected
        # Keep direction only on a rising average. The paper's bout rule alone (d_k > d_{k-1})
        # also fires while a signal decays ever more slowly (a MOX sensor's recovery), which
        # would keep the arm going the wrong way; the bout flag is still reported.
        rising = detected and delta > 0.0
        self._prev_delta = None if self._prev_ma is None else delta
        self._prev_ma = y_ma
        return FilterState(y_ma=y_ma, delta=delta, bout=bout, rising=rising, detected=detected)


class SensorFilters:
    """The paper's filter on the sensors' interleaved stream, with per-sensor baselines.

    The sensors are read in turn (one per action in the simulator, as in the paper) and differ
    in calibration and, at the start, in what they smell, so one moving average over the raw
    interleaved stream would see the sensor-to-sensor offset as a rise or fall at every action.
    Each sensor's baseline is its mean over the first ``n_baseline`` actions with data (a sensor
    first seen later uses the mean of all of them); an action's value is the mean over the
    sensors that reported of (rssi - that sensor's baseline), and one :class:`SignalFilter`
    (baseline 0, noise = the spread of the baseline samples about their sensor's mean) runs on
    that. Before calibration the state detects nothing.
    """

    def __init__(
        self,
        *,
        window: int = 5,
        n_baseline: int = 5,
        detect_margin_db: float = 0.5,
        detect_sigmas: float = 3.0,
    ):
        if n_baseline < 1:
            raise ConfigError("n_baseline must be >= 1")
        self._n_baseline = n_baseline
        self._combined = SignalFilter(
            window=window,
            n_baseline=0,
            detect_margin_db=detect_margin_db,
            detect_sigmas=detect_sigmas,
        )
        self.reset()

    def reset(self) -> None:
        self._combined.reset()
        self._early: dict[int, list[float]] = {}
        self._baselines: dict[int, float] = {}
        self._n_actions = 0
        self._fallback = 0.0

    @property
    def calibrated(self) -> bool:
        return self._n_actions >= self._n_baseline

    @property
    def baselines(self) -> dict[int, float]:
        """Per-sensor baseline rssi (empty before calibration)."""
        return dict(self._baselines)

    def update(self, observations: tuple[Observation, ...]) -> tuple[FilterState | None, int]:
        """Feed one action's observations; (combined state or None, observations dropped)."""
        by_sensor: dict[int, list[float]] = {}
        dropped = 0
        for o in observations:
            if o.warm and math.isfinite(o.rssi):
                by_sensor.setdefault(o.sensor_id, []).append(o.rssi)
            else:
                dropped += 1
        if not by_sensor:
            return None, dropped
        values = {sid: float(np.mean(v)) for sid, v in by_sensor.items()}
        self._n_actions += 1
        if self._n_actions <= self._n_baseline:
            for sid, y in values.items():
                self._early.setdefault(sid, []).append(y)
            if self._n_actions < self._n_baseline:
                return FilterState(
                    y_ma=float(np.mean(list(values.values()))),
                    delta=0.0,
                    bout=False,
                    rising=False,
                    detected=False,
                ), dropped
            self._baselines = {sid: float(np.mean(v)) for sid, v in self._early.items()}
            self._fallback = float(np.mean([v for vs in self._early.values() for v in vs]))
            resid = [v - self._baselines[sid] for sid, vs in self._early.items() for v in vs]
            self._combined.baseline = 0.0
            self._combined.noise_sigma = float(np.std(resid))
        y = float(
            np.mean(
                [v - self._baselines.setdefault(sid, self._fallback) for sid, v in values.items()]
            )
        )
        return self._combined.update(y), dropped


class SweepSearch:
    """Azimuth sweep of a point (the nose) over rings of (radius, height).

    rings: sequence of (r_frac, z_frac) in [0, 1] of the workspace's radial and height ranges,
    swept in order from the first. The sweep reverses, and moves on to the next ring, at an
    azimuth limit or when the point stops advancing in azimuth for two actions (the fingertip
    is clipped at the workspace edge while the nose, offset from it, is not).
    """

    def __init__(
        self,
        workspace: Workspace,
        *,
        step_m: float,
        max_azimuth_step_rad: float,
        rings: tuple[tuple[float, float], ...],
    ):
        if not rings:
            raise ConfigError("SweepSearch needs at least one ring")
        self._ws = workspace
        self._step = step_m
        self._max_daz = max_azimuth_step_rad
        self._rings = [
            (
                workspace.r_min_m + fr * (workspace.r_max_m - workspace.r_min_m),
                workspace.z_min_m + fz * (workspace.z_max_m - workspace.z_min_m),
            )
            for fr, fz in rings
        ]
        self._ring = 0
        self._dir = 1
        self._last_az: float | None = None
        self._stuck = 0

    def reset(self, p_m: np.ndarray, rng: np.random.Generator) -> None:
        """Start from p_m (3,) on the first ring, sweeping toward the farther azimuth limit."""
        az = float(np.arctan2(p_m[1], p_m[0]))
        self._ring = 0
        self._last_az = None
        self._stuck = 0
        room_pos = self._ws.azimuth_max_rad - az
        room_neg = az - self._ws.azimuth_min_rad
        if abs(room_pos - room_neg) < 1e-3:
            self._dir = 1 if rng.random() < 0.5 else -1
        else:
            self._dir = 1 if room_pos > room_neg else -1

    @property
    def direction(self) -> int:
        """The sweep's current DIRECTIONS index (azimuth + or -)."""
        return 2 if self._dir > 0 else 3

    def next_target(self, p_m: np.ndarray) -> np.ndarray:
        """Where the point should go next (3,) [m] (not clipped: the caller clips its command)."""
        r = max(float(np.hypot(p_m[0], p_m[1])), 1e-6)
        az = float(np.arctan2(p_m[1], p_m[0]))
        z = float(p_m[2])
        daz = min(self._step / r, self._max_daz)
        if self._last_az is not None and self._dir * (az - self._last_az) < 0.25 * daz:
            self._stuck += 1
        else:
            self._stuck = 0
        self._last_az = az
        tol = 1e-3
        at_limit = (self._dir > 0 and az >= self._ws.azimuth_max_rad - tol) or (
            self._dir < 0 and az <= self._ws.azimuth_min_rad + tol
        )
        if at_limit or self._stuck >= 2:
            self._dir = -self._dir
            self._ring = (self._ring + 1) % len(self._rings)
            self._stuck = 0
        r_goal, z_goal = self._rings[self._ring]
        r_new = r + float(np.clip(r_goal - r, -self._step, self._step))
        z_new = z + float(np.clip(z_goal - z, -self._step, self._step))
        az_new = float(
            np.clip(az + self._dir * daz, self._ws.azimuth_min_rad, self._ws.azimuth_max_rad)
        )
        return np.array([r_new * math.cos(az_new), r_new * math.sin(az_new), z_new])


@dataclass(frozen=True, slots=True, kw_only=True)
class GradientConfig:
    """Gradient follower settings.

    step_m: fingertip step per sensing action [m] (10 deg/s joints at ~0.3 m reach ~5 cm/s).
    max_azimuth_step_rad: base rotation per action [rad] (10 deg/s for a 1 s action).
    window / n_baseline: the paper's moving-average length and baseline sample count.
    detect_margin_db / detect_sigmas: the filtered signal counts as "on the plume" above
        baseline + max(margin, detect_sigmas x the baseline samples' spread / sqrt(n)) [dB].
        2 dB: in the simulator the EC regression scatters a few dB above the clean-air floor
        while all five baseline samples can sit exactly on it (spread 0); 0.5 dB gave 13/20
        EC successes, 2 dB 19/20 (MOX unchanged, 20/20).
    lost_steps: actions below the detection level before the policy searches again.
    memory_steps: how many recent filtered values (with the centroid of the positions they
        average over) a turn may steer back to; older ones are forgotten (the plume moves).
    rings: search rings (r_frac, z_frac) in [0, 1] of the workspace ranges.
    declare_hold_steps / declare_radius_m: the declaration rule (module docstring): the best
        point stays within declare_radius_m [m] of where it was for this many actions.
    settle_m / settle_max_steps: then the nose moves to the best point and declares once within
        settle_m of it [m], or after settle_max_steps actions.
    """

    step_m: float = 0.04
    max_azimuth_step_rad: float = 0.17
    window: int = 5
    n_baseline: int = 5
    detect_margin_db: float = 2.0
    detect_sigmas: float = 3.0
    lost_steps: int = 8
    memory_steps: int = 20
    rings: tuple[tuple[float, float], ...] = ((0.5, 0.3), (0.85, 0.3), (0.5, 0.7), (0.15, 0.5))
    declare_hold_steps: int = 8
    declare_radius_m: float = 0.06
    settle_m: float = 0.02
    settle_max_steps: int = 4

    def __post_init__(self) -> None:
        _check_positive("step_m", self.step_m)
        _check_positive("declare_radius_m", self.declare_radius_m)
        _check_positive("settle_m", self.settle_m)
        if not (isinstance(self.declare_hold_steps, int) and self.declare_hold_steps >= 1):
            raise ConfigError("declare_hold_steps must be an integer >= 1")
        if not (isinstance(self.settle_max_steps, int) and self.settle_max_steps >= 0):
            raise ConfigError("settle_max_steps must be an integer >= 0")
        _check_positive("max_azimuth_step_rad", self.max_azimuth_step_rad)
        if min(self.window, self.n_baseline, self.lost_steps, self.memory_steps) < 1:
            raise ConfigError("window, n_baseline, lost_steps and memory_steps must be >= 1")
        if not (math.isfinite(self.detect_margin_db) and self.detect_margin_db >= 0):
            raise ConfigError("detect_margin_db must be finite and >= 0")
        if not (math.isfinite(self.detect_sigmas) and self.detect_sigmas >= 0):
            raise ConfigError("detect_sigmas must be finite and >= 0")
        if not self.rings:
            raise ConfigError("rings must list at least one (r_frac, z_frac)")
        rings = tuple(tuple(float(v) for v in ring) for ring in self.rings)
        for ring in rings:
            if len(ring) != 2 or not all(0.0 <= v <= 1.0 for v in ring):
                raise ConfigError(f"each ring is (r_frac, z_frac) in [0, 1], got {ring}")
        object.__setattr__(self, "rings", rings)

    @classmethod
    def from_mapping(cls, data: dict) -> GradientConfig:
        """From a parsed TOML table, e.g. ``[control.gradient]``."""
        return config_from_mapping(cls, data)


class GradientPolicy:
    """Experiment 1: ascend the filtered signal; sweep in azimuth when there is none."""

    name = "gradient"

    def __init__(self, config: GradientConfig | None = None, workspace: Workspace | None = None):
        self.config = config or GradientConfig()
        self.workspace = workspace or Workspace()
        c = self.config
        self._filter = SensorFilters(
            window=c.window,
            n_baseline=c.n_baseline,
            detect_margin_db=c.detect_margin_db,
            detect_sigmas=c.detect_sigmas,
        )
        self._search = SweepSearch(
            self.workspace,
            step_m=c.step_m,
            max_azimuth_step_rad=c.max_azimuth_step_rad,
            rings=c.rings,
        )
        self._rng = np.random.default_rng(0)
        self.n_dropped = 0
        self.mode = "baseline"
        self._hold = np.zeros(3)
        self._dir = 2
        self._tried: set[int] = set()
        self._below = 0
        self._best_ma = -math.inf
        self._best_p = np.zeros(3)
        self._silent = 0
        self._positions: deque[np.ndarray] = deque(maxlen=self.config.window)
        self._memory: deque[tuple[float, np.ndarray]] = deque(maxlen=self.config.memory_steps)

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        p0 = np.asarray(world_t_ee0, dtype=float).reshape(3)
        self._rng = rng
        self._filter.reset()
        self._search.reset(p0, rng)
        self.n_dropped = 0
        self.mode = "baseline"
        self._hold = self.workspace.clip(p0)
        self._dir = self._search.direction
        self._tried = set()
        self._below = 0
        self._best_ma = -math.inf
        self._best_p = self._hold.copy()
        self._silent = 0
        self._positions = deque(maxlen=self.config.window)
        self._memory = deque(maxlen=self.config.memory_steps)
        self._noses: deque[np.ndarray] = deque(maxlen=self.config.window)
        self._best_nose = self._hold.copy()
        self._held = 0
        self._anchor: np.ndarray | None = None
        self._held_dirs: set[int] = set()
        self._settle = -1  # actions spent settling on the best point (-1: not settling)
        self.declared: np.ndarray | None = None

    def _declare_check(self, st: FilterState, improved: bool) -> bool:
        """Count the actions the local maximum has held; True once it held long enough.

        improved: this action's moving average is the best so far (the best point moved to the
        centroid behind it). The hold restarts when the best point moves farther than
        declare_radius_m from where the hold began, or the policy is not ascending."""
        c = self.config
        if self.mode != "ascend":
            self._held = 0
            return False
        if improved and (
            self._anchor is None
            or float(np.linalg.norm(self._best_nose - self._anchor)) > c.declare_radius_m
        ):
            self._anchor = self._best_nose.copy()
            self._held = 0
            self._held_dirs = set()
        if self._anchor is None:
            return False
        self._held += 1
        self._held_dirs.add(self._dir)  # the move that brought this reading
        p = np.asarray(self._best_p, dtype=float)
        movable = {d for d in range(6) if np.linalg.norm(self._step(p, d) - p) > 0.5e-3}
        return self._held >= c.declare_hold_steps and movable <= self._held_dirs

    def _settle_on_best(self, inp: PolicyInput) -> Command:
        """After the local maximum held: bring the nose to the best point, then declare it."""
        c = self.config
        far = float(np.linalg.norm(nose_position(inp) - self._best_nose)) > c.settle_m
        if far and self._settle < c.settle_max_steps:
            self._settle += 1
            return Command(
                ee_target_for_nose(inp, self._best_nose, self.workspace),
                note="settle on the local maximum",
                phase="settle",
            )
        self.declared = self._best_nose.copy()
        p = np.asarray(inp.world_t_ee, dtype=float).reshape(3)
        return Command(
            self.workspace.clip(p),
            done=True,
            declared_position_m=self.declared,
            note=f"declare: local maximum held {self._held} actions",
            phase="declare",
        )

    def _step(self, p: np.ndarray, d: int) -> np.ndarray:
        c = self.config
        return cylindrical_step(
            p,
            d,
            step_m=c.step_m,
            max_azimuth_step_rad=c.max_azimuth_step_rad,
            workspace=self.workspace,
        )

    def _turn(self, p: np.ndarray) -> int:
        """Where to go when the signal stops rising.

        Back toward the best recent point (the centroid of the positions behind the best
        moving average) when it is more than half a step away; otherwise a direction not tried
        since the last rise, perpendicular first, the reverse last.
        """
        self._tried.add(self._dir)
        if self._memory:
            best_ma, best_c = max(self._memory, key=lambda m: m[0])
            gap = float(np.linalg.norm(best_c - p))
            worse = best_ma - self._memory[-1][0] > self.config.detect_margin_db
            if worse and gap > 0.5 * self.config.step_m:
                dists = [float(np.linalg.norm(self._step(p, d) - best_c)) for d in range(6)]
                d_best = int(np.argmin(dists))
                if dists[d_best] < gap - 0.25 * self.config.step_m:
                    return d_best
        rev = _reverse(self._dir)
        options = [d for d in range(6) if d not in self._tried and d != rev]
        if not options and rev not in self._tried:
            options = [rev]
        if not options:  # every direction failed: a local maximum; start over around it
            self._tried = set()
            options = [d for d in range(6) if d != self._dir]
        # Directions blocked by the workspace boundary are no use.
        movable = [d for d in options if np.linalg.norm(self._step(p, d) - p) > 0.5e-3]
        pool = movable or options
        return int(pool[int(self._rng.integers(len(pool)))])

    def act(self, inp: PolicyInput) -> Command:
        p = np.asarray(inp.world_t_ee, dtype=float).reshape(3)
        if self.declared is not None:  # asked again after a declaration: hold, and repeat it
            return Command(
                self.workspace.clip(p),
                done=True,
                declared_position_m=self.declared,
                note="declared",
                phase="declare",
            )
        if self._settle >= 0:
            return self._settle_on_best(inp)
        st, dropped = self._filter.update(inp.observations)
        if dropped:
            self.n_dropped += dropped
            logger.debug("gradient: dropped %d unusable observations at k=%d", dropped, inp.k)
        if st is None:
            # No new evidence: hold in baseline (not for ever), sweep in search, hold in ascend.
            return self._no_evidence(p, inp)
        self._positions.append(p.copy())
        nose = nose_position(inp)
        self._noses.append(nose)
        if self.mode == "baseline":
            if not self._filter.calibrated:
                return Command(self._hold, note="baseline")
            self.mode = "search"
        improved = False
        if st.detected:
            centroid = np.mean(self._positions, axis=0)
            self._memory.append((st.y_ma, centroid))
            if st.y_ma > self._best_ma:
                improved = True
                self._best_ma = st.y_ma
                self._best_p = centroid
                self._best_nose = np.mean(self._noses, axis=0)
        if self._declare_check(st, improved):
            self._settle = 0
            return self._settle_on_best(inp)
        if self.mode == "search":
            if st.detected:
                self.mode = "ascend"
                self._dir = self._search.direction
                self._tried = set()
                self._below = 0
                return Command(self._step(p, self._dir), note="ascend: plume found")
            return Command(self._search_target(inp), note="search")
        # ascend
        if not st.detected:
            self._below += 1
            if self._below >= self.config.lost_steps:
                self.mode = "search"
                self._search.reset(self._best_p, self._rng)
                return Command(self.workspace.clip(self._best_p), note="lost: back to best")
        else:
            self._below = 0
        if st.rising:
            self._tried = set()
            target = self._step(p, self._dir)
            if np.linalg.norm(target - p) < 1e-3 * 0.5:  # blocked by the workspace
                self._dir = self._turn(p)
                target = self._step(p, self._dir)
            return Command(target, note=f"ascend: rising, dir {self._dir}")
        self._dir = self._turn(p)
        return Command(self._step(p, self._dir), note=f"ascend: turn to dir {self._dir}")

    def _search_target(self, inp: PolicyInput) -> np.ndarray:
        nose = nose_position(inp)
        return ee_target_for_nose(inp, self._search.next_target(nose), self.workspace)

    def _no_evidence(self, p: np.ndarray, inp: PolicyInput) -> Command:
        if self.mode == "baseline":
            self._silent += 1
            if self._silent < self.config.n_baseline:
                return Command(self._hold, note="baseline: no observations")
            # No signal at all: search anyway; the baseline completes when samples come.
            self.mode = "search"
        if self.mode == "search":
            return Command(self._search_target(inp), note="search: no observations")
        return Command(self.workspace.clip(p), note="ascend: no observations, hold")
