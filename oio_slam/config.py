"""Configuration: one loader from TOML tables to frozen dataclasses, shared validators, and the
trial configuration (``oio-slam run --config trial.toml``; commands load it with
:func:`oio_slam.app.pipeline.load_trial_config`).

:func:`load` builds a (nested) frozen dataclass from a table; :func:`override` applies a table
over an existing one (the configuration a trial runs is composed from the scenario and the
range calibration, so a trial file changes fields of that, not of the dataclass defaults).
A bad key or value is a :class:`~oio_slam.errors.ConfigError` naming the key, the file and what
is allowed. The validators (:func:`positive`, :func:`nonneg`, :func:`finite`,
:func:`in_range`, :func:`one_of`) raise the same error, for ``__post_init__`` methods.

This module imports nothing heavy: the CLI loads trial files before any stage is imported.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeGuard

from oio_slam.errors import ConfigError

__all__ = [
    "ALGOS",
    "SENSORS",
    "TASKS",
    "ArmConfig",
    "SafetyConfig",
    "TrialConfig",
    "TrialSpec",
    "apply_overrides",
    "finite",
    "in_range",
    "load",
    "read_trial_config",
    "nonneg",
    "one_of",
    "override",
    "positive",
    "read_toml",
]

#: Policies `oio-slam run --algo` accepts, and sensor kinds.
ALGOS = ("isam2", "ekf", "sweep", "gradient", "beliefmap", "rl", "infotaxis")
SENSORS = ("mox", "ec")
#: What a trial is for: seek (find the target and declare it) or map (map every source in
#: the time budget, scored with OSPA).
TASKS = ("seek", "map")


# ---- validators ------------------------------------------------------------------------------
def _is_number(v: object) -> TypeGuard[int | float]:
    return isinstance(v, int | float) and not isinstance(v, bool)


def finite(name: str, value: object) -> float:
    """value as a float; ConfigError naming ``name`` unless it is a finite number."""
    if not (_is_number(value) and math.isfinite(value)):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def positive(name: str, value: object) -> float:
    """value as a float; ConfigError unless it is finite and > 0."""
    if not (_is_number(value) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def nonneg(name: str, value: object) -> float:
    """value as a float; ConfigError unless it is finite and >= 0."""
    if not (_is_number(value) and math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name} must be a number >= 0, got {value!r}")
    return float(value)


def in_range(name: str, value: object, lo: float, hi: float) -> float:
    """value as a float; ConfigError unless lo <= value <= hi."""
    if not (_is_number(value) and lo <= value <= hi):
        raise ConfigError(f"{name} must be within [{lo:g}, {hi:g}], got {value!r}")
    return float(value)


def one_of(name: str, value: object, choices: Iterable[object]) -> object:
    """value; ConfigError listing the choices unless it is one of them."""
    allowed = tuple(choices)
    if value not in allowed:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return value


# ---- the loader ------------------------------------------------------------------------------
def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except (NameError, TypeError):  # annotations naming TYPE_CHECKING-only types
        return {f.name: Any for f in dataclasses.fields(cls)}


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _type_name(hint: Any) -> str:
    if typing.get_origin(hint) is typing.Literal:
        return "one of " + ", ".join(map(repr, typing.get_args(hint)))
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _convert(hint: Any, value: Any, where: str, default: Any = dataclasses.MISSING) -> Any:
    """value (from TOML) as the type ``hint`` says; ConfigError naming where."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any or hint is object:
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            return override(default, value, where)
        if isinstance(default, tuple) and isinstance(value, list):
            return tuple(value)
        if isinstance(default, float) and _is_number(value):
            return float(value)
        return value
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        errors = []
        for a in options:
            try:
                return _convert(a, value, where, default)
            except ConfigError as e:
                errors.append(e)
        if len(options) == 1:
            raise errors[0]
        raise ConfigError(
            f"{where} must be {' or '.join(_type_name(a) for a in options)}, got {value!r}"
        )
    if origin is typing.Literal:
        return one_of(where, value, args)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where} must be a table, got {value!r}")
        if dataclasses.is_dataclass(default):
            return override(default, value, where)
        return load(hint, value, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if args:
            if len(value) != len(args):
                raise ConfigError(f"{where} must be an array of {len(args)}, got {value!r}")
            return tuple(
                _convert(a, v, f"{where}[{i}]")
                for i, (a, v) in enumerate(zip(args, value, strict=True))
            )
        return tuple(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is int:
        if not (isinstance(value, int) and not isinstance(value, bool)):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is float:
        if not _is_number(value):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    if hint is Path:
        if not isinstance(value, str | Path):
            raise ConfigError(f"{where} must be a path (string), got {value!r}")
        return Path(value)
    return value  # a type TOML cannot spell (arrays, poses): the dataclass validates it


def _kwargs(cls: type, table: Mapping[str, Any], where: str, base: Any) -> dict[str, Any]:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where} must be a table, got {table!r}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {unknown}; allowed: {', '.join(sorted(fields))}"
        )
    hints = _hints(cls)
    out = {}
    for name, value in table.items():
        current = getattr(base, name) if base is not None else _default(fields[name])
        out[name] = _convert(hints.get(name, Any), value, f"{where}.{name}", current)
    return out


