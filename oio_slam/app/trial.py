"""One simulated (or hardware) trial, assembled from the parts: the application layer behind
``oio-slam run`` and each cell of ``oio-slam bench``.

A trial = world (SimWorld, or serial devices) + the stages of :func:`build_pipeline`, run by
:func:`oio_slam.app.loop.run_trial`, scored against ground truth when there is some, and
summarised as a :class:`TrialSummary` (the trial summary JSON).

Success is scored on the **sensors** (the nearest one within success_radius_m of the target),
as in the paper ("moves the sensor within 10 centimeters"): in the paper the sensors *are*
the fingertip tool, and our fingertip frame sits 100 mm behind them, so scoring that frame
would demand the sensors overshoot the source. ``final_distance_m`` is measured the same way;
the fingertip-frame distance is reported beside it as ``final_fingertip_distance_m``.

``bank`` lists the final landmark bank with each landmark's P(target) from the estimated
strengths (:func:`oio_slam.estimation.target.target_probabilities`). The mapping task
(``task = "map"``) explores for the whole time limit; its final bank is the ``map``, scored
against every source of the world with OSPA (``ospa_m``, cut-off 0.2 m, order 2) and
``cardinality_error`` (landmarks minus sources). Both are None in the seek task.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from oio_slam.app.loop import (
    LoopConfig,
    StepRecord,
    TrialOutcome,
    Truth,
    nearest_sensor_reach_m,
    oracle_time_s,
    run_trial,
)
from oio_slam.app.pipeline import (
    ESTIMATOR_POLICIES,
    INIT_MAX_SIGMA_M,
    Pipeline,
    build_arm_model,
    build_pipeline,
    estimator_config,
    frontend_config,
    load_calibration,
    make_policy,
    range_calibration_name,
    workspace_for,
)
from oio_slam.config import ALGOS, SENSORS, TrialConfig, TrialSpec, override
from oio_slam.errors import ConfigError, PlumeError
from oio_slam.kinematics import ArmModel, MotionLimits

if TYPE_CHECKING:
    from oio_slam.devices import Arm
    from oio_slam.kinematics.safety import SafetyChecker
    from oio_slam.types import SensorKind

logger = logging.getLogger(__name__)

__all__ = [
    "ALGOS",
    "ESTIMATOR_POLICIES",
    "SENSORS",
    "INIT_MAX_SIGMA_M",
    "TrialConfig",
    "TrialSpec",
    "TrialSummary",
    "WALL_TIME_KEYS",
    "bank_json",
    "declaration_dict",
    "map_dict",
    "map_json",
    "estimator_config",
    "frontend_config",
    "load_range_model",
    "loop_config",
    "make_policy",
    "range_calibration_name",
    "run_sim_trial",
    "summary_dict",
    "trial_summary",
    "workspace_for",
]


def load_range_model(kind: str, scenario: str | None = None):
    """The packaged range model of a sensor kind and scenario (see load_calibration)."""
    return load_calibration(kind, scenario)


#: Summary keys measured in wall time: they differ between runs of the same seed.
WALL_TIME_KEYS = ("wall_s", "decision_ms_median", "decision_ms_p99")


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _vec(a: Any) -> list | None:
    if a is None:
        return None
    arr = np.asarray(a, dtype=float)
    return [[_num(x) for x in row] for row in arr] if arr.ndim == 2 else [_num(x) for x in arr]


def bank_json(bank, *, target_strength_db: float | None = None) -> list[dict]:
    """Each landmark of a bank, best first: position_m, covariance_m2, strength, its
    strength_sigma_db (the estimator's marginal; null where it gave none), p_target (P(this
    landmark is the target) from the estimated strengths and their sigmas, STRENGTH_SIGMA_DB
    where a sigma is missing; target_strength_db: the user's statement of the target's
    strength [dB]), rank, n_observations."""
    if bank is None:
        return []
    from oio_slam.estimation.target import STRENGTH_SIGMA_DB, target_probabilities

    sig = [
        s if math.isfinite(s) and s > 0.0 else STRENGTH_SIGMA_DB
        for s in (float(lm.strength_sigma_db) for lm in bank.landmarks)
    ]
    p = target_probabilities(
        [lm.source_strength for lm in bank.landmarks], sig, target_strength_db=target_strength_db
    )
    return [
        {
            "position_m": _vec(lm.position_m),
            "covariance_m2": _vec(lm.covariance_m2),
            "strength": _num(lm.source_strength),
            "strength_sigma_db": _num(lm.strength_sigma_db),
            "p_target": _num(p[i]),
            "rank": int(lm.rank),
            "n_observations": int(lm.n_observations),
        }
        for i, lm in enumerate(bank.landmarks)
    ]


def map_json(bank) -> list[dict]:
    """The mapping task's map: each landmark of the final bank, best first: position_m,
    covariance_m2, strength, rank."""
    if bank is None:
        return []
    return [
        {
            "position_m": _vec(lm.position_m),
            "covariance_m2": _vec(lm.covariance_m2),
            "strength": _num(lm.source_strength),
            "rank": int(lm.rank),
        }
        for lm in bank.landmarks
    ]


def map_dict(task: str, bank, sources_m: np.ndarray | None) -> dict:
    """The mapping task's keys: map, ospa_m and cardinality_error of the final bank against
    the world's sources (K, 3) [m] (None without ground truth); all None in the seek task."""
    if task != "map":
        return {"ospa_m": None, "cardinality_error": None, "map": None}
    from oio_slam.eval.ospa import ospa

    out: dict = {"ospa_m": None, "cardinality_error": None, "map": map_json(bank)}
    if sources_m is not None:
        est = [lm.position_m for lm in bank.landmarks] if bank is not None else []
        r = ospa(np.asarray(est, dtype=float).reshape(-1, 3), sources_m)
        out["ospa_m"] = _num(r.distance_m)
        out["cardinality_error"] = int(r.cardinality_error)
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class TrialSummary:
    """The trial summary JSON: every contract key always present (None where it does not
    apply), then diagnostics. SI units, seconds and metres. :meth:`to_dict` / :meth:`to_json`
    give the JSON object, keys in this order."""

    # -- the contract keys --
    algo: str
    sensor: str
    seed: int
    success: bool = False
    time_to_localize_s: float | None = None
    time_limit_s: float | None = None
    success_radius_m: float | None = None
    final_distance_m: float | None = None
    landmark_error_m: float | None = None
    landmark_sigma_m: float | None = None
    n_steps: int = 0
    wall_s: float = 0.0
    oracle_time_s: float | None = None
    # -- diagnostics: why it ended, when the policy declared, landmarks in the final bank --
    reason: str = ""
    declared_found_s: float | None = None
    n_landmarks: int = 0
    # -- the declared-trial contract keys --
    first_pass_s: float | None = None
    declared: bool = False
    declared_s: float | None = None
    declared_position_m: list | None = None
    declared_error_m: float | None = None
    declared_sigma_m: float | None = None
    declared_source_index: int | None = None
    declared_success: bool = False
    false_declaration: bool = False
    path_length_m: float | None = None
    decision_ms_median: float | None = None
    decision_ms_p99: float | None = None
    first_landmark_s: float | None = None
    bank: list = dataclasses.field(default_factory=list)
    # -- the mapping task's contract keys (None in the seek task) --
    ospa_m: float | None = None
    cardinality_error: int | None = None
    map: list | None = None
    task: str = "seek"
    # -- diagnostics of simulated trials (None on hardware without --source-at) --
    final_fingertip_distance_m: float | None = None
    min_sensor_distance_m: float | None = None
    frontend_dropped: int | None = None
    ik_unreached: int | None = None
    #: joint targets the safety checks refused (the arm held instead; None: checks disabled)
    safety_refusals: int | None = None
    source_m: list | None = None
    # -- contract: which range model the trial used (packaged name or path) --
    range_calibration: str | None = None

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """Every key of the JSON object, in order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def crashed(cls, algo: str, sensor: str, seed: int, reason: str) -> TrialSummary:
        """The row of a trial that could not run (reason says why)."""
        return cls(algo=algo, sensor=sensor, seed=seed, reason=reason)

    def to_dict(self) -> dict:
        """The JSON object (a plain dict)."""
        return {k: getattr(self, k) for k in self.keys()}

    def to_json(self, indent: int | None = 2) -> str:
        """The JSON text (NaN is not JSON: non-finite numbers are already None)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)


