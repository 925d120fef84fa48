"""Assembly of one trial's stages: range calibration, frontend, estimator and policy.

Every path that runs the stages (simulated trials, hardware runs, replay, the NEES protocol
and scripts/calibrate_sim.py) builds them here, with :func:`build_pipeline`, so they run the
same configuration.
"""

from __future__ import annotations

import copy
import logging
import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from oio_slam.config import SENSORS
from oio_slam.errors import ConfigError

if TYPE_CHECKING:
    from oio_slam.config import TrialConfig, TrialSpec
    from oio_slam.control.policy_base import Policy, Workspace
    from oio_slam.estimation import EstimatorConfig
    from oio_slam.estimation.estimator_base import Estimator
    from oio_slam.frontend import Frontend, FrontendConfig
    from oio_slam.frontend.rssi import LogDistanceModel
    from oio_slam.kinematics import ArmModel
    from oio_slam.types import Observation, SensorKind, SensorSample

logger = logging.getLogger(__name__)

#: Policies that steer by an estimator's landmark bank (the others need no estimator).
ESTIMATOR_POLICIES = ("isam2", "ekf")

#: Estimator for init_max_sigma_m: loose, because the landmark covariances are honest.
INIT_MAX_SIGMA_M = 0.50


# ---- range calibration ----------------------------------------------------------------------
def range_calibration_name(
    kind: str, scenario: str | None = None, path: str | Path | None = None
) -> str | None:
    """Which range calibration a trial uses: ``path`` when given, else the packaged
    ``<scenario>_<kind>.toml`` when the scenario has its own, else ``<kind>.toml`` (None: none
    is packaged)."""
    if path is not None:
        return str(path)
    base = resources.files("oio_slam") / "data" / "calibration"
    name = Path(scenario).stem if scenario else "default"
    for fname in (f"{name}_{kind}.toml", f"{kind}.toml"):
        if (base / fname).is_file():
            return f"oio_slam/data/calibration/{fname}"
    return None


_CALIBRATED_WITH = re.compile(r"--sensor[ =](\w+)")


def range_calibration_sensor(path: str | Path) -> str | None:
    """The sensor kind a range calibration TOML was made for: its top-level ``sensor`` key,
    else the ``--sensor`` of the command in its first comment line (files written before the
    key existed); None when it says neither. ConfigError when it cannot be read or parsed."""
    import tomllib

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(
            f"range calibration {p}: cannot read it ({e.strerror}); give a calibration TOML "
            "written by `oio-slam calibrate`"
        ) from e
    try:
        kind = tomllib.loads(text).get("sensor")
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"range calibration {p} is not valid TOML: {e}") from e
    if kind is None:
        first = text.lstrip().splitlines()[0] if text.strip() else ""
        m = _CALIBRATED_WITH.search(first) if first.startswith("#") else None
        kind = m.group(1) if m else None
    if kind is not None and kind not in SENSORS:
        raise ConfigError(
            f"range calibration {p}: sensor {kind!r} is not one of {', '.join(SENSORS)}"
        )
    return kind


def check_range_calibration(path: str | Path, kind: str) -> None:
    """ConfigError (one line) when the calibration at path was made for another sensor kind."""
    made_for = range_calibration_sensor(path)
    if made_for is not None and made_for != kind:
        raise ConfigError(
            f"range calibration {path} is for the {made_for} sensor, but the trial uses {kind}: "
            f"give a {kind} calibration (or --sensor {made_for})"
        )
    if made_for is None:
        logger.info("range calibration %s does not say its sensor kind: used for %s", path, kind)


def load_calibration(
    kind: str, scenario: str | None = None, *, path: str | Path | None = None
) -> LogDistanceModel:
    """The range model (log-distance RSSI) for this sensor kind.

    path: a calibration TOML (``[log_distance_fit]``, as written by scripts/calibrate_sim.py
    or ``oio-slam calibrate``). Without it, the model calibrated on the simulator:
    oio_slam/data/calibration/<scenario>_<kind>.toml when the scenario has its own, else
    <kind>.toml. Raises ConfigError for a missing or malformed file.
    """
    from oio_slam.frontend.rssi import LogDistanceFit, LogDistanceModel

    if path is not None:
        check_range_calibration(path, kind)
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as e:
            raise ConfigError(
                f"range calibration {p}: cannot read it ({e.strerror}); give a "
                "calibration TOML written by `oio-slam calibrate`"
            ) from e
        try:
            return LogDistanceFit.from_toml(text).to_model()
        except ConfigError as e:
            raise ConfigError(f"range calibration {p}: {e}") from e
    name = range_calibration_name(kind, scenario)
    if name is not None:
        ref = resources.files("oio_slam") / "data" / "calibration" / Path(name).name
        return LogDistanceFit.from_toml(ref.read_text()).to_model()
    logger.warning("no calibration for %s: using the default range model", kind)
    return LogDistanceModel()


