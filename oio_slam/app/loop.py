"""The closed loop: sense, estimate, decide, move; one trial from start to verdict.

The same loop runs the simulator and real hardware: it only talks to the Arm, Nose and Clock
protocols. Ground truth, when there is some (simulation), enters only through ``truth`` and
only for scoring: policies and estimators never see it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from oio_slam.control.policy_base import Command, Policy, PolicyInput
from oio_slam.devices import Arm, Clock, Nose
from oio_slam.errors import ConfigError, OioSlamError
from oio_slam.estimation.estimator_base import Estimator, SeedableEstimator
from oio_slam.kinematics import ArmModel, JointTrajectory, MotionLimits
from oio_slam.models.rssi import STILL_RADIUS_M, StillTracker
from oio_slam.types import JointState, LandmarkBank, Observation, SensorSample, Step

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, kw_only=True)
class LoopConfig:
    """time_limit_s / success_radius_m: the paper's 60 s and 10 cm. sensing_period_s: one
    sensing action (the paper: 1.0 s). score_dt_s: how finely success is checked between
    actions (simulation only). stall_s: a trial whose commanded target and arm both stay still
    this long, with no source found, ends as stalled. shuffle_readings: the ablation that
    shuffles the readings in time (:class:`ShuffledReadings`): the estimator and the policy
    get the same number of readings, from the same sensors at the same times, but each one's
    content is a reading taken at a random earlier moment of the trial."""

    time_limit_s: float = 60.0
    success_radius_m: float = 0.10
    sensing_period_s: float = 1.0
    score_dt_s: float = 0.05
    stall_s: float = 15.0
    sensor_lag_steps: int = 0
    shuffle_readings: bool = False

    def __post_init__(self) -> None:
        for name in (
            "time_limit_s",
            "success_radius_m",
            "sensing_period_s",
            "score_dt_s",
            "stall_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"LoopConfig.{name} must be positive, got {v!r}")
        if self.score_dt_s > self.sensing_period_s:
            raise ConfigError("score_dt_s must not exceed sensing_period_s")
        if not (isinstance(self.sensor_lag_steps, int) and self.sensor_lag_steps >= 0):
            raise ConfigError(
                f"sensor_lag_steps must be an integer >= 0, got {self.sensor_lag_steps!r}"
            )


class ShuffledReadings:
    """The readings of a trial shuffled in time, causally (the future is not known yet): each
    new reading joins the trial's history, and the reading delivered in its slot is drawn
    uniformly from that history (itself included) with rng. The delivered reading takes the
    slot's time and sensor; its rssi, range, value and bout flag are the drawn one's. The
    estimator and the policy get as many readings as without the ablation, from the same
    sensors at the same times, but what each says belongs to a random moment of the trial."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._history: list[Observation] = []

    def __call__(self, obs: tuple[Observation, ...]) -> tuple[Observation, ...]:
        from dataclasses import replace

        self._history.extend(obs)
        out = []
        for slot in obs:
            o = self._history[int(self._rng.integers(len(self._history)))]
            out.append(replace(o, t_s=slot.t_s, sensor_id=slot.sensor_id, warm=slot.warm))
        return tuple(out)


@dataclass(frozen=True, slots=True)
class Truth:
    """Scoring-only ground truth: the target source (3,) [m], the true sensor positions now
    (S, 3) [m], and every source of the world (K, 3) [m] with the target first (None: the
    target alone)."""

    source_m: np.ndarray
    sensor_positions: Callable[[], np.ndarray]
    sources_m: np.ndarray | None = None

    def all_sources(self) -> np.ndarray:
        """(K, 3) [m]: sources_m, or the target alone."""
        if self.sources_m is None:
            return np.asarray(self.source_m, dtype=float).reshape(1, 3)
        return np.asarray(self.sources_m, dtype=float).reshape(-1, 3)


@dataclass(frozen=True, slots=True)
class Declaration:
    """A policy's declaration and, where ground truth exists, its score.

    t_s: when it was made [s]; position_m (3,) / covariance_m2 (3, 3) or None: what the policy
    declared [m, m^2]. error_m: declared position to the target [m]; sensor_distance_m: the
    nearest sensor to the target at that moment [m]; source_index: the row of the world's
    sources within the success radius of the declared position (nearest first), else None;
    success: declared position and a sensor both within the success radius of the target.
    The scored fields are None without ground truth.
    """

    t_s: float
    position_m: np.ndarray
    covariance_m2: np.ndarray | None = None
    error_m: float | None = None
    sensor_distance_m: float | None = None
    source_index: int | None = None
    success: bool | None = None

    @property
    def sigma_m(self) -> float | None:
        """sqrt of the largest eigenvalue of the declared covariance [m], or None."""
        if self.covariance_m2 is None:
            return None
        c = np.asarray(self.covariance_m2, dtype=float)
        if c.shape != (3, 3) or not np.all(np.isfinite(c)):
            return None
        return float(math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (c + c.T))[-1]), 0.0)))