def declaration_dict(outcome: TrialOutcome, *, target_strength_db: float | None = None) -> dict:
    """The declared-trial keys of the trial summary; every key present, None where it does not
    apply (target_strength_db: see :func:`bank_json`)."""
    d = outcome.declaration
    ms = np.asarray(outcome.decision_ms, dtype=float)
    return {
        "first_pass_s": _num(outcome.time_to_localize_s),
        "declared": d is not None,
        "declared_s": None if d is None else _num(d.t_s),
        "declared_position_m": None if d is None else _vec(d.position_m),
        "declared_error_m": None if d is None else _num(d.error_m),
        "declared_sigma_m": None if d is None else _num(d.sigma_m),
        "declared_source_index": None if d is None else d.source_index,
        "declared_success": bool(d is not None and d.success),
        "false_declaration": bool(d is not None and d.success is False),
        "path_length_m": float(outcome.path_length_m),
        "decision_ms_median": float(np.median(ms)) if ms.size else None,
        "decision_ms_p99": float(np.percentile(ms, 99)) if ms.size else None,
        "first_landmark_s": _num(outcome.first_landmark_s),
        "bank": bank_json(outcome.final_bank, target_strength_db=target_strength_db),
    }


def trial_summary(
    spec: TrialSpec,
    outcome: TrialOutcome,
    *,
    time_limit_s: float,
    success_radius_m: float,
    oracle_s: float | None,
    extra: dict | None = None,
    sources_m: np.ndarray | None = None,
) -> TrialSummary:
    """The summary of a trial that ran (extra: diagnostics and range_calibration; sources_m:
    every true source (K, 3) [m], which the mapping task is scored against)."""
    return TrialSummary(
        algo=spec.algo,
        sensor=spec.sensor,
        seed=spec.seed,
        success=bool(outcome.success),
        time_to_localize_s=_num(outcome.time_to_localize_s),
        time_limit_s=float(time_limit_s),
        success_radius_m=float(success_radius_m),
        final_distance_m=_num(outcome.final_distance_m),
        landmark_error_m=_num(outcome.landmark_error_m),
        landmark_sigma_m=_num(outcome.landmark_sigma_m),
        n_steps=int(outcome.n_steps),
        wall_s=float(outcome.wall_s),
        oracle_time_s=_num(oracle_s),
        reason=outcome.reason,
        declared_found_s=_num(outcome.declared_found_s),
        n_landmarks=0 if outcome.final_bank is None else len(outcome.final_bank.landmarks),
        **declaration_dict(outcome, target_strength_db=spec.target_strength_db),
        **map_dict(spec.task, outcome.final_bank, sources_m),
        task=spec.task,
        **(extra or {}),
    )