# ---- the trial configuration ---------------------------------------------------------------------
def check_stage_tables(cfg: TrialConfig, where: str) -> None:
    """Apply each override table to a default instance of its class: unknown keys and bad
    types fail here, before any trial starts."""
    from oio_slam.app.loop import LoopConfig
    from oio_slam.config import override
    from oio_slam.estimation import EstimatorConfig
    from oio_slam.frontend import FrontendConfig

    if cfg.frontend:
        override(FrontendConfig(), cfg.frontend, f"{where} [frontend]")
    if cfg.estimator:
        override(EstimatorConfig(), cfg.estimator, f"{where} [estimator]")
    if cfg.loop:
        in_trial = sorted(set(cfg.loop) & {"time_limit_s", "success_radius_m", "sensor_lag_steps"})
        if in_trial:
            raise ConfigError(f"{where} [loop]: set {', '.join(in_trial)} in [trial]")
        override(LoopConfig(), cfg.loop, f"{where} [loop]")
    if cfg.nose:
        from oio_slam.sim.sensors import NoseConfig

        override(NoseConfig(), cfg.nose, f"{where} [nose]")
    if cfg.policy:
        cls = policy_config_class(cfg.trial.algo)
        if cls is None:
            raise ConfigError(
                f"{where} [policy]: algo {cfg.trial.algo} has no policy config; remove the table"
            )
        override(cls(), cfg.policy, f"{where} [policy]")


def load_trial_config(path: str | Path | None = None, **overrides: Any) -> TrialConfig:
    """The trial configuration of a TOML file with command-line overrides
    (:func:`oio_slam.config.read_trial_config`), every table checked before any trial runs:
    what ``run``, ``replay`` and ``bench`` load with ``--config``."""
    from oio_slam.config import read_trial_config

    cfg = read_trial_config(path, **overrides)
    check_stage_tables(cfg, "command line" if path is None else str(path))
    return cfg


# ---- the arm -----------------------------------------------------------------------------------
def build_arm_model(config: TrialConfig) -> ArmModel:
    """The arm of a trial: the SO-101 (with the [arm] sensor mounts, if given), or the
    trial's URDF with the frames of its [arm] table."""
    from oio_slam.config import ArmConfig, load
    from oio_slam.kinematics import ArmModel, ToolConfig

    arm = load(ArmConfig, config.arm, "arm")
    arm.check_for(config.trial.urdf)
    tool = None if arm.ee_t_sensor_m is None else ToolConfig(ee_t_sensor_m=arm.ee_t_sensor_m)
    if config.trial.urdf is None:
        return ArmModel.default(tool=tool)
    import numpy as np

    try:
        return ArmModel(
            config.trial.urdf,
            ee_frame=arm.ee_frame,
            joint_names=arm.joint_names,
            locked_q=dict(arm.locked_q),
            tool=tool,
            facing_joint=arm.facing_joint,
            home_q_rad=None if arm.home_q_rad is None else np.asarray(arm.home_q_rad),
        )
    except ValueError as e:  # Pinocchio's own errors (e.g. a frame name used twice)
        raise ConfigError(f"--urdf {config.trial.urdf}: {e}") from e


# ---- the stages' configurations ---------------------------------------------------------------
def frontend_config(
    kind: str, scenario: str | None = None, *, range_model: LogDistanceModel | None = None
) -> FrontendConfig:
    """Simulation frontend: warm-up done (the paper starts after it), per-unit clean-air
    baseline from the first samples (the trial starts off-plume), calibrated range model
    (range_model, else :func:`load_calibration` for the kind and scenario)."""
    from oio_slam.frontend import FrontendConfig, MoxBaselineConfig

    model = range_model if range_model is not None else load_calibration(kind, scenario)
    return FrontendConfig.for_simulation(
        cast("SensorKind", kind),  # one of config.SENSORS, checked by TrialSpec
        mox_baseline=MoxBaselineConfig(mode="initial", n_samples=10),
        rssi=model,
    )