def score_declaration(
    t_s: float,
    position_m: np.ndarray,
    covariance_m2: np.ndarray | None,
    truth: Truth | None,
    success_radius_m: float,
) -> Declaration:
    """Score a declaration against ground truth (see :class:`Declaration`)."""
    pos = np.asarray(position_m, dtype=float).reshape(3)
    cov = None if covariance_m2 is None else np.asarray(covariance_m2, dtype=float).reshape(3, 3)
    if truth is None:
        return Declaration(t_s, pos, cov)
    err = float(np.linalg.norm(pos - truth.source_m))
    sensor_d = float(np.min(np.linalg.norm(truth.sensor_positions() - truth.source_m, axis=1)))
    d_src = np.linalg.norm(truth.all_sources() - pos, axis=1)
    j = int(np.argmin(d_src))
    index = j if d_src[j] <= success_radius_m else None
    return Declaration(
        t_s,
        pos,
        cov,
        err,
        sensor_d,
        index,
        bool(err <= success_radius_m and sensor_d <= success_radius_m),
    )


@dataclass(frozen=True, slots=True)
class StepRecord:
    """Everything that happened at step k, for logs, visualisation and replay."""

    k: int
    t_s: float
    joint_state: JointState
    samples: tuple[SensorSample, ...]
    observations: tuple[Observation, ...]
    bank: LandmarkBank | None
    command: Command
    q_target_rad: np.ndarray
    ik_reached: bool


@dataclass(frozen=True, slots=True)
class TrialOutcome:
    """How a trial ended. success / time_to_localize_s: the paper's criterion (first time a
    sensor came within the success radius of the target; the trial does not stop there).
    declaration: the policy's declaration, scored (None: it never declared). path_length_m:
    distance the nose (sensor midpoint) travelled [m]. decision_ms: wall time of estimator
    plus policy per action [ms] (diagnostic). first_landmark_s: when the bank first held a
    landmark. error: the OioSlamError that ended the trial early (None: it ended normally;
    ``reason`` names it either way)."""

    success: bool
    time_to_localize_s: float | None
    final_distance_m: float | None
    landmark_error_m: float | None
    landmark_sigma_m: float | None
    n_steps: int
    wall_s: float
    reason: str
    declared_found_s: float | None = None
    final_bank: LandmarkBank | None = None
    counters: dict = field(default_factory=dict)
    declaration: Declaration | None = None
    path_length_m: float = 0.0
    decision_ms: tuple[float, ...] = ()
    first_landmark_s: float | None = None
    error: OioSlamError | None = None

    @property
    def first_pass_s(self) -> float | None:
        """The paper's metric (alias of time_to_localize_s)."""
        return self.time_to_localize_s


class StepBuilder:
    """Turns encoder readings and observations into estimator Steps (used online and in replay).

    Sensor response lag: a MOX sensor (rise ~2 s, decay ~8 s) or an EC cell reports the air it
    sampled seconds ago; on a moving arm that shifts every range sphere back along the path,
    like an unmodelled camera-IMU time offset in VIO. With lag_steps = d, the observations of
    action k are attached to the fingertip pose of action k - d (the first d actions' to pose
    0); the pose chain and its odometry are unchanged, only delayed by d actions.

    Each observation gets its ``still_s``: how long its sensor had held still (within
    still_radius_m, by forward kinematics of the encoder readings) when the action that
    produced it began, i.e. the still time at this reading less one action. A held sensor's
    lag no longer matters, so that time is the same whatever lag_steps is.
    """

    def __init__(
        self, arm_model: ArmModel, lag_steps: int = 0, still_radius_m: float = STILL_RADIUS_M
    ) -> None:
        self.arm_model = arm_model
        self.lag_steps = int(lag_steps)
        self.still_radius_m = float(still_radius_m)
        self._history: list[JointState] = []  # the last lag_steps + 2 readings
        self._n = 0  # readings seen
        self._pending: list[Observation] = []
        self._still = StillTracker(self.still_radius_m)

    def add(
        self, js: JointState, obs: tuple[Observation, ...], sensors_m: np.ndarray | None = None
    ) -> Step | None:
        """The Step for the estimator after one action's reading js and observations, or
        None while fewer than lag_steps + 1 readings have come (their observations wait).
        sensors_m: (S, 3) the sensor positions of js when the caller has them already [m]
        (None: forward kinematics here)."""
        self._history.append(js)
        del self._history[: -(self.lag_steps + 2)]
        self._n += 1
        if sensors_m is None:
            sensors_m = self.arm_model.positions(js.q_rad)[1:]
        self._still.add(js.t_s, sensors_m)
        self._pending.extend(replace(o, still_s=self._still.still_s(o.sensor_id)) for o in obs)
        k = self._n - 1 - self.lag_steps
        if k < 0:
            return None
        pose = self._history[-1 - self.lag_steps]
        prev = self._history[-2 - self.lag_steps] if k > 0 else None
        m = self.arm_model
        odo = None if prev is None else m.odometry(prev.q_rad, pose.q_rad, prev.t_s, pose.t_s)
        step = Step(k, pose.t_s, m.world_T_ee(pose.q_rad), odo, tuple(self._pending))
        self._pending = []
        return step