def summary_dict(
    spec: TrialSpec,
    outcome: TrialOutcome,
    *,
    time_limit_s: float,
    success_radius_m: float,
    oracle_s: float | None,
    extra: dict | None = None,
    sources_m: np.ndarray | None = None,
) -> dict:
    """The trial summary JSON object (see :class:`TrialSummary`)."""
    return trial_summary(
        spec,
        outcome,
        time_limit_s=time_limit_s,
        success_radius_m=success_radius_m,
        oracle_s=oracle_s,
        extra=extra,
        sources_m=sources_m,
    ).to_dict()


def loop_config(scenario, **overrides) -> LoopConfig:
    """The closed loop of a simulated trial from the scenario's protocol and nose (overrides:
    any LoopConfig field, e.g. success_radius_m)."""
    proto = scenario.protocol
    kw = dict(
        time_limit_s=proto.time_limit_s,
        success_radius_m=proto.success_radius_m,
        sensing_period_s=scenario.nose.sensing_period_s,
        score_dt_s=max(proto.dt_s, min(0.05, scenario.nose.sensing_period_s)),
    )
    kw.update(overrides)
    return LoopConfig(**kw)


def _warn_if_unreachable(
    arm_model: ArmModel, q_start: np.ndarray, source_m: np.ndarray, success_radius_m: float
) -> None:
    """Log a warning when no sensor can come within the success radius of the source."""
    reach = nearest_sensor_reach_m(arm_model, q_start, source_m)
    if reach > success_radius_m:
        logger.warning(
            "the source at %s m is out of the sensors' reach: the nearest a sensor "
            "gets is %.3f m, beyond the success radius %.3f m (no trial can succeed)",
            np.round(np.asarray(source_m, dtype=float), 3).tolist(),
            reach,
            success_radius_m,
        )