def estimator_config(arm_model: ArmModel, range_model: LogDistanceModel) -> EstimatorConfig:
    """The estimator for this arm and calibrated range model (the EstimatorConfig defaults
    are what a trial runs: dogleg, FK pose priors, a 0.5 m initialisation gate)."""
    from oio_slam.estimation import EstimatorConfig

    return EstimatorConfig(rssi=range_model, mounts=arm_model.ee_T_sensor)


def workspace_for(arm_model: ArmModel) -> Workspace:
    """The policies' workspace: azimuths inside the facing joint's range."""
    from oio_slam.control.policy_base import Workspace

    j = arm_model.facing_joint if arm_model.facing_joint is not None else 0
    # SO-101: the tool's azimuth is -shoulder_pan; keep the workspace inside the pan range
    lim = float(min(abs(arm_model.lower_rad[j]), abs(arm_model.upper_rad[j])))
    return Workspace(azimuth_min_rad=-lim, azimuth_max_rad=lim)


def policy_config_class(algo: str) -> type | None:
    """The config dataclass of a policy (None: rl, whose table is trained or loaded)."""
    if algo in ESTIMATOR_POLICIES:
        from oio_slam.control.active import ActiveConfig

        return ActiveConfig
    if algo == "sweep":
        from oio_slam.control.sweep import SweepConfig

        return SweepConfig
    if algo == "infotaxis":
        from oio_slam.control.infotaxis import InfotaxisConfig

        return InfotaxisConfig
    if algo == "gradient":
        from oio_slam.control.gradient import GradientConfig

        return GradientConfig
    if algo == "beliefmap":
        from oio_slam.control.beliefmap import BeliefMapConfig

        return BeliefMapConfig
    return None


def _apply(obj: Any, table: Mapping[str, Any] | None, where: str) -> Any:
    if not table:
        return obj
    from oio_slam.config import override

    return override(obj, table, where)


def make_policy(
    spec: TrialSpec,
    arm_model: ArmModel,
    range_model: LogDistanceModel,
    *,
    overrides: Mapping[str, Any] | None = None,
) -> Policy:
    """The policy of spec.algo, with the range model where it scores information (the seeker)
    and ``overrides`` (a [policy] table) applied to its config."""
    algo = spec.algo
    ws = workspace_for(arm_model)
    if algo in ESTIMATOR_POLICIES:
        from oio_slam.control.active import ActiveConfig, ActiveSeeker
        from oio_slam.control.reach import ReachMap

        radius = spec.success_radius_m if spec.success_radius_m is not None else 0.10
        cfg = ActiveConfig(success_radius_m=radius).for_model(range_model)
        reach = ReachMap(arm_model) if arm_model.facing_joint is not None else None
        return ActiveSeeker(algo, range_model, ws, _apply(cfg, overrides, "policy"), reach=reach)
    if algo == "sweep":
        from oio_slam.control.sweep import SweepConfig, SweepPolicy

        return SweepPolicy(_apply(SweepConfig(), overrides, "policy"), workspace=ws)
    if algo == "infotaxis":
        from oio_slam.control.infotaxis import (
            InfotaxisConfig,
            InfotaxisPolicy,
            load_encounter_model,
        )

        return InfotaxisPolicy(
            load_encounter_model(spec.sensor),
            _apply(InfotaxisConfig(), overrides, "policy"),
            workspace=ws,
        )
    if algo == "gradient":
        from oio_slam.control.gradient import GradientConfig, GradientPolicy

        return GradientPolicy(_apply(GradientConfig(), overrides, "policy"), workspace=ws)
    if algo == "beliefmap":
        from oio_slam.control.beliefmap import BeliefMapConfig, BeliefMapPolicy

        return BeliefMapPolicy(_apply(BeliefMapConfig(), overrides, "policy"), workspace=ws)
    if overrides:
        raise ConfigError(
            f"[policy] keys {sorted(overrides)}: --algo rl has no policy config "
            "(train the table with `oio-slam train`)"
        )
    from oio_slam.control.train import load_rl_policy

    if spec.rl_model is not None:
        return load_rl_policy(spec.rl_model, workspace=ws)
    return _trained_rl_policy(spec.scenario or "default", spec.sensor, ws)


