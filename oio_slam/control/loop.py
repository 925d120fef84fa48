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
from dataclasses import dataclass, field

import numpy as np

from oio_slam.control.policy_base import Command, Policy, PolicyInput
from oio_slam.devices import Arm, Clock, Nose
from oio_slam.errors import ConfigError, OioSlamError
from oio_slam.estimation.estimator_base import Estimator
from oio_slam.kinematics import ArmModel, JointTrajectory, MotionLimits
from oio_slam.types import JointState, LandmarkBank, Observation, SensorSample, Step

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, kw_only=True)
class LoopConfig:
    """time_limit_s / success_radius_m: the paper's 60 s and 10 cm. sensing_period_s: one
    sensing action (the paper: 1.0 s). score_dt_s: how finely success is checked between
    actions (simulation only). stall_s: a trial whose commanded target and arm both stay still
    this long, with no source found, ends as stalled."""

    time_limit_s: float = 60.0
    success_radius_m: float = 0.10
    sensing_period_s: float = 1.0
    score_dt_s: float = 0.05
    stall_s: float = 15.0
    sensor_lag_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("time_limit_s", "success_radius_m", "sensing_period_s", "score_dt_s", "stall_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"LoopConfig.{name} must be positive, got {v!r}")
        if self.score_dt_s > self.sensing_period_s:
            raise ConfigError("score_dt_s must not exceed sensing_period_s")
        if not (isinstance(self.sensor_lag_steps, int) and self.sensor_lag_steps >= 0):
            raise ConfigError(f"sensor_lag_steps must be an integer >= 0, got {self.sensor_lag_steps!r}")


@dataclass(frozen=True, slots=True)
class Truth:
    """Scoring-only ground truth: the target source and the true sensor positions now."""

    source_m: np.ndarray
    sensor_positions: Callable[[], np.ndarray]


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



class StepBuilder:
    """Turns encoder readings and observations into estimator Steps (used online and in replay).

    Sensor response lag: a MOX sensor (rise ~2 s, decay ~8 s) or an EC cell reports the air it
    sampled seconds ago; on a moving arm that shifts every range sphere back along the path,
    like an unmodelled camera-IMU time offset in VIO. With lag_steps = d, the observations of
    action k are attached to the fingertip pose of action k - d (the first d actions' to pose
    0); the pose chain and its odometry are unchanged, only delayed by d actions.
    """

    def __init__(self, arm_model: ArmModel, lag_steps: int = 0) -> None:
        self.arm_model = arm_model
        self.lag_steps = int(lag_steps)
        self._history: list[JointState] = []  # the last lag_steps + 2 readings
        self._n = 0  # readings seen
        self._pending: list[Observation] = []

    def add(self, js: JointState, obs: tuple[Observation, ...]) -> Step | None:
        """The Step for the estimator after one action's reading js and observations, or
        None while fewer than lag_steps + 1 readings have come (their observations wait)."""
        self._history.append(js)
        del self._history[: -(self.lag_steps + 2)]
        self._n += 1
        self._pending.extend(obs)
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


def oracle_time_s(arm_model: ArmModel, q_start: np.ndarray, source_m: np.ndarray, *,
                  limits: MotionLimits, success_radius_m: float, dt_s: float = 0.01,
                  time_limit_s: float = 600.0) -> float | None:
    """Time a controller that knows the source needs: IK for the sensor midpoint at the
    source, then one limit-respecting joint move, scored like a trial (first time a sensor is
    within success_radius_m). None when the IK target cannot be brought within the radius."""
    best = None
    for frame in ("nose", 0, 1):
        res = arm_model.ik(np.asarray(source_m, float), q_start, frame=frame)
        if best is None or res.error_m < best.error_m:
            best = res
    traj = JointTrajectory(limits, np.asarray(q_start, float), arm_model.lower_rad, arm_model.upper_rad)
    traj.set_target(best.q_rad)
    t = 0.0
    while t <= time_limit_s:
        if np.min(np.linalg.norm(arm_model.positions(traj.q)[1:] - source_m, axis=1)) <= success_radius_m:
            return t
        if traj.at_target:
            return None
        traj.step(dt_s)
        t += dt_s
    return None


def run_trial(*, arm: Arm, nose: Nose, clock: Clock, arm_model: ArmModel,
              observe: Callable[[list[SensorSample]], list[Observation]],
              policy: Policy, estimator: Estimator | None, config: LoopConfig,
              rng: np.random.Generator, truth: Truth | None = None,
              on_step: Callable[[StepRecord], None] | None = None,
              progress: Callable[[float], None] | None = None) -> TrialOutcome:
    """Run one trial. ``observe`` is the frontend (raw samples -> observations).

    Ends on success (truth known), on time-out, on a stall, or on an OioSlamError raised by
    a device, the world or an estimator (the reason names it; nothing recorded is lost:
    on_step has seen every completed step).
    """
    wall0 = time.perf_counter()
    period = config.sensing_period_s
    js = arm.read()
    policy.reset(arm_model.point(js.q_rad, -1), rng)
    success_t = None
    declared_t = None
    reason = "time limit reached"
    k = 0
    last_target = None
    last_ee = None
    still_since = clock.now()
    counters = {"ik_unreached": 0}
    steps = StepBuilder(arm_model, config.sensor_lag_steps)
    try:
        while True:
            t = clock.now()
            js = arm.read()
            samples = nose.read()
            obs = tuple(observe(samples))
            bank = None
            if estimator is not None:
                step = steps.add(js, obs)
                if step is not None:
                    estimator.add_step(step)
                bank = estimator.bank()
            positions = arm_model.positions(js.q_rad)
            cmd = policy.act(PolicyInput(k, t, positions[0], positions[1:], obs, bank))
            target = np.asarray(cmd.world_t_target, dtype=float)
            if target.shape != (3,) or not np.all(np.isfinite(target)):
                reason = f"policy {policy.name} returned a bad target {target!r}"
                break
            ik = arm_model.ik(target, js.q_rad, frame=cmd.frame)
            if not ik.reached:
                counters["ik_unreached"] += 1
            q_target = ik.q_rad
            arm.command(q_target)
            if cmd.done and declared_t is None:
                declared_t = t
            if on_step is not None:
                on_step(StepRecord(k, t, js, tuple(samples), obs, bank, cmd, q_target, ik.reached))
            # still = the target and the fingertip both moved less than 5 mm (encoder drift and
            # quantisation move the joint readings a little even when the arm is at rest)
            moving = last_target is None or np.linalg.norm(target - last_target) > 5e-3 or \
                np.linalg.norm(positions[0] - last_ee) > 5e-3
            if moving:
                still_since = t
            last_target, last_ee = target, positions[0]
            k += 1
            # advance to the next sensing action, scoring in between
            t_next = min(t + period, config.time_limit_s)
            tt = t
            while tt < t_next - 1e-12:
                tt = min(tt + config.score_dt_s, t_next)
                clock.sleep_until(tt)
                if truth is not None and success_t is None:
                    d = np.min(np.linalg.norm(truth.sensor_positions() - truth.source_m, axis=1))
                    if d <= config.success_radius_m:
                        success_t = tt
                        break
            if progress is not None:
                progress(clock.now())
            if success_t is not None:
                reason = "source reached"
                break
            if truth is None and declared_t is not None:
                reason = "policy declared the source found"
                break
            if clock.now() >= config.time_limit_s - 1e-12:
                break
            if clock.now() - still_since >= config.stall_s:
                reason = f"policy {policy.name} stalled for {config.stall_s:.0f} s"
                break
    except OioSlamError as e:
        reason = f"{type(e).__name__}: {e}"
        logger.error("trial ended early at step %d: %s", k, reason)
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
    )