def safety_checker(
    arm_model: ArmModel, config: TrialConfig, *, vials_m=None
) -> SafetyChecker | None:
    """The trial's [safety] checks for arm_model, or None when they are disabled. vials_m:
    (V, 3) vial tops [m] where [safety] declares none. Building loads the URDF's collision
    meshes, which takes seconds on a busy machine: a hardware run builds it before its trial
    clock starts."""
    safety = config.safety_config()
    if not safety.enabled:
        return None
    from oio_slam.kinematics.safety import SafetyChecker

    return SafetyChecker(arm_model, safety, vials_m=vials_m)


def guarded_arm(arm: Arm, checker: SafetyChecker | None) -> Arm:
    """arm behind checker (a GuardedArm), or arm itself when there is none."""
    if checker is None:
        return arm
    from oio_slam.kinematics.safety import GuardedArm

    return GuardedArm(arm, checker)


def safety_refusals(arm: Arm) -> int | None:
    """Targets the safety checks refused on arm (None: it was not guarded)."""
    return getattr(arm, "refusals", None)


def as_config(config: TrialConfig | TrialSpec) -> TrialConfig:
    """A TrialConfig (a bare TrialSpec gets no overrides)."""
    return config if isinstance(config, TrialConfig) else TrialConfig(trial=config)


def trial_scenario(spec: TrialSpec):
    """The scenario a simulated trial runs: the spec's (or the default), with its sensor kind
    and the spec's time limit and success radius."""
    from oio_slam.sim.scenario import load_scenario

    # spec.sensor is one of SENSORS, checked by TrialSpec
    scenario = load_scenario(spec.scenario or "default").with_sensor(
        cast("SensorKind", spec.sensor)
    )
    proto = scenario.protocol
    if spec.time_limit_s is not None:
        proto = replace(proto, time_limit_s=float(spec.time_limit_s))
    if spec.success_radius_m is not None:
        proto = replace(proto, success_radius_m=float(spec.success_radius_m))
    return replace(scenario, protocol=proto)


def check_pair_nose(config: TrialConfig, read_mode: str) -> None:
    """ConfigError when the trial's estimator takes the two sensors' simultaneous pair
    ([estimator.pair] mode = "pair") but the nose reads one sensor per action."""
    pair = config.estimator.get("pair", {})
    if isinstance(pair, Mapping) and pair.get("mode", "off") == "pair" and read_mode != "all":
        raise ConfigError(
            "[estimator.pair] mode = 'pair' takes both sensors' readings of an action at once; "
            f"the nose reads one sensor per action (read_mode {read_mode!r}): set [nose] "
            "read_mode = 'all', or [estimator.pair] mode = 'off'"
        )