_RL_CACHE: dict = {}

#: What training the RL table in memory takes on one core of a laptop [s] (1000 episodes of
#: 100 steps on 4 worlds), said before a run trains it.
RL_TRAIN_S = 5.0


def _trained_rl_policy(scenario: str, sensor: str, ws: Workspace) -> Policy:
    """Expected SARSA trained in memory on the scenario's plumes (training worlds are seeds
    100000+, away from the benchmark's trial seeds), once per process and scenario/sensor."""
    from oio_slam.app.train import scenario_plume_factory
    from oio_slam.control.train import train_policy
    from oio_slam.sim.scenario import load_scenario

    key = (scenario, sensor)
    if key not in _RL_CACHE:
        # sensor is one of config.SENSORS, checked by TrialSpec
        factory = scenario_plume_factory(
            load_scenario(scenario).with_sensor(cast("SensorKind", sensor))
        )
        logger.info(
            "--algo rl without --rl-model: training Expected SARSA on the %s scenario before the "
            "trial (about %.0f s; `oio-slam train` saves a table to reuse)",
            scenario,
            RL_TRAIN_S,
        )
        _RL_CACHE[key] = train_policy(plume_factory=factory, workspace=ws)
    return copy.deepcopy(_RL_CACHE[key])


# ---- the pipeline ------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Pipeline:
    """One trial's stages. observe(samples) is the frontend per sensing action: every sample
    of the action fed, then flushed, so each action's observations are complete."""

    frontend: Frontend
    estimator: Estimator | None
    policy: Policy | None
    range_model: LogDistanceModel
    range_calibration: str | None

    def observe(self, samples: list[SensorSample]) -> list[Observation]:
        """The observations of one sensing action's raw samples."""
        return self.frontend.feed_many(samples) + self.frontend.flush()


def build_pipeline(
    config: TrialConfig,
    arm_model: ArmModel,
    *,
    estimator: str | None = None,
    with_policy: bool = True,
    range_model: LogDistanceModel | None = None,
) -> Pipeline:
    """Frontend, estimator and policy of a trial.

    estimator: which estimator to build (isam2, batch, ekf); default the one the policy
    steers by (none for the policies without one). with_policy=False builds no policy
    (replay). range_model: use this model instead of the configured calibration (what
    scripts/calibrate_sim.py does: it fits the model). The config's [frontend], [estimator]
    and [policy] tables are applied over the configuration trials run.
    """
    from oio_slam.estimation import make_estimator
    from oio_slam.frontend import Frontend

    spec = config.trial
    if range_model is None:
        model = load_calibration(spec.sensor, spec.scenario, path=spec.range_calibration)
        calib = range_calibration_name(spec.sensor, spec.scenario, spec.range_calibration)
    else:
        model, calib = range_model, None
    fe_cfg = frontend_config(spec.sensor, spec.scenario, range_model=model)
    if spec.algo == "infotaxis":  # its hits are the bouts of the detector it was calibrated on
        from dataclasses import replace

        from oio_slam.control.infotaxis import BOUT_METHOD

        fe_cfg = replace(fe_cfg, bout_method=BOUT_METHOD)
    fe_cfg = _apply(fe_cfg, config.frontend, "frontend")
    if fe_cfg.rssi.has_drift:
        raise ConfigError(
            "[frontend.rssi] drift_per_m: the estimators and policies use the isotropic mean; "
            "the drift term is for the grid belief and scripts/ideal_posterior.py: remove it"
        )
    name = (
        estimator
        if estimator is not None
        else (spec.algo if spec.algo in ESTIMATOR_POLICIES else None)
    )
    if name is None and spec.task == "map":  # the mapping task is scored on a landmark bank
        name = "isam2"
    est = None
    if name is not None:
        est_cfg = _apply(estimator_config(arm_model, fe_cfg.rssi), config.estimator, "estimator")
        est = make_estimator(name, est_cfg)
    policy = None
    if with_policy:
        policy = make_policy(spec, arm_model, fe_cfg.rssi, overrides=config.policy)
        if spec.task == "map":
            from oio_slam.control.mapping import MapExplorer

            policy = MapExplorer(policy, workspace_for(arm_model))
    return Pipeline(Frontend(fe_cfg), est, policy, fe_cfg.rssi, calib)
