"""One simulated (or hardware) trial, assembled from the parts: the application layer behind
``oio-slam run`` and each cell of ``oio-slam bench``.

A trial = world (SimWorld, or serial devices) + frontend + estimator (isam2/ekf only) +
policy, run by :func:`oio_slam.control.loop.run_trial`, scored against ground truth when
there is some, and summarised with the keys of ARCHITECTURE.md section 3 [contract].

Success is scored on the **sensors** (the nearest one within success_radius_m of the target),
as in the paper ("moves the sensor within 10 centimeters") and issue 3; the contract's
wording says "fingertip": in the paper the sensors *are* the fingertip tool, and our
fingertip frame sits 100 mm behind them, so scoring that frame would demand the sensors
overshoot the source. ``final_distance_m`` is measured the same way; the fingertip-frame
distance is reported beside it as ``final_fingertip_distance_m``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from oio_slam.control.loop import LoopConfig, StepRecord, Truth, TrialOutcome, oracle_time_s, run_trial
from oio_slam.control.policy_base import Policy, Workspace
from oio_slam.errors import ConfigError
from oio_slam.estimation import EstimatorConfig, make_estimator
from oio_slam.frontend import Frontend, FrontendConfig, MoxBaselineConfig
from oio_slam.frontend.rssi import LogDistanceModel
from oio_slam.kinematics import ArmModel, MotionLimits

logger = logging.getLogger(__name__)

ESTIMATOR_POLICIES = ("isam2", "ekf")
ALGOS = ("isam2", "ekf", "sweep", "gradient", "beliefmap", "rl", "infotaxis")


@dataclass(frozen=True, slots=True, kw_only=True)
class TrialSpec:
    """What one trial runs: policy, sensor kind, seed, world (scenario / external plume).
    time_limit_s / success_radius_m override the scenario's protocol (the paper: 60 s, 10 cm);
    a tiny radius makes a trial run its full time (what scripts/nees_sim.py does)."""

    algo: str = "isam2"
    sensor: str = "mox"
    seed: int = 0
    scenario: str | None = None
    plume: str | None = None
    rl_model: str | None = None
    time_limit_s: float | None = None
    sensor_lag_steps: int = 0
    success_radius_m: float | None = None

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ConfigError(f"unknown algo {self.algo!r}; choose one of {', '.join(ALGOS)}")
        if self.sensor not in ("mox", "ec"):
            raise ConfigError(f"unknown sensor {self.sensor!r}; choose mox or ec")
        if not (isinstance(self.sensor_lag_steps, int) and self.sensor_lag_steps >= 0):
            raise ConfigError(f"sensor_lag_steps must be an integer >= 0, got {self.sensor_lag_steps!r}")
        for name in ("time_limit_s", "success_radius_m"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}")


def range_calibration_name(kind: str, scenario: str | None = None) -> str | None:
    """Which packaged range calibration a simulated trial uses: ``<scenario>_<kind>.toml``
    when the scenario has its own, else ``<kind>.toml`` (None: none is packaged)."""
    base = resources.files("oio_slam") / "data" / "calibration"
    name = Path(scenario).stem if scenario else "default"
    for fname in (f"{name}_{kind}.toml", f"{kind}.toml"):
        if (base / fname).is_file():
            return f"oio_slam/data/calibration/{fname}"
    return None


def load_range_model(kind: str, scenario: str | None = None) -> LogDistanceModel:
    """The log-distance model calibrated on the simulator for this sensor kind, as a user
    calibrates in their own room: oio_slam/data/calibration/<scenario>_<kind>.toml when the
    scenario has its own, else <kind>.toml (the default scenario); written by
    scripts/calibrate_sim.py."""
    from oio_slam.frontend.rssi import LogDistanceFit

    name = range_calibration_name(kind, scenario)
    if name is not None:
        ref = resources.files("oio_slam") / "data" / "calibration" / Path(name).name
        return LogDistanceFit.from_toml(ref.read_text()).to_model()
    logger.warning("no calibration for %s: using the default range model", kind)
    return LogDistanceModel()


def frontend_config(kind: str, scenario: str | None = None) -> FrontendConfig:
    """Simulation frontend: warm-up done (the paper starts after it), per-unit clean-air
    baseline from the first samples (the trial starts off-plume), calibrated range model."""
    return FrontendConfig.for_simulation(kind, mox_baseline=MoxBaselineConfig(mode="initial", n_samples=10),
                                         rssi=load_range_model(kind, scenario))


INIT_MAX_SIGMA_M = 0.50


def estimator_config(arm_model: ArmModel, range_model: LogDistanceModel) -> EstimatorConfig:
    """The estimator for this arm and range model. The SO-101's encoders are absolute, so FK of
    each reading is also a pose prior; its sigmas cover the encoder bias after a 60 s trial
    (base 1.1 deg at the paper's drift: about 7 mm at 0.35 m), with margin. The readings'
    calibrated correlation time, near-field radius and detection level go with the range model:
    landmark covariances count correlated readings once, readings on the source carry bounded
    information, and non-detections are one-sided (see EstimatorConfig). The init gate is
    loose (0.5 m) because those covariances are honest; the seeker approaches only below its
    own approach_sigma_m. iSAM2 steps with dogleg (see EstimatorConfig.optimizer)."""
    return EstimatorConfig(ee_T_sensor=arm_model.ee_T_sensor, path_loss_n=range_model.n,
                           rssi_sigma_db=range_model.sigma_db,
                           rssi_correlation_readings=range_model.correlation_readings,
                           init_max_sigma_m=INIT_MAX_SIGMA_M, near_field_m=range_model.near_field_m,
                           rssi_censor_db=range_model.censor_db, optimizer="dogleg",
                           fk_prior_trans_sigma_m=0.01, fk_prior_rot_sigma_rad=0.02)


def workspace_for(arm_model: ArmModel) -> Workspace:
    j = arm_model.facing_joint if arm_model.facing_joint is not None else 0
    # SO-101: the tool's azimuth is -shoulder_pan; keep the workspace inside the pan range
    lim = float(min(abs(arm_model.lower_rad[j]), abs(arm_model.upper_rad[j])))
    return Workspace(azimuth_min_rad=-lim, azimuth_max_rad=lim)


def make_policy(spec: TrialSpec, arm_model: ArmModel, range_model: LogDistanceModel) -> Policy:
    ws = workspace_for(arm_model)
    if spec.algo in ESTIMATOR_POLICIES:
        from oio_slam.control.seeker import LandmarkSeeker, SeekerConfig

        return LandmarkSeeker(spec.algo, SeekerConfig(path_loss_n=range_model.n, rssi_sigma_db=range_model.sigma_db), ws)
    if spec.algo == "sweep":
        from oio_slam.control.sweep import SweepPolicy

        return SweepPolicy(workspace=ws)
    if spec.algo == "gradient":
        from oio_slam.control.gradient import GradientPolicy

        return GradientPolicy(workspace=ws)
    if spec.algo == "beliefmap":
        from oio_slam.control.beliefmap import BeliefMapPolicy

        return BeliefMapPolicy(workspace=ws)
    if spec.algo == "infotaxis":
        from oio_slam.control.infotaxis import InfotaxisPolicy, load_encounter_model

        return InfotaxisPolicy(load_encounter_model(spec.sensor), workspace=ws)
    from oio_slam.control.train import load_rl_policy

    if spec.rl_model is not None:
        return load_rl_policy(spec.rl_model, workspace=ws)
    return _trained_rl_policy(spec.scenario or "default", spec.sensor, ws)


_RL_CACHE: dict = {}


def _trained_rl_policy(scenario: str, sensor: str, ws: Workspace) -> Policy:
    """Expected SARSA trained in memory on the scenario's plumes (training worlds are seeds
    100000+, away from the benchmark's trial seeds), once per process and scenario/sensor."""
    import copy

    from oio_slam.control.train import scenario_plume_factory, train_policy
    from oio_slam.sim.scenario import load_scenario

    key = (scenario, sensor)
    if key not in _RL_CACHE:
        factory = scenario_plume_factory(load_scenario(scenario).with_sensor(sensor))
        _RL_CACHE[key] = train_policy(plume_factory=factory, workspace=ws)
    return copy.deepcopy(_RL_CACHE[key])


def _num(x):
    return None if x is None or not math.isfinite(x) else float(x)


def _vec(a) -> list | None:
    if a is None:
        return None
    arr = np.asarray(a, dtype=float)
    return [[_num(x) for x in row] for row in arr] if arr.ndim == 2 else [_num(x) for x in arr]


def bank_json(bank) -> list[dict]:
    """Each landmark of a bank, best first: position_m, covariance_m2, strength, p_target
    (None: the bank does not rank by target probability), rank."""
    if bank is None:
        return []
    return [{"position_m": _vec(lm.position_m), "covariance_m2": _vec(lm.covariance_m2),
             "strength": _num(lm.source_strength), "p_target": None, "rank": int(lm.rank),
             "n_observations": int(lm.n_observations)} for lm in bank.landmarks]


def declaration_dict(outcome: TrialOutcome) -> dict:
    """The declared-trial keys of the trial summary; every key present, None where it does not
    apply."""
    d = outcome.declaration
    ms = np.asarray(outcome.decision_ms, dtype=float)
    out = {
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
        "bank": bank_json(outcome.final_bank),
    }
    return out


def summary_dict(spec: TrialSpec, outcome: TrialOutcome, *, time_limit_s: float, success_radius_m: float,
                 oracle_s: float | None, extra: dict | None = None) -> dict:
    """The trial summary JSON [contract: ARCHITECTURE.md section 3], plus diagnostics."""
    num = _num

    out = {
        "algo": spec.algo, "sensor": spec.sensor, "seed": spec.seed,
        "success": bool(outcome.success),
        "time_to_localize_s": num(outcome.time_to_localize_s),
        "time_limit_s": float(time_limit_s), "success_radius_m": float(success_radius_m),
        "final_distance_m": num(outcome.final_distance_m),
        "landmark_error_m": num(outcome.landmark_error_m),
        "landmark_sigma_m": num(outcome.landmark_sigma_m),
        "n_steps": int(outcome.n_steps), "wall_s": float(outcome.wall_s),
        "oracle_time_s": num(oracle_s),
        "reason": outcome.reason,
        "declared_found_s": num(outcome.declared_found_s),
        "n_landmarks": 0 if outcome.final_bank is None else len(outcome.final_bank.landmarks),
    }
    out.update(declaration_dict(outcome))
    out.update(extra or {})
    return out


def loop_config(scenario, **overrides) -> LoopConfig:
    """The closed loop of a simulated trial from the scenario's protocol and nose (overrides:
    any LoopConfig field, e.g. success_radius_m)."""
    proto = scenario.protocol
    kw = dict(time_limit_s=proto.time_limit_s, success_radius_m=proto.success_radius_m,
              sensing_period_s=scenario.nose.sensing_period_s,
              score_dt_s=max(proto.dt_s, min(0.05, scenario.nose.sensing_period_s)))
    kw.update(overrides)
    return LoopConfig(**kw)


def run_sim_trial(spec: TrialSpec, *, on_step: Callable[[StepRecord], None] | None = None,
                  on_world: Callable[[object], None] | None = None,
                  progress: Callable[[float], None] | None = None) -> dict:
    """Run one simulated trial and return its summary dict."""
    from oio_slam.sim.scenario import load_scenario
    from oio_slam.sim.world import SimWorld

    scenario = load_scenario(spec.scenario or "default").with_sensor(spec.sensor)
    if spec.time_limit_s is not None:
        scenario = replace(scenario, protocol=replace(scenario.protocol, time_limit_s=float(spec.time_limit_s)))
    if spec.success_radius_m is not None:
        scenario = replace(scenario, protocol=replace(scenario.protocol, success_radius_m=float(spec.success_radius_m)))
    arm_model = ArmModel.default()
    world = SimWorld(scenario, spec.seed, plume=spec.plume, arm_model=arm_model)
    if on_world is not None:
        on_world(world)
    fe_cfg = frontend_config(spec.sensor, spec.scenario)
    if spec.algo == "infotaxis":  # its hits are the Schmuker detector's bouts
        from oio_slam.control.infotaxis import BOUT_METHOD

        fe_cfg = replace(fe_cfg, bout_method=BOUT_METHOD)
    frontend = Frontend(fe_cfg)
    estimator = (make_estimator(spec.algo, estimator_config(arm_model, fe_cfg.rssi))
                 if spec.algo in ESTIMATOR_POLICIES else None)
    policy = make_policy(spec, arm_model, fe_cfg.rssi)
    proto = scenario.protocol
    loop_cfg = loop_config(scenario, sensor_lag_steps=spec.sensor_lag_steps)

    def observe(samples):
        return frontend.feed_many(samples) + frontend.flush()

    truth = Truth(world.truth.target_m, lambda: world.true_positions()[1:], world.truth.sources_m)
    q_start = world.arm.read().q_rad
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 7]))
    try:
        outcome = run_trial(arm=world.arm, nose=world.nose, clock=world.clock, arm_model=arm_model,
                            observe=observe, policy=policy, estimator=estimator, config=loop_cfg, rng=rng,
                            truth=truth, on_step=on_step, progress=progress)
    finally:
        world.close()
    oracle = oracle_time_s(arm_model, q_start, world.truth.target_m, limits=MotionLimits(),
                           success_radius_m=proto.success_radius_m, time_limit_s=proto.time_limit_s)
    extra = {
        "final_fingertip_distance_m": float(np.linalg.norm(world.true_positions()[0] - world.truth.target_m)),
        "min_sensor_distance_m": float(world.min_sensor_distance_m),
        "frontend_dropped": int(frontend.stats.dropped),
        "ik_unreached": int(outcome.counters.get("ik_unreached", 0)),
        "source_m": [float(x) for x in world.truth.target_m],
        "range_calibration": range_calibration_name(spec.sensor, spec.scenario),
    }
    return summary_dict(spec, outcome, time_limit_s=proto.time_limit_s, success_radius_m=proto.success_radius_m,
                        oracle_s=oracle, extra=extra)