def run_sim_trial(
    config: TrialConfig | TrialSpec,
    *,
    on_step: Callable[[StepRecord], None] | None = None,
    on_world: Callable[[object], None] | None = None,
    progress: Callable[[float], None] | None = None,
    on_pipeline: Callable[[Pipeline], None] | None = None,
) -> dict:
    """Run one simulated trial and return its summary (the JSON object)."""
    return sim_trial(
        config, on_step=on_step, on_world=on_world, progress=progress, on_pipeline=on_pipeline
    ).to_dict()


def sim_trial(
    config: TrialConfig | TrialSpec,
    *,
    on_step: Callable[[StepRecord], None] | None = None,
    on_world: Callable[[object], None] | None = None,
    progress: Callable[[float], None] | None = None,
    on_pipeline: Callable[[Pipeline], None] | None = None,
    arm_model: ArmModel | None = None,
) -> TrialSummary:
    """Run one simulated trial: world, pipeline, loop, oracle, summary. arm_model: the
    trial's arm when the caller built it already (see build_arm_model)."""
    from oio_slam.sim.world import SimWorld

    config = as_config(config)
    spec = config.trial
    scenario = trial_scenario(spec)
    if config.nose:  # the trial file's [nose] fields over the scenario's
        scenario = replace(scenario, nose=override(scenario.nose, config.nose, "nose"))
    check_pair_nose(config, scenario.nose.read_mode)
    arm_model = arm_model if arm_model is not None else build_arm_model(config)
    world = SimWorld(scenario, spec.seed, plume=spec.plume, arm_model=arm_model)
    try:
        if on_world is not None:
            on_world(world)
        pipe = build_pipeline(config, arm_model)
        assert pipe.policy is not None  # built unless with_policy=False
        if on_pipeline is not None:
            on_pipeline(pipe)
        loop_cfg = loop_config(scenario, sensor_lag_steps=spec.sensor_lag_steps)
        if config.loop:
            loop_cfg = override(loop_cfg, config.loop, "loop")
        truth = Truth(
            world.truth.target_m, lambda: world.true_positions()[1:], world.truth.sources_m
        )
        q_start = world.arm.read().q_rad
        oracle = oracle_time_s(
            arm_model,
            q_start,
            world.truth.target_m,
            limits=MotionLimits(),
            success_radius_m=loop_cfg.success_radius_m,
            time_limit_s=loop_cfg.time_limit_s,
        )
        _warn_if_unreachable(arm_model, q_start, world.truth.target_m, loop_cfg.success_radius_m)
        rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 7]))
        vials = world.truth.sources_m if config.safety_config().vials_at_sources else None
        arm = guarded_arm(world.arm, safety_checker(arm_model, config, vials_m=vials))
        outcome = run_trial(
            arm=arm,
            nose=world.nose,
            clock=world.clock,
            arm_model=arm_model,
            observe=pipe.observe,
            policy=pipe.policy,
            estimator=pipe.estimator,
            config=loop_cfg,
            rng=rng,
            truth=truth,
            on_step=on_step,
            progress=progress,
        )
    finally:
        world.close()
    if isinstance(outcome.error, PlumeError):
        # the world failed, not the method: an error, whether at pre-roll or mid-trial
        raise outcome.error
    extra = {
        "final_fingertip_distance_m": float(
            np.linalg.norm(world.true_positions()[0] - world.truth.target_m)
        ),
        "min_sensor_distance_m": float(world.min_sensor_distance_m),
        "frontend_dropped": int(pipe.frontend.stats.dropped),
        "ik_unreached": int(outcome.counters.get("ik_unreached", 0)),
        "safety_refusals": safety_refusals(arm),
        "source_m": [float(x) for x in world.truth.target_m],
        "range_calibration": pipe.range_calibration,
    }
    return trial_summary(
        spec,
        outcome,
        time_limit_s=loop_cfg.time_limit_s,
        success_radius_m=loop_cfg.success_radius_m,
        oracle_s=oracle,
        extra=extra,
        sources_m=world.truth.sources_m,
    )
