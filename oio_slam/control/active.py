"""Active seeker: the policy behind ``--algo isam2`` and ``--algo ekf``.

Every action is chosen by what the readings are expected to tell about the source, from the
first reading on; the estimator's landmark bank decides when to stop.

- **Belief.** A :class:`~oio_slam.estimation.belief.GridBelief` over the source position takes
  every reading (detections, weak readings and non-detections) at the sensor position it was
  sampled at: a MOX or EC sensor reports the air of a few seconds ago, so the reading of action
  k is placed at the sensor positions of action k - ``lag_steps``.
- **Motion.** Candidate nose (sensor midpoint) targets: a fan of points one and three
  actions away along 26 directions, the spot the nose is on (dwell), the belief's peak and the
  best landmark, all clipped to the workspace; with a landmark, also a shell of points
  ``shell_radii_m`` from it along 14 bearings (near-field refinement: a reading's information
  about the position grows as the RSSI slope squared, largest a few cm from the source).
  With a :class:`~oio_slam.control.reach.ReachMap` every candidate is checked against the
  arm's reach (joint limits, by table IK) and timed by its jerk-limited joint move from the
  current joints; without one, by the distance at ``nose_speed_mps``.
  Each is scored, infotaxis-style, by the expected entropy drop of a reading there: with
  probability p (the belief's mass within ``found_radius_m``) the source is there and all but
  the entropy of one success-radius ball is gone, else the reading tells its mutual information
  with the source (its outcome discretised: non-detection or one of a few detected levels).
  That is weighed by the reading's decorrelation from those already taken (a reading next to a
  recent one repeats much of it: factor 1 - exp(-dt / tau) exp(-dx / ell), tau the readings'
  calibrated correlation time, ell ``correlation_length_m``) and divided by the time to get
  there at the arm's speed (at least one sensing period): dwelling competes with moving on the
  same scale. Exploration is what this criterion does while the belief is flat: toward mass the
  non-detections have not ruled out. ``landmark_weight`` > 0 adds the best landmark's own
  (D-optimal) information gain, in the same nats, times the grid's probability that the
  landmark is the source (its mass within ``found_radius_m``: a biased landmark the grid
  doubts does not hold the nose): exploration and refinement compete on one criterion,
  re-ranked every action (when the bank changes its mind, so do the candidates).
- **Seeding.** While the bank holds no landmark the grid has not ruled out, and once the grid
  has a clear mode (its moment-matched covariance's largest sigma at most ``seed_sigma_m``,
  after ``seed_min_detections`` detected readings), the command carries a
  :class:`~oio_slam.types.LandmarkProposal`: the grid's mean and covariance (grid-quantised),
  its strength marginal's mean and sigma. The loop offers it to the estimator, which starts a
  landmark with that prior (the grid's readings are not added again).
- **Declaration.** When the best landmark (the bank's rank order, skipping one where the grid
  belief has ruled the source out: density below ``min_belief_ratio`` of its peak) has a 95 %
  ellipsoid inside the success radius, the nose goes to it ("approach"), and once the nose is
  within ``at_estimate_m`` of it the policy declares it (the landmark's position and covariance).
  The bank is re-read every action: when it changes its mind the search resumes.

- **Refusals.** A target the arm refused (``PolicyInput.refused_target_m``: a safety check
  held the arm instead) is remembered for ``refusal_memory_actions`` actions: no candidate
  within ``refusal_radius_m`` of it is chosen (the spot the nose is on excepted: holding is
  what the arm does anyway), and a landmark there is not approached, so the nose moves on.
- **Ablations.** ``propose_landmarks = False``: the grid never proposes a landmark (landmarks
  start only through the estimator's own initialisation gate). ``exploration = "sweep"``: while
  no landmark is declarable, the motion is the coverage sweep of
  :class:`~oio_slam.control.sweep.ExplorationSweep` (phase "sweep") instead of the information
  criterion; the belief, the proposals, the approach and the declaration are unchanged.
- **Horizon.** ``horizon = True`` (off by default): receding-horizon exploration. The
  candidates also hold far waypoints, the centres of a ``waypoint_grid`` of equal cells over
  the whole workspace shell (azimuth x radius x height, those the reach map rules out dropped:
  uniform, no place favoured), and every candidate is scored over the readings the move takes
  on its way, one per sensing action (:meth:`ActiveSeeker.path_scores`): the found outcome on
  the union of the path's ``found_radius_m`` balls, each reading's information (decorrelated
  from the readings taken and from the path's own earlier ones), over the move's jerk-limited
  time. A one-action candidate scores what the one-step criterion gives. A far waypoint
  chosen becomes the plan: it is kept while no candidate scores more than ``switch_margin``
  above it, until the nose is there or ``commit_max_actions`` actions have passed, so the arm
  crosses the workspace at its joint speed instead of stopping every action.
- **Probes.** ``probe = True`` (off by default): once the best landmark is close to declarable
  but not yet declarable, the nose visits a small pattern of points about it and holds at each
  until every sensor's readings are settled (:mod:`oio_slam.control.probe`, phase "probe").

Each Command carries its ``phase`` ("localise", "refine", "dwell", "approach", "declare",
"sweep", "probe") and its ``expected_gain`` (expected nats per second of the chosen candidate;
for approach, of a reading at the landmark; for a probe, the landmark information of a reading
at the held point per sensing period; None for a sweep action).
:attr:`ActiveSeeker.last_decision` gives what the last action weighed (its candidates and their
scores, the one chosen, the belief's heaviest cells) for logs and the rerun recording.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.control.probe import Probe, ProbePattern
from oio_slam.control.reach import ReachMap
from oio_slam.control.sweep import ExplorationSweep, SweepPattern
from oio_slam.errors import ConfigError
from oio_slam.estimation.belief import (
    GridBelief,
    GridBeliefConfig,
    RangeModel,
    pairwise_distances,
)
from oio_slam.models.rssi import STILL_RADIUS_M, StillTracker
from oio_slam.types import Landmark, LandmarkBank, LandmarkProposal

logger = logging.getLogger(__name__)

# the shell's bearings: the 6 axes and the 8 cube diagonals
_SHELL = np.array(
    [
        v / np.linalg.norm(v)
        for v in (
            np.array([x, y, z], float) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)
        )
        if np.count_nonzero(v) in (1, 3)
    ]
)

_DIRECTIONS = np.array(
    [
        v / np.linalg.norm(v)
        for v in (
            np.array([x, y, z], float) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)
        )
        if np.any(v)
    ]
)


def _within(a_m: np.ndarray, b_m: np.ndarray, radius_m: float) -> np.ndarray:
    """(P, M) which rows of b_m (M, 3) [m] lie within radius_m [m] of each row of a_m (P, 3)
    [m] (squared distances against the squared radius: no square roots)."""
    d2 = np.zeros((len(a_m), len(b_m)))
    for k in range(3):
        dk = np.subtract.outer(a_m[:, k], b_m[:, k])
        dk *= dk
        d2 += dk
    return d2 <= radius_m * radius_m


def chi2_quantile_3(p: float) -> float:
    """The p quantile of the chi-square distribution with 3 degrees of freedom."""
    from scipy.special import gammaincinv

    return 2.0 * float(gammaincinv(1.5, p))


def ellipsoid_radius_m(covariance_m2: np.ndarray, p: float = 0.95) -> float:
    """Largest semi-axis [m] of the p-probability ellipsoid of a 3-D Gaussian with this
    covariance (inf when it is not finite)."""
    c = np.asarray(covariance_m2, dtype=float)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)):
        return math.inf
    lam = float(np.linalg.eigvalsh(0.5 * (c + c.T))[-1])
    return math.sqrt(max(lam, 0.0) * chi2_quantile_3(p))


def grid_proposal(
    belief: GridBelief, *, min_detections: int, max_sigma_m: float
) -> LandmarkProposal | None:
    """A landmark proposal from a grid belief: its moment-matched mean and covariance (plus
    the grid's quantisation, resolution^2 / 12 per axis) and its strength marginal's mean and
    sigma (plus the strength grid's quantisation); None before min_detections detected
    readings or while the covariance's largest sigma exceeds max_sigma_m [m]."""
    b = belief
    if b.n_readings - b.n_censored < min_detections:
        return None
    h = b.config.resolution_m
    cov = b.covariance() + np.eye(3) * h * h / 12.0
    if float(np.linalg.eigvalsh(cov)[-1]) > max_sigma_m**2:
        return None
    pa = b.strength_weights()
    pa = pa / pa.sum()
    a = b.strengths_db
    mean_a = float(pa @ a)
    step = float(np.min(np.diff(np.sort(a)))) if len(a) > 1 else 1.0
    var_a = float(pa @ (a - mean_a) ** 2) + step * step / 12.0
    return LandmarkProposal(b.mean(), cov, mean_a, math.sqrt(var_a))


@dataclass(frozen=True, slots=True)
class Decision:
    """What the active seeker weighed at one action (:attr:`ActiveSeeker.last_decision`).

    k: the action (PolicyInput.k); t_s: its time [s]. phase and expected_gain: the
    Command's (expected nats per second; None for a sweep action). target_m: (3,) the nose
    target [m]. candidates_m: (P, 3) the candidate nose targets scored [m] and scores: (P,)
    their scores [nats/s] (-inf: excluded near a refused target); both empty when the action
    was not chosen among candidates (approach, declare, sweep). chosen_index: the row of
    candidates_m chosen, or None. belief_cells_m: (C, 3) centres [m] of the fewest grid cells
    holding ``DECISION_BELIEF_MASS`` of the belief (at most ``DECISION_BELIEF_CELLS``),
    heaviest first, and belief_mass: (C,) their posterior mass, after the action's readings.
    """

    k: int
    t_s: float
    phase: str
    expected_gain: float | None
    target_m: np.ndarray
    candidates_m: np.ndarray
    scores: np.ndarray
    chosen_index: int | None
    belief_cells_m: np.ndarray
    belief_mass: np.ndarray


#: The belief mass and the most cells a Decision carries.
DECISION_BELIEF_MASS = 0.95
DECISION_BELIEF_CELLS = 400


@dataclass(frozen=True, slots=True)
class _Decided:
    """The last action's choice, kept until last_decision builds a Decision from it."""

    k: int
    t_s: float
    command: Command
    candidates_m: np.ndarray | None
    scores: np.ndarray | None
    chosen_index: int | None


@dataclass(frozen=True, slots=True)
class _Plan:
    """The far waypoint the nose is committed to (ActiveConfig.horizon): its position (3,)
    [m] and the action it was chosen at."""

    waypoint_m: np.ndarray
    k0: int


@dataclass(frozen=True, slots=True)
class PathReadings:
    """The readings a move to each of P candidates takes on the way (ActiveConfig.horizon).

    points_m: (P, L, 3) where the nose is at each reading [m] (the last valid one: the
    candidate); valid: (P, L) which of the L slots hold a reading; weight: (P, L) how many
    sensing actions each reading stands for (more than one when a long path is thinned to
    path_readings_max); ahead_s: (P, L) when each reading is taken, from now [s].
    """

    points_m: np.ndarray
    valid: np.ndarray
    weight: np.ndarray
    ahead_s: np.ndarray


#: A candidate this close to the nose is a hold, never excluded by a refusal [m].
_HOLD_M = 5e-3

#: ActiveConfig.exploration: the information criterion, or the coverage sweep (ablation).
EXPLORATIONS = ("information", "sweep")


@dataclass(frozen=True, slots=True, kw_only=True)
class ActiveConfig:
    """success_radius_m: the trial's success radius [m]; a landmark is declarable when its
    ``declare_probability`` ellipsoid fits inside it. found_radius_m: the radius of the motion's
    "found" outcome [m] (the paper's 10 cm; kept apart from success_radius_m so that a trial
    scored with another radius moves the same way). at_estimate_m: how close the nose must be
    to the landmark to declare [m]. step_m: nose travel of one action [m] (10 deg/s per joint:
    about 5 cm at the SO-101's reach); nose_speed_mps: the speed used to time a candidate;
    lookahead_actions: candidate distances along each direction, in actions. lag_steps: how
    many actions a reading lags the air it sampled. correlation_length_m: decorrelation length
    of readings in space [m]; correlation_time_s: in time [s] (the calibrated correlation time
    in readings times the sensing period; see :meth:`for_model`). min_belief_ratio: a landmark
    where the grid's density is below this fraction of its peak is not acted on.
    landmark_weight: weight of the best landmark's own expected information (D-optimal, see
    :meth:`ActiveSeeker.landmark_information`), times the grid's mass near the landmark,
    added to the grid's (0: the grid alone; unweighted by that mass it was measured to hold
    the nose at a biased landmark instead of exploring the belief).
    shell_radii_m: radii of the near-field shell of candidates about the best landmark [m]
    (empty: none). seed_sigma_m: the grid proposes a landmark once its moment-matched
    covariance's largest sigma is at most this [m]; seed_min_detections: and it has seen at
    least this many detected readings. arrival_slack_s: a candidate is timed in whole sensing
    periods, the first action at or after the arm's arrival less this slack [s] (>= 0).
    propose_landmarks: the grid seeds landmarks (False: the late-initialisation ablation).
    exploration: "information" (the criterion above) or "sweep" (the coverage sweep of
    ``sweep_pattern`` while no landmark is declarable: the exploration ablation).
    refusal_radius_m: candidates this close to a refused target are not chosen [m];
    refusal_memory_actions: for this many actions after the refusal (>= 1).
    probe: settled probes about a landmark close to declarable (:mod:`oio_slam.control.probe`;
    False: never); probe_pattern: where and how long they hold.
    horizon: receding-horizon exploration (module docstring, Horizon; False: the one-step
    criterion over the fan). waypoint_grid: (azimuths, radii, heights) cells of the far
    waypoints' lattice over the workspace; path_readings_max: a longer path keeps this many
    of its readings, each standing for its share; found_samples: belief samples for the path's
    found outcome; switch_margin: a candidate must score this fraction above the committed
    waypoint to replace it (>= 0); commit_max_actions: the plan is dropped after this many
    actions."""

    success_radius_m: float = 0.10
    found_radius_m: float = 0.10
    declare_probability: float = 0.95
    at_estimate_m: float = 0.03
    step_m: float = 0.05
    nose_speed_mps: float = 0.05
    sensing_period_s: float = 1.0
    lookahead_actions: tuple[int, ...] = (1, 3)
    lag_steps: int = 2
    correlation_length_m: float = 0.03
    correlation_time_s: float = 6.0
    min_belief_ratio: float = 0.05
    landmark_weight: float = 1.0
    shell_radii_m: tuple[float, ...] = (0.03, 0.05, 0.08)
    seed_sigma_m: float = 0.12
    seed_min_detections: int = 3
    arrival_slack_s: float = 0.25
    belief: GridBeliefConfig = field(default_factory=GridBeliefConfig)
    propose_landmarks: bool = True
    exploration: str = "information"
    sweep_pattern: SweepPattern = field(default_factory=SweepPattern)
    refusal_radius_m: float = 0.03
    refusal_memory_actions: int = 10
    probe: bool = False
    probe_pattern: ProbePattern = field(default_factory=ProbePattern)
    horizon: bool = False
    waypoint_grid: tuple[int, int, int] = (10, 3, 3)
    path_readings_max: int = 8
    found_samples: int = 256
    switch_margin: float = 0.25
    commit_max_actions: int = 30

    def __post_init__(self) -> None:
        for name in (
            "success_radius_m",
            "found_radius_m",
            "at_estimate_m",
            "step_m",
            "nose_speed_mps",
            "sensing_period_s",
            "correlation_length_m",
            "correlation_time_s",
            "seed_sigma_m",
            "refusal_radius_m",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"ActiveConfig.{name} must be positive, got {v!r}")
        if not (0.0 < self.declare_probability < 1.0):
            raise ConfigError("ActiveConfig.declare_probability must be in (0, 1)")
        if not (0.0 <= self.min_belief_ratio < 1.0):
            raise ConfigError("ActiveConfig.min_belief_ratio must be in [0, 1)")
        if not (isinstance(self.lag_steps, int) and self.lag_steps >= 0):
            raise ConfigError(
                f"ActiveConfig.lag_steps must be an integer >= 0, got {self.lag_steps!r}"
            )
        if not self.lookahead_actions or any(
            not isinstance(m, int) or m < 1 for m in self.lookahead_actions
        ):
            raise ConfigError("ActiveConfig.lookahead_actions must be integers >= 1")
        if any(not (math.isfinite(r) and r > 0) for r in self.shell_radii_m):
            raise ConfigError("ActiveConfig.shell_radii_m must be positive")
        if not (math.isfinite(self.landmark_weight) and self.landmark_weight >= 0):
            raise ConfigError("ActiveConfig.landmark_weight must be >= 0")
        if not (math.isfinite(self.arrival_slack_s) and self.arrival_slack_s >= 0):
            raise ConfigError("ActiveConfig.arrival_slack_s must be >= 0")
        if not (isinstance(self.seed_min_detections, int) and self.seed_min_detections >= 0):
            raise ConfigError("ActiveConfig.seed_min_detections must be an integer >= 0")
        if not isinstance(self.propose_landmarks, bool):
            raise ConfigError(
                f"ActiveConfig.propose_landmarks must be true or false, "
                f"got {self.propose_landmarks!r}"
            )
        if self.exploration not in EXPLORATIONS:
            raise ConfigError(
                f"ActiveConfig.exploration must be one of {', '.join(EXPLORATIONS)}, "
                f"got {self.exploration!r}"
            )
        if not (isinstance(self.refusal_memory_actions, int) and self.refusal_memory_actions >= 1):
            raise ConfigError("ActiveConfig.refusal_memory_actions must be an integer >= 1")
        if not isinstance(self.probe, bool):
            raise ConfigError(f"ActiveConfig.probe must be true or false, got {self.probe!r}")
        if not isinstance(self.horizon, bool):
            raise ConfigError(f"ActiveConfig.horizon must be true or false, got {self.horizon!r}")
        g = self.waypoint_grid
        if len(g) != 3 or any(not isinstance(n, int) or n < 1 for n in g):
            raise ConfigError(
                f"ActiveConfig.waypoint_grid must be three integers >= 1 (azimuths, radii, "
                f"heights), got {g!r}"
            )
        if not (isinstance(self.path_readings_max, int) and self.path_readings_max >= 1):
            raise ConfigError("ActiveConfig.path_readings_max must be an integer >= 1")
        if not (isinstance(self.found_samples, int) and self.found_samples >= 8):
            raise ConfigError("ActiveConfig.found_samples must be an integer >= 8")
        if not (math.isfinite(self.switch_margin) and self.switch_margin >= 0):
            raise ConfigError("ActiveConfig.switch_margin must be >= 0")
        if not (isinstance(self.commit_max_actions, int) and self.commit_max_actions >= 1):
            raise ConfigError("ActiveConfig.commit_max_actions must be an integer >= 1")

    def for_model(self, model) -> ActiveConfig:
        """This config with correlation_time_s from the model's correlation time in readings
        (one reading per sensing period)."""
        from dataclasses import replace

        tau = float(getattr(model, "correlation_readings", 1.0))
        return replace(self, correlation_time_s=max(tau, 1.0) * self.sensing_period_s)


class ActiveSeeker:
    """Policy: information-seeking motion on a grid belief, declaration by the landmark bank."""

    def __init__(
        self,
        name: str,
        model: RangeModel,
        workspace: Workspace | None = None,
        config: ActiveConfig | None = None,
        belief: GridBelief | None = None,
        reach: ReachMap | None = None,
    ) -> None:
        """belief: the prior grid (its cells and likelihood are reused on every reset); None
        builds one over the workspace from config.belief. reach: the arm's reach map (None:
        candidates are checked against the workspace only, timed by distance)."""
        self.name = name
        self.reach = reach
        self.model = model
        self.workspace = workspace or Workspace()
        self.config = config or ActiveConfig()
        self.belief = (
            belief
            if belief is not None
            else GridBelief.for_workspace(self.workspace, model, self.config.belief)
        )
        self._template = self.belief
        self._phase = "localise"
        self._rng = np.random.default_rng(0)
        self._sensor_history: deque[np.ndarray] = deque(maxlen=self.config.lag_steps + 1)
        self._readings: deque[tuple[float, np.ndarray]] = deque(maxlen=32)
        self._still = StillTracker(float(getattr(model, "still_radius_m", STILL_RADIUS_M)))
        self.last_candidates: np.ndarray | None = None
        self.last_scores: np.ndarray | None = None
        self.n_unreachable = 0  # candidates the reach map ruled out
        self.n_dropped = 0  # observations with an unknown sensor or a non-finite rssi
        self.n_refused = 0  # targets the arm refused (PolicyInput.refused_target_m)
        self._refused: deque[tuple[int, np.ndarray]] = deque()  # (action, target [m])
        self._sweep = ExplorationSweep(self.config.sweep_pattern, self.workspace)
        self._sweeping = False
        self._decided: _Decided | None = None
        self._probe = Probe.for_model(self.config.probe_pattern, model)
        self._waypoints = self._waypoint_lattice() if self.config.horizon else np.zeros((0, 3))
        self._plan: _Plan | None = None

    @property
    def phase(self) -> str:
        return self._phase

    @property
    def last_decision(self) -> Decision | None:
        """What the last act weighed (candidates, scores, the choice, the belief), or None
        before the first action of a trial. Built on access: acting costs nothing more."""
        d = self._decided
        if d is None:
            return None
        cmd = d.command
        cells = self.belief.heaviest_cells(DECISION_BELIEF_MASS, DECISION_BELIEF_CELLS)
        pts = np.zeros((0, 3)) if d.candidates_m is None else d.candidates_m.copy()
        scores = np.zeros(0) if d.scores is None else d.scores.copy()
        return Decision(
            k=d.k,
            t_s=d.t_s,
            phase=cmd.phase,
            expected_gain=cmd.expected_gain,
            target_m=np.asarray(cmd.world_t_target, dtype=float).copy(),
            candidates_m=pts,
            scores=scores,
            chosen_index=d.chosen_index,
            belief_cells_m=self.belief.cells_m[cells].copy(),
            belief_mass=self.belief.weights()[cells].copy(),
        )

    def _decide(
        self,
        inp: PolicyInput,
        command: Command,
        candidates_m: np.ndarray | None = None,
        scores: np.ndarray | None = None,
        chosen_index: int | None = None,
    ) -> Command:
        """Keep what this action weighed for :attr:`last_decision`; returns command."""
        self._decided = _Decided(inp.k, float(inp.t_s), command, candidates_m, scores, chosen_index)
        return command

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        self.belief = self._template.fresh()
        self._rng = rng
        self._phase = "localise"
        self._sensor_history.clear()
        self._readings.clear()
        self._still.clear()
        self.n_dropped = 0
        self.n_unreachable = 0
        self.n_refused = 0
        self._refused.clear()
        self._sweep.reset(np.asarray(world_t_ee0, dtype=float))
        self._sweeping = False
        self._decided = None
        self._probe.reset()
        self._plan = None

    # -- refusals -------------------------------------------------------------------------
    def _remember_refusal(self, inp: PolicyInput) -> None:
        """Note the refused target of the last command, forget those older than the memory."""
        if inp.refused_target_m is not None:
            p = np.asarray(inp.refused_target_m, dtype=float).reshape(3)
            if np.all(np.isfinite(p)):
                self.n_refused += 1
                self._refused.append((inp.k, p.copy()))
        while self._refused and inp.k - self._refused[0][0] >= self.config.refusal_memory_actions:
            self._refused.popleft()

    def excluded(self, points: np.ndarray) -> np.ndarray:
        """(P,) which of points (P, 3) [m] lie within refusal_radius_m of a remembered refused
        target."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        if not self._refused:
            return np.zeros(len(pts), dtype=bool)
        ref = np.array([p for _, p in self._refused])
        d = pairwise_distances(pts, ref)
        return np.any(d <= self.config.refusal_radius_m, axis=1)

    # -- the belief -----------------------------------------------------------------------
    def _ingest(self, inp: PolicyInput) -> None:
        sensors = np.asarray(inp.world_t_sensors, dtype=float)
        self._sensor_history.append(sensors.copy())
        self._still.add(inp.t_s, sensors)
        lagged = self._sensor_history[0]  # the sensors lag_steps actions ago (or the oldest)
        z, p, still = [], [], []
        for o in inp.observations:
            if 0 <= o.sensor_id < len(lagged) and math.isfinite(o.rssi):
                z.append(o.rssi)
                p.append(lagged[o.sensor_id])
                still.append(self._still.still_s(o.sensor_id))
            else:
                self.n_dropped += 1
                logger.warning(
                    "step %d: observation of sensor %d (rssi %r) dropped from the "
                    "belief (%d so far)",
                    inp.k,
                    o.sensor_id,
                    o.rssi,
                    self.n_dropped,
                )
        if z:
            self.belief.update(np.array(z), np.array(p), still_s=np.array(still))
            self._readings.append((inp.t_s, np.mean(p, axis=0)))

    def _decorrelation(self, points: np.ndarray, t_s: float) -> np.ndarray:
        """(P,) 1 - the largest correlation of a reading at each point (taken one sensing
        period from now) with the readings already taken."""
        c = self.config
        if not self._readings:
            return np.ones(len(points))
        ts = np.array([r[0] for r in self._readings])
        ps = np.array([r[1] for r in self._readings])
        dt = (t_s + c.sensing_period_s) - ts
        dx = pairwise_distances(points, ps)
        rho = np.exp(-dt / c.correlation_time_s)[None, :] * np.exp(-dx / c.correlation_length_m)
        return 1.0 - rho.max(axis=1)

    # -- landmarks ------------------------------------------------------------------------
    def _best_landmark(self, bank: LandmarkBank | None) -> Landmark | None:
        """The best-ranked landmark the grid belief has not ruled out."""
        if bank is None:
            return None
        for lm in bank.landmarks:
            if self.belief.density_ratio(lm.position_m) >= self.config.min_belief_ratio:
                return lm
        return None

    def declarable(self, lm: Landmark) -> bool:
        """The landmark's declare_probability ellipsoid fits inside the success radius."""
        c = self.config
        return ellipsoid_radius_m(lm.covariance_m2, c.declare_probability) <= c.success_radius_m

    def proposal(self) -> LandmarkProposal | None:
        """The grid's landmark proposal (module docstring, Seeding), or None while it has no
        clear mode."""
        c = self.config
        return grid_proposal(
            self.belief,
            min_detections=c.seed_min_detections,
            max_sigma_m=c.seed_sigma_m,
        )

    def _found_gain(self) -> float:
        """Entropy [nats] the belief loses if the source turns out to lie within found_radius_m
        of the nose: its entropy less that of a flat belief over the cells of one such ball
        (>= 0)."""
        b = self.belief
        vol = b.config.resolution_m**3
        n_ball = max(4.0 / 3.0 * math.pi * self.config.found_radius_m**3 / vol, 1.0)
        return max(b.entropy() - math.log(n_ball), 0.0)

    def landmark_information(self, points: np.ndarray, lm: Landmark) -> np.ndarray:
        """(P,) expected information [nats] of one reading at each point (P, 3) [m] about the
        landmark's position: 0.5 log(1 + g^2 u' P u / s^2), u the unit vector to the landmark,
        g the RSSI slope at that range, P its covariance, s the posterior's per-reading sigma
        of a reading at that point (D-optimal active sensing, one step ahead). With a
        heteroscedastic model s is the model's factor_sigma_at(|point - landmark|, trace P): a
        reading next to the landmark, a dB or two noisy, is worth what it tells; without one,
        the effective sigma at every point."""
        lk = self.belief.likelihood
        dv = np.asarray(lm.position_m, float)[None, :] - points
        d = np.linalg.norm(dv, axis=1)
        u = dv / np.maximum(d, 1e-9)[:, None]
        g = lk.slope(d, float(lm.source_strength))
        cov = np.asarray(lm.covariance_m2, float)
        if not np.all(np.isfinite(cov)):
            return np.zeros(len(points))
        var = np.einsum("pi,ij,pj->p", u, cov, u)
        if not lk.heteroscedastic:
            return 0.5 * np.log1p(g * g * var / lk.sigma_db**2)
        s = lk.sigma_at(d, float(np.trace(cov)))
        return 0.5 * np.log1p(g * g * var / (s * s))

    # -- motion ---------------------------------------------------------------------------
    def candidates(
        self, nose: np.ndarray, extra: list[np.ndarray], shell_about: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """((P, 3) candidate nose targets [m], (P,) which are on the near-field shell): the
        dwell spot first, the fan, the extras, the shell about shell_about (3,) [m] (None:
        no shell), clipped to the workspace, near-duplicates dropped."""
        c = self.config
        parts = [np.asarray(nose, float)[None, :]]
        parts += [nose + m * c.step_m * _DIRECTIONS for m in c.lookahead_actions]
        parts += [np.asarray(e, float).reshape(1, 3) for e in extra]
        n_plain = sum(len(q) for q in parts)
        if shell_about is not None:
            centre = np.asarray(shell_about, float)
            parts += [centre + r * _SHELL for r in c.shell_radii_m]
        pts = self.workspace.clip_many(np.vstack(parts))
        shell = np.arange(len(pts)) >= n_plain
        # drop near-duplicates (clipping folds many fan points onto the boundary): keep a point
        # unless an earlier one lies within a quarter step (a shell point: 5 mm)
        d = pairwise_distances(pts, pts)
        tol = np.where(shell, 5e-3, 0.25 * c.step_m)
        close = np.tril(d <= tol[:, None], k=-1)
        keep = ~close.any(axis=1)
        return pts[keep], shell[keep]

    def travel_time_s(
        self, nose: np.ndarray, points: np.ndarray, q_rad: np.ndarray | None = None
    ) -> np.ndarray:
        """(P,) time to bring the nose to each point and take a reading there [s] (whole
        sensing periods, at least one; inf where the reach map says the arm cannot). With a
        reach map and the joints q_rad (J,) [rad]: the jerk-limited joint move; else distance
        at nose_speed_mps (the first point, the dwell spot, is always one period)."""
        c = self.config
        if self.reach is not None and q_rad is not None:
            ok, q = self.reach.solve(points)
            t = self.reach.travel_time_s(q_rad, q, points)
            t[0] = 0.0  # the dwell spot: where the arm is
            self.n_unreachable += int(np.count_nonzero(~ok[1:]))
        else:
            t = np.linalg.norm(points - nose, axis=1) / c.nose_speed_mps
        # the reading at a target is the one of the first sensing action after the arm gets
        # there (arriving up to arrival_slack_s late still counts: the reading spans the action)
        with np.errstate(invalid="ignore"):
            periods = np.ceil((t - c.arrival_slack_s) / c.sensing_period_s - 1e-9)
        return np.maximum(c.sensing_period_s, periods * c.sensing_period_s)

    # -- receding-horizon exploration (ActiveConfig.horizon) ------------------------------
    def _waypoint_lattice(self) -> np.ndarray:
        """(W, 3) the far waypoints [m]: the centres of a waypoint_grid (azimuths, radii,
        heights) of equal cells of the workspace shell, those the reach map rules out
        dropped. Uniform over the workspace: no place where a source is thought likelier."""
        ws, (n_az, n_r, n_z) = self.workspace, self.config.waypoint_grid

        def centres(lo: float, hi: float, n: int) -> np.ndarray:
            return lo + (hi - lo) * (np.arange(n) + 0.5) / n

        az, r, z = np.meshgrid(
            centres(ws.azimuth_min_rad, ws.azimuth_max_rad, n_az),
            centres(ws.r_min_m, ws.r_max_m, n_r),
            centres(ws.z_min_m, ws.z_max_m, n_z),
            indexing="ij",
        )
        az, r, z = az.ravel(), r.ravel(), z.ravel()
        pts = np.column_stack([r * np.cos(az), r * np.sin(az), z])
        if self.reach is not None:
            pts = pts[self.reach.solve(pts)[0]]
        return pts

    @property
    def waypoints(self) -> np.ndarray:
        """(W, 3) the far waypoints [m] (empty unless ActiveConfig.horizon)."""
        return self._waypoints.copy()

    def paths(self, nose: np.ndarray, points: np.ndarray, travel_s: np.ndarray) -> PathReadings:
        """The readings on the way to each of points (P, 3) [m] from nose (3,) [m], the move
        taking travel_s (P,) [s] (whole sensing periods, :meth:`travel_time_s`; inf: one
        reading, at the point). One reading per sensing action, at an equal fraction of the
        move each (the arm's moves are time-synchronised joint lines at their velocity limit
        most of the way; the base yaw turns the azimuth at a steady rate), interpolated in
        cylindrical coordinates about the base z axis; a path of more than path_readings_max
        actions keeps that many readings, each standing for its share of them."""
        c = self.config
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        t = np.asarray(travel_s, dtype=float)
        n = np.where(np.isfinite(t), np.rint(t / c.sensing_period_s), 1.0).clip(min=1.0)
        m = np.minimum(n, c.path_readings_max)
        L = int(m.max()) if len(m) else 1
        slot = np.arange(1, L + 1)[None, :]
        valid = slot <= m[:, None]
        frac = np.minimum(slot / m[:, None], 1.0)  # (P, L), 1 at the candidate
        nose = np.asarray(nose, dtype=float)
        r0, az0 = math.hypot(nose[0], nose[1]), math.atan2(nose[1], nose[0])
        r1, az1 = np.hypot(pts[:, 0], pts[:, 1]), np.arctan2(pts[:, 1], pts[:, 0])
        r = r0 + frac * (r1 - r0)[:, None]
        az = az0 + frac * (az1 - az0)[:, None]
        z = nose[2] + frac * (pts[:, 2] - nose[2])[:, None]
        path = np.stack([r * np.cos(az), r * np.sin(az), z], axis=-1)
        path[np.arange(len(pts)), (m - 1).astype(int)] = pts  # exactly the candidate, last
        span = np.where(np.isfinite(t), t, c.sensing_period_s)
        ahead = frac * span[:, None]
        weight = np.where(valid, (n / m)[:, None], 0.0)
        return PathReadings(path, valid, weight, ahead)

    def _path_decorrelation(self, paths: PathReadings, t_s: float) -> np.ndarray:
        """(P, L) 1 - the largest correlation of each reading of the paths with the readings
        already taken and with the path's own earlier readings (the factor of
        :meth:`_decorrelation`, each reading at its own time)."""
        c = self.config
        P, L, _ = paths.points_m.shape
        rho = np.zeros((P, L))
        if self._readings:
            ts = np.array([r[0] for r in self._readings])
            ps = np.array([r[1] for r in self._readings])
            dt = (t_s + paths.ahead_s.reshape(-1, 1)) - ts[None, :]
            dx = pairwise_distances(paths.points_m.reshape(-1, 3), ps)
            past = np.exp(-dt / c.correlation_time_s) * np.exp(-dx / c.correlation_length_m)
            rho = past.max(axis=1).reshape(P, L)
        if L > 1:
            x = paths.points_m
            dx = np.linalg.norm(x[:, :, None, :] - x[:, None, :, :], axis=-1)  # (P, L, L)
            dt = paths.ahead_s[:, :, None] - paths.ahead_s[:, None, :]
            own = np.exp(-np.abs(dt) / c.correlation_time_s) * np.exp(-dx / c.correlation_length_m)
            earlier = np.tril(np.ones((L, L), dtype=bool), k=-1)[None, :, :]  # k' < k
            own = np.where(earlier & paths.valid[:, None, :], own, 0.0).max(axis=2)
            rho = np.maximum(rho, own)
        return 1.0 - rho

    def path_scores(
        self,
        nose: np.ndarray,
        points: np.ndarray,
        t_s: float,
        q_rad: np.ndarray | None,
        lm: Landmark | None,
    ) -> np.ndarray:
        """(P,) expected nats per second of a move to each of points (P, 3) [m] with the
        readings on the way (:meth:`paths`): the found outcome on the union of the path's
        found_radius_m balls (probability p_found that the path passes the source), and, if
        not found, each reading's information about the source and (weighted as in
        :meth:`act`) about the best landmark lm, times its decorrelation, summed over the
        path; divided by the move's time. A one-reading path scores what :meth:`act`'s
        one-step criterion gives."""
        c = self.config
        b = self.belief
        travel = self.travel_time_s(nose, points, q_rad)
        paths = self.paths(nose, points, travel)
        P, L, _ = paths.points_m.shape
        valid = paths.valid
        flat = paths.points_m[valid]  # (Q, 3): the readings only, not the padding
        ci = b.sample(self._rng)
        info = np.zeros((P, L))
        info[valid] = b.sensing_value(flat, c.found_radius_m, self._rng, ci)[0]
        # the found outcome on its own, larger sample: on a flat belief it decides between
        # far waypoints, and a small sample's noise would
        cf = b.sample(self._rng, c.found_samples)
        near = np.zeros((P, L, len(cf)), dtype=bool)
        near[valid] = _within(flat, b.cells_m[cf], c.found_radius_m)
        p_found = near.any(axis=1).mean(axis=1)  # (P,)
        per = (1.0 - p_found)[:, None] * info
        if lm is not None and c.landmark_weight > 0:
            p_lm = b.mass_within(lm.position_m, c.found_radius_m)
            li = np.zeros((P, L))
            li[valid] = self.landmark_information(flat, lm)
            per = per + c.landmark_weight * p_lm * li
        decor = self._path_decorrelation(paths, t_s)
        w = paths.weight
        mean_decor = (w * decor).sum(axis=1) / w.sum(axis=1)
        gain = p_found * self._found_gain() * mean_decor + (w * decor * per).sum(axis=1)
        return gain / travel

    def _horizon_choice(self, k: int, nose: np.ndarray, pts: np.ndarray, score: np.ndarray) -> int:
        """The candidate to take under the receding-horizon plan: the best, unless the
        committed waypoint (while not reached, for at most commit_max_actions) scores within
        switch_margin of it; a far waypoint chosen becomes the plan."""
        c = self.config
        i = int(np.argmax(score))
        plan = self._plan
        if plan is not None:
            reached = float(np.linalg.norm(nose - plan.waypoint_m)) <= 0.5 * c.step_m
            if reached or k - plan.k0 >= c.commit_max_actions:
                plan = None
        if plan is not None:
            d = np.linalg.norm(pts - plan.waypoint_m, axis=1)
            j = int(np.argmin(d))
            if (
                d[j] <= 0.25 * c.step_m
                and np.isfinite(score[j])
                and score[i] <= (1.0 + c.switch_margin) * score[j]
            ):
                self._plan = plan
                return j
        far = len(self._waypoints) > 0 and (
            float(np.min(np.linalg.norm(self._waypoints - pts[i], axis=1))) <= 1e-9
        )
        self._plan = _Plan(pts[i].copy(), k) if far else None
        return i

    def _sweep_command(self, inp: PolicyInput, nose: np.ndarray, propose) -> Command:
        """The exploration ablation's motion: the next target of the coverage sweep."""
        if not self._sweeping:
            self._sweep.restart()  # an approach or a refinement came in between
        self._sweeping = True
        self._phase = "sweep"
        return Command(
            self._sweep.next_target(inp.k, nose),
            frame="nose",
            phase="sweep",
            note=f"sweep lap {self._sweep.lap}"
            + ("" if propose is None else f"; proposes a landmark, sigma {propose.sigma_m:.3f} m"),
            propose=propose,
        )

    def act(self, inp: PolicyInput) -> Command:
        c = self.config
        self._ingest(inp)
        self._remember_refusal(inp)
        nose = np.asarray(inp.world_t_sensors, dtype=float).mean(axis=0)
        lm = self._best_landmark(inp.bank)
        if lm is not None and self.declarable(lm):
            if float(np.linalg.norm(nose - lm.position_m)) <= c.at_estimate_m:
                self._phase = "declare"
                return self._decide(
                    inp,
                    Command(
                        self.workspace.clip(lm.position_m),
                        done=True,
                        frame="nose",
                        note=f"declare landmark {lm.j} sigma {lm.sigma_m:.3f} m",
                        declared_position_m=np.asarray(lm.position_m, float).copy(),
                        declared_covariance_m2=np.asarray(lm.covariance_m2, float).copy(),
                        phase="declare",
                        expected_gain=0.0,
                    ),
                )
            goal = self.workspace.clip(lm.position_m)
            if not self.excluded(goal)[0]:  # else the arm refused it: look elsewhere
                self._phase = "approach"
                self._sweeping = False
                self._plan = None
                gain = float(self.belief.expected_information(goal[None, :], self._rng)[0])
                t = float(self.travel_time_s(nose, np.vstack([nose, goal]), inp.q_rad)[1])
                return self._decide(
                    inp,
                    Command(
                        goal,
                        frame="nose",
                        note=f"approach landmark {lm.j}",
                        phase="approach",
                        expected_gain=gain / t if math.isfinite(t) else 0.0,
                    ),
                )
        if c.probe and lm is not None and (probe := self._probe.act(inp, lm, self)) is not None:
            self._phase, self._sweeping, self._plan = "probe", False, None
            return self._decide(inp, probe)
        propose = self.proposal() if lm is None and c.propose_landmarks else None
        if c.exploration == "sweep":
            return self._decide(inp, self._sweep_command(inp, nose, propose))
        extra = [self.belief.peak()]
        if lm is not None:
            extra.append(lm.position_m)
        if c.horizon:
            return self._act_horizon(inp, nose, lm, extra, propose)
        pts, shell = self.candidates(nose, extra, None if lm is None else lm.position_m)
        info, p_here = self.belief.sensing_value(pts, c.found_radius_m, self._rng)
        # infotaxis: a reading at p either finds the source there (probability p_here: what
        # is left to learn is where in that ball) or tells info nats about it; repeats count
        # less
        gain = p_here * self._found_gain() + (1.0 - p_here) * info
        if lm is not None and c.landmark_weight > 0:
            # what a reading tells the landmark, if the landmark is the source: weighed by the
            # grid's probability that it is (its mass within found_radius_m of the landmark),
            # so a landmark the grid doubts does not hold the nose
            p_lm = self.belief.mass_within(lm.position_m, c.found_radius_m)
            gain = gain + c.landmark_weight * p_lm * self.landmark_information(pts, lm)
        score = gain * self._decorrelation(pts, inp.t_s) / self.travel_time_s(nose, pts, inp.q_rad)
        score = self._mask_refused(pts, nose, score)
        return self._choose(inp, pts, shell, score, int(np.argmax(score)), propose)

    def _mask_refused(self, pts: np.ndarray, nose: np.ndarray, score: np.ndarray) -> np.ndarray:
        """score with the candidates near a refused target at -inf: a refused target's
        neighbourhood is out, but not the spot the nose is on (the arm holds there after a
        refusal anyway; the dwell candidate is elsewhere only when the nose is outside the
        workspace)."""
        if not self._refused:
            return score
        refused = self.excluded(pts) & (np.linalg.norm(pts - nose, axis=1) > _HOLD_M)
        return np.where(refused, -np.inf, score)

    def _choose(
        self,
        inp: PolicyInput,
        pts: np.ndarray,
        shell: np.ndarray,
        score: np.ndarray,
        i: int,
        propose: LandmarkProposal | None,
        label: str | None = None,
    ) -> Command:
        """The command to candidate i of pts (scored by score), its phase from where it lies
        (0: dwell, on the landmark shell: refine, else localise); label names it in the
        command's note (None: the phase)."""
        self.last_candidates, self.last_scores = pts, score
        self._phase = "dwell" if i == 0 else ("refine" if shell[i] else "localise")
        command = Command(
            pts[i],
            frame="nose",
            phase=self._phase,
            expected_gain=float(score[i]),
            note=f"{label or self._phase}: {score[i]:.4f} nats/s"
            + ("" if propose is None else f"; proposes a landmark, sigma {propose.sigma_m:.3f} m"),
            propose=propose,
        )
        return self._decide(inp, command, pts, score, i)

    def _act_horizon(
        self,
        inp: PolicyInput,
        nose: np.ndarray,
        lm: Landmark | None,
        extra: list[np.ndarray],
        propose: LandmarkProposal | None,
    ) -> Command:
        """act's motion under ActiveConfig.horizon: the candidates of :meth:`candidates`
        plus the far waypoints (and the committed one), each scored over its path
        (:meth:`path_scores`), chosen by :meth:`_horizon_choice`."""
        if self._plan is not None:
            extra = extra + [self._plan.waypoint_m]
        extra = extra + list(self._waypoints)
        pts, shell = self.candidates(nose, extra, None if lm is None else lm.position_m)
        score = self.path_scores(nose, pts, inp.t_s, inp.q_rad, lm)
        score = self._mask_refused(pts, nose, score)
        i = self._horizon_choice(inp.k, nose, pts, score)
        label = "waypoint" if self._plan is not None else None
        return self._choose(inp, pts, shell, score, i, propose, label)