def _best_ik(arm_model: ArmModel, q_start: np.ndarray, source_m: np.ndarray):
    best = None
    for frame in ("nose", 0, 1):
        res = arm_model.ik(np.asarray(source_m, float), q_start, frame=frame)
        if best is None or res.error_m < best.error_m:
            best = res
    return best


def nearest_sensor_reach_m(arm_model: ArmModel, q_start: np.ndarray, source_m: np.ndarray) -> float:
    """How near [m] a sensor can come to source_m: the nearest sensor at the best IK solution
    for the sensor midpoint or either sensor at the source."""
    best = _best_ik(arm_model, q_start, source_m)
    return float(np.min(np.linalg.norm(arm_model.positions(best.q_rad)[1:] - source_m, axis=1)))


def oracle_time_s(
    arm_model: ArmModel,
    q_start: np.ndarray,
    source_m: np.ndarray,
    *,
    limits: MotionLimits,
    success_radius_m: float,
    dt_s: float = 0.01,
    time_limit_s: float = 600.0,
) -> float | None:
    """Time a controller that knows the source needs: IK for the sensor midpoint at the
    source, then one limit-respecting joint move, scored like a trial (first time a sensor is
    within success_radius_m). None when the IK target cannot be brought within the radius."""
    best = _best_ik(arm_model, q_start, source_m)
    traj = JointTrajectory(
        limits, np.asarray(q_start, float), arm_model.lower_rad, arm_model.upper_rad
    )
    traj.set_target(best.q_rad)
    t = 0.0
    while t <= time_limit_s:
        if (
            np.min(np.linalg.norm(arm_model.positions(traj.q)[1:] - source_m, axis=1))
            <= success_radius_m
        ):
            return t
        if traj.at_target:
            return None
        traj.step(dt_s)
        t += dt_s
    return None