def _construct(where: str, make: typing.Callable[[], Any]) -> Any:
    try:
        return make()
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from e
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from e


def load(cls: type, table: Mapping[str, Any], where: str) -> Any:
    """The frozen dataclass ``cls`` from a TOML table (nested tables for dataclass fields).

    where names the source in errors, e.g. ``"trial.toml [loop]"``. Raises ConfigError for an
    unknown key (listing the allowed ones), a value of the wrong type (naming the type) and
    whatever the dataclass's own validation rejects.
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"load needs a dataclass, got {cls!r}")
    kwargs = _kwargs(cls, table, where, None)
    return _construct(where, lambda: cls(**kwargs))


def override(obj: Any, table: Mapping[str, Any], where: str) -> Any:
    """obj (a dataclass instance) with the fields table names replaced, nested tables applied
    to nested dataclass fields. Same errors as :func:`load`."""
    kwargs = _kwargs(type(obj), table, where, obj)
    return _construct(where, lambda: dataclasses.replace(obj, **kwargs))


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; ConfigError naming the file when it is missing or malformed."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"config {p}: cannot read it ({e.strerror})") from e
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config {p} is not valid TOML: {e}") from e


# ---- the trial ---------------------------------------------------------------------------------
def _check_path(name: str, value: str | None) -> None:
    if value is not None and not (isinstance(value, str) and value):
        raise ConfigError(f"{name} must be a non-empty string, got {value!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class TrialSpec:
    """What one trial runs: policy, sensor kind, seed, world (scenario / external plume).

    time_limit_s / success_radius_m override the scenario's protocol (the paper: 60 s, 10 cm);
    a tiny radius makes a trial run its full time (what scripts/nees_sim.py does).
    """

    #: policy: isam2, ekf (landmark seekers), gradient, beliefmap, rl
    algo: str = "isam2"
    #: sensor kind on the fingertip: mox or ec
    sensor: str = "mox"
    #: seeds the world and the policy; a seed reproduces a trial bit for bit
    seed: int = 0
    #: built-in scenario name or scenario TOML path (None: the default scenario)
    scenario: str | None = None
    #: external plume "module:factory" (factory(seed) -> plume model)
    plume: str | None = None
    #: trained RL table (.npz) for algo rl (None: trained in memory first)
    rl_model: str | None = None
    #: time limit [s] (None: the scenario's)
    time_limit_s: float | None = None
    #: attach each action's readings to the pose this many actions earlier (sensor lag)
    sensor_lag_steps: int = 0
    #: success radius [m] (None: the scenario's)
    success_radius_m: float | None = None
    #: range-model calibration TOML (None: the packaged calibration of the scenario)
    range_calibration: str | None = None
    #: true source position (3,) [m], to score a hardware trial (simulation knows it)
    source_at: tuple[float, float, float] | None = None
    #: arm URDF (None: the SO-101 of example-robot-data); its frames are set in [arm]
    urdf: str | None = None
    #: seek: find the target and declare it; map: explore the whole time limit and score
    #: the final landmark bank against every source (OSPA)
    task: str = "seek"
    #: the user's statement of the target's source strength (the range model's A) [dB]:
    #: the bank's p_target then favours landmarks near it (None: the strongest is the target)
    target_strength_db: float | None = None

    def __post_init__(self) -> None:
        one_of("algo", self.algo, ALGOS)
        one_of("sensor", self.sensor, SENSORS)
        one_of("task", self.task, TASKS)
        if self.target_strength_db is not None:
            finite("target_strength_db", self.target_strength_db)
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0):
            raise ConfigError(f"seed must be an integer >= 0, got {self.seed!r}")
        if not (isinstance(self.sensor_lag_steps, int) and self.sensor_lag_steps >= 0):
            raise ConfigError(
                f"sensor_lag_steps must be an integer >= 0, got {self.sensor_lag_steps!r}"
            )
        for name in ("time_limit_s", "success_radius_m"):
            v = getattr(self, name)
            if v is not None:
                positive(f"{name}", v)
        for name in ("scenario", "plume", "rl_model", "range_calibration", "urdf"):
            _check_path(name, getattr(self, name))
        if self.source_at is not None:
            if len(self.source_at) != 3:
                raise ConfigError(f"source_at must be 3 numbers X,Y,Z [m], got {self.source_at!r}")
            for i, v in enumerate(self.source_at):
                finite(f"source_at[{i}]", v)


@dataclass(frozen=True, slots=True, kw_only=True)
class ArmConfig:
    """The [arm] table: the arm of --urdf and the sensor mounts of the fingertip tool.

    Without a URDF the arm is the SO-101 and only ee_t_sensor_m may be set.
    """

    #: fingertip frame of the URDF (required with a URDF)
    ee_frame: str | None = None
    #: actuated joints, base to tip (None: every 1-DoF joint not in locked_q)
    joint_names: tuple[str, ...] | None = None
    #: joints held fixed [rad], e.g. a gripper
    locked_q: dict[str, float] = field(default_factory=dict)
    #: the joint that turns the arm about the vertical (the policies' azimuth; None: the first)
    facing_joint: str | None = None
    #: one (x, y, z) offset per odour sensor in the fingertip frame [m] (None: the tool's)
    ee_t_sensor_m: tuple[tuple[float, float, float], ...] | None = None
    #: joint angles the simulated arm starts from, before the scenario's start pan [rad]
    home_q_rad: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.locked_q, Mapping):
            raise ConfigError(f"locked_q must be a table of joint = angle, got {self.locked_q!r}")
        for name, v in self.locked_q.items():
            finite(f"locked_q.{name}", v)

    def check_for(self, urdf: str | None) -> None:
        """ConfigError when a field needs a URDF that is not given, or the other way round."""
        if urdf is None:
            given = [
                n
                for n in ("ee_frame", "joint_names", "facing_joint", "home_q_rad")
                if getattr(self, n) is not None
            ] + (["locked_q"] if self.locked_q else [])
            if given:
                raise ConfigError(
                    f"[arm] {', '.join(given)} need a URDF (--urdf or [trial] urdf); "
                    "the SO-101's are built in"
                )
        elif self.ee_frame is None:
            raise ConfigError("--urdf needs [arm] ee_frame: the fingertip frame of the URDF")


def _point(name: str, value: object) -> tuple[float, float, float]:
    if not (isinstance(value, list | tuple) and len(value) == 3):
        raise ConfigError(f"{name} must be 3 numbers x, y, z [m], got {value!r}")
    return (
        finite(f"{name}[0]", value[0]),
        finite(f"{name}[1]", value[1]),
        finite(f"{name}[2]", value[2]),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class SafetyConfig:
    """The [safety] table: what every commanded joint target is checked against before the arm
    is sent it (simulator and hardware alike; see oio_slam.kinematics.safety).

    A target that fails a check is refused: the arm holds where it is, the refusal is counted
    (the summary's ``safety_refusals``) and logged. The world frame is the arm's base frame,
    z up [m].
    """

    #: check targets at all (false: every target is sent as it is)
    enabled: bool = True
    #: the box every joint origin, the fingertip and each sensor must stay in, min corner [m]
    workspace_min_m: tuple[float, float, float] = (-0.55, -0.55, -0.05)
    #: the box's max corner [m]
    workspace_max_m: tuple[float, float, float] = (0.55, 0.55, 0.65)
    #: check the table: no moving link nor sensor board below its top
    table: bool = True
    #: height of the table top the arm stands on [m]
    table_z_m: float = 0.0
    #: how far above the table every moving link and the sensor boards must stay [m]
    table_margin_m: float = 0.003
    #: refuse targets where two non-adjacent links of the URDF's collision meshes touch
    self_collision: bool = True
    #: the sensor boards as capsules from the fingertip to each sensor, this radius [m]
    tool_radius_m: float = 0.006
    #: declared vial positions, one (x, y, z) each: the top of a vial standing on the table
    #: [m] (None: on hardware a vial at --source-at when it is given, in simulation see
    #: vials_at_sources; [] for none)
    vials_m: tuple[tuple[float, float, float], ...] | None = None
    #: simulation without vials_m: a vial under every source of the world (off by default:
    #: the packaged scenarios hold their sources in free air)
    vials_at_sources: bool = False
    #: vial radius [m] (a vial is a cylinder from the table top up to its own top)
    vial_radius_m: float = 0.012
    #: the straight joint path to a target is checked every this many radians (0: the target
    #: only)
    path_step_rad: float = 0.15

    def __post_init__(self) -> None:
        lo = _point("workspace_min_m", self.workspace_min_m)
        hi = _point("workspace_max_m", self.workspace_max_m)
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ConfigError(
                f"workspace_min_m {lo} must be below workspace_max_m {hi} on every axis"
            )
        object.__setattr__(self, "workspace_min_m", lo)
        object.__setattr__(self, "workspace_max_m", hi)
        finite("table_z_m", self.table_z_m)
        nonneg("table_margin_m", self.table_margin_m)
        nonneg("tool_radius_m", self.tool_radius_m)
        positive("vial_radius_m", self.vial_radius_m)
        nonneg("path_step_rad", self.path_step_rad)
        for name in ("enabled", "table", "self_collision", "vials_at_sources"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.vials_m is not None:
            if not isinstance(self.vials_m, list | tuple):
                raise ConfigError(f"vials_m must be an array of [x, y, z], got {self.vials_m!r}")
            vials = tuple(_point(f"vials_m[{i}]", v) for i, v in enumerate(self.vials_m))
            object.__setattr__(self, "vials_m", vials)


def _frozen(table: Mapping[str, Any]) -> Mapping[str, Any]:
    return types.MappingProxyType(
        {k: _frozen(v) if isinstance(v, Mapping) else v for k, v in table.items()}
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class TrialConfig:
    """A trial as a file describes it: the [trial] table and override tables for the stages.

    frontend / estimator / policy / loop: fields of FrontendConfig, EstimatorConfig, the
    policy's config (SeekerConfig for isam2/ekf, GradientConfig, BeliefMapConfig) and
    LoopConfig, applied over the configuration a trial runs (composed from the scenario, the
    range calibration and the arm). arm: an :class:`ArmConfig` table; safety: a
    :class:`SafetyConfig` table. nose: fields of the simulated nose
    (:class:`oio_slam.sim.NoseConfig`, e.g. ``read_mode = "all"``) over the scenario's
    (simulation only). Checked against those classes when loaded.
    """

    trial: TrialSpec = field(default_factory=TrialSpec)
    frontend: Mapping[str, Any] = field(default_factory=dict)
    estimator: Mapping[str, Any] = field(default_factory=dict)
    policy: Mapping[str, Any] = field(default_factory=dict)
    loop: Mapping[str, Any] = field(default_factory=dict)
    arm: Mapping[str, Any] = field(default_factory=dict)
    safety: Mapping[str, Any] = field(default_factory=dict)
    nose: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in _SECTIONS[1:]:
            if not isinstance(getattr(self, name), Mapping):
                raise ConfigError(f"[{name}] must be a table")
            object.__setattr__(self, name, _frozen(getattr(self, name)))

    def __reduce__(self) -> tuple[Any, ...]:
        # the tables are read-only views, which pickle cannot copy: rebuild from plain dicts
        # (bench sends trial configurations to worker processes)
        return (
            _rebuild_trial_config,
            (self.trial, {n: _thawed(getattr(self, n)) for n in _SECTIONS[1:]}),
        )

    def stage_tables(self) -> dict[str, Mapping[str, Any]]:
        """The override tables other than [trial] and [arm], by name (frontend, estimator,
        policy, loop, safety, nose), the empty ones included."""
        return {n: getattr(self, n) for n in _SECTIONS[1:] if n != "arm"}

    def safety_config(self) -> SafetyConfig:
        """The [safety] table as a SafetyConfig (the defaults where it is empty)."""
        return load(SafetyConfig, self.safety, "safety")


def _thawed(table: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _thawed(v) if isinstance(v, Mapping) else v for k, v in table.items()}


def _rebuild_trial_config(trial: TrialSpec, tables: dict[str, Any]) -> TrialConfig:
    return TrialConfig(trial=trial, **tables)


_SECTIONS = ("trial", "frontend", "estimator", "policy", "loop", "arm", "safety", "nose")


def read_trial_config(path: str | Path | None = None, **overrides: Any) -> TrialConfig:
    """The trial configuration of a TOML file (None: the defaults), with ``overrides``
    (TrialSpec fields; None values are ignored) applied over its [trial] table: the one place
    where command-line flags override the file. Checks [trial] and [arm]; the stage tables are
    checked against their classes by :func:`oio_slam.app.pipeline.load_trial_config`, which
    commands use. Raises ConfigError naming the file and key.
    """
    where = "command line" if path is None else str(path)
    cfg = TrialConfig()
    if path is not None:
        data = read_toml(path)
        unknown = sorted(set(data) - set(_SECTIONS))
        if unknown:
            raise ConfigError(
                f"{where}: unknown table{'s' if len(unknown) > 1 else ''} "
                f"{', '.join(unknown)}; allowed: {', '.join(_SECTIONS)}"
            )
        for name in _SECTIONS[1:]:
            if name in data and not isinstance(data[name], Mapping):
                raise ConfigError(f"{where}: [{name}] must be a table")
        cfg = TrialConfig(
            trial=load(TrialSpec, data.get("trial", {}), f"{where} [trial]"),
            **{k: data.get(k, {}) for k in _SECTIONS[1:]},
        )
    cfg = apply_overrides(cfg, **overrides)
    try:
        load(ArmConfig, cfg.arm, f"{where} [arm]").check_for(cfg.trial.urdf)
        load(SafetyConfig, cfg.safety, f"{where} [safety]")
    except ConfigError as e:
        raise ConfigError(str(e) if str(e).startswith(where) else f"{where}: {e}") from e
    return cfg


def apply_overrides(cfg: TrialConfig, **overrides: Any) -> TrialConfig:
    """cfg with the TrialSpec fields given (not None) replaced."""
    given = {k: v for k, v in overrides.items() if v is not None}
    if not given:
        return cfg
    return dataclasses.replace(cfg, trial=override(cfg.trial, given, "command line"))