def run_trial(
    *,
    arm: Arm,
    nose: Nose,
    clock: Clock,
    arm_model: ArmModel,
    observe: Callable[[list[SensorSample]], list[Observation]],
    policy: Policy,
    estimator: Estimator | None,
    config: LoopConfig,
    rng: np.random.Generator,
    truth: Truth | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
    progress: Callable[[float], None] | None = None,
) -> TrialOutcome:
    """Run one trial. ``observe`` is the frontend (raw samples -> observations).

    Ends when the policy declares (``Command.done``: the arm is stopped where it is and the
    declaration is scored), on time-out, on a stall, or on an OioSlamError raised by a device,
    the world or an estimator (the reason names it; nothing recorded is lost: on_step has seen
    every completed step). Passing near the source does not end a trial: the first pass is
    recorded (the paper's metric) and the search goes on until the policy declares.
    """
    wall0 = time.perf_counter()
    period = config.sensing_period_s
    js = arm.read()
    policy.reset(arm_model.point(js.q_rad, -1), rng)
    success_t = None
    declared_t = None
    declaration: Declaration | None = None
    first_landmark_t = None
    reason = "time limit reached"
    error: OioSlamError | None = None
    k = 0
    last_target = None
    last_ee = None
    still_since = clock.now()
    counters = {"ik_unreached": 0}
    refused_target = None  # the last command's target, when the arm refused it
    decision_ms: list[float] = []
    path_m = 0.0
    last_nose = None
    steps = StepBuilder(arm_model, config.sensor_lag_steps)
    # the ablation's own stream (spawned: the trial's rng stream is the same either way)
    shuffle = ShuffledReadings(rng.spawn(1)[0]) if config.shuffle_readings else None

    try:
        while True:
            t = clock.now()
            js = arm.read()
            samples = nose.read()
            obs = tuple(observe(samples))
            if shuffle is not None:
                obs = shuffle(obs)
            positions = arm_model.positions(js.q_rad)
            if truth is None:  # no ground truth: the path from forward kinematics per action
                here = positions[1:].mean(axis=0)
                if last_nose is not None:
                    path_m += float(np.linalg.norm(here - last_nose))
                last_nose = here
            elif last_nose is None:
                last_nose = truth.sensor_positions().mean(axis=0)
            tic = time.perf_counter()
            bank = None
            if estimator is not None:
                step = steps.add(js, obs, positions[1:])
                if step is not None:
                    estimator.add_step(step)
                bank = estimator.bank()
                if first_landmark_t is None and bank.landmarks:
                    first_landmark_t = t
            inp = PolicyInput(
                k, t, positions[0], positions[1:], obs, bank, js.q_rad, refused_target
            )
            cmd = policy.act(inp)
            if cmd.propose is not None and isinstance(estimator, SeedableEstimator):
                estimator.propose(cmd.propose)  # in the bank from the next action on
            decision_ms.append(1e3 * (time.perf_counter() - tic))
            if cmd.done:
                # the search ends here: hold the arm where it is and score the declaration
                declared_t = t
                where = (
                    positions[1:].mean(axis=0)
                    if cmd.declared_position_m is None
                    else np.asarray(cmd.declared_position_m, dtype=float)
                )
                if where.shape != (3,) or not np.all(np.isfinite(where)):
                    reason = f"policy {policy.name} declared a bad position {where!r}"
                    break
                declaration = score_declaration(
                    t, where, cmd.declared_covariance_m2, truth, config.success_radius_m
                )
                arm.command(js.q_rad)
                if on_step is not None:
                    on_step(StepRecord(k, t, js, tuple(samples), obs, bank, cmd, js.q_rad, True))
                k += 1
                reason = "policy declared the source found"
                break
            target = np.asarray(cmd.world_t_target, dtype=float)
            if target.shape != (3,) or not np.all(np.isfinite(target)):
                reason = f"policy {policy.name} returned a bad target {target!r}"
                break
            ik = arm_model.ik(target, js.q_rad, frame=cmd.frame)
            if not ik.reached:
                counters["ik_unreached"] += 1
            q_target = ik.q_rad
            # an arm behind safety checks (GuardedArm) counts the targets it refuses and holds:
            # the policy hears of it at the next action
            refusals = getattr(arm, "refusals", None)
            arm.command(q_target)
            refused = refusals is not None and getattr(arm, "refusals", refusals) > refusals
            refused_target = target.copy() if refused else None
            if on_step is not None:
                on_step(StepRecord(k, t, js, tuple(samples), obs, bank, cmd, q_target, ik.reached))
            # still = the target and the fingertip both moved less than 5 mm (encoder drift and
            # quantisation move the joint readings a little even when the arm is at rest)
            moving = (
                last_target is None
                or np.linalg.norm(target - last_target) > 5e-3
                or np.linalg.norm(positions[0] - last_ee) > 5e-3
            )
            if moving:
                still_since = t
            last_target, last_ee = target, positions[0]
            k += 1
            # advance to the next sensing action, scoring the paper's first pass in between
            t_next = min(t + period, config.time_limit_s)
            tt = t
            while tt < t_next - 1e-12:
                tt = min(tt + config.score_dt_s, t_next)
                clock.sleep_until(tt)
                if truth is not None:
                    sensors = truth.sensor_positions()
                    here = sensors.mean(axis=0)
                    path_m += float(np.linalg.norm(here - last_nose))
                    last_nose = here
                    if (
                        success_t is None
                        and np.min(np.linalg.norm(sensors - truth.source_m, axis=1))
                        <= config.success_radius_m
                    ):
                        success_t = tt
            if progress is not None:
                progress(clock.now())
            if clock.now() >= config.time_limit_s - 1e-12:
                break
            if clock.now() - still_since >= config.stall_s:
                reason = f"policy {policy.name} stalled for {config.stall_s:.0f} s"
                break
    except OioSlamError as e:
        error = e
        reason = f"{type(e).__name__}: {e}"
        logger.info("trial ended early at step %d: %s", k, reason)
    final_bank = estimator.bank() if estimator is not None and k > 0 else None
    best = final_bank.best() if final_bank is not None else None
    final_d = lm_err = None
    if truth is not None:
        final_d = float(np.min(np.linalg.norm(truth.sensor_positions() - truth.source_m, axis=1)))
        if best is not None:
            lm_err = float(np.linalg.norm(best.position_m - truth.source_m))
    return TrialOutcome(
        success=success_t is not None,
        time_to_localize_s=success_t,
        final_distance_m=final_d,
        landmark_error_m=lm_err,
        landmark_sigma_m=None if best is None else best.sigma_m,
        n_steps=k,
        wall_s=time.perf_counter() - wall0,
        reason=reason,
        declared_found_s=declared_t,
        final_bank=final_bank,
        counters=counters,
        declaration=declaration,
        path_length_m=path_m,
        decision_ms=tuple(decision_ms),
        first_landmark_s=first_landmark_t,
        error=error,
    )
