"""Frontend configuration: frozen, keyword-only dataclasses, validated, loadable from TOML text.

TOML layout (every table and key optional; defaults shown by ``FrontendConfig().to_toml()``)::

    kind = "mox"                 # sensor kind of the fingertip pair
    sensor_ids = [0, 1]
    bout_method = "paper"        # or "schmuker"
    strict = false
    [mox]          # MoxParams fields (physics.py), shared by the pair
    [mox_baseline] # mode = "config" | "initial", n_samples
    [ec]           # EcParams fields
    [warmup]       # mox_s, ec_s
    [validation]   # env_policy, saturation margins, ...
    [action]       # mox_action_s, pair_max_dt_s
    [ec_fit]       # window_start_s, window_end_s, min_samples, fit_background, estimator
    [dynamics]     # enabled; [dynamics.mox] / [dynamics.ec]: tau_rise_s, tau_decay_s,
                   # window_s, min_points (the response inversion, dynamics.py)
    [paper_bout]   # PaperBoutConfig
    [schmuker]     # SchmukerConfig
    [rssi]         # RssiModel

The frontend never opens files: callers read the text and pass it to ``from_toml``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from typing import Any, Literal

import tomli_w

from oio_slam.errors import ConfigError
from oio_slam.frontend.bouts import PaperBoutConfig, SchmukerConfig
from oio_slam.models.rssi import RssiModel
from oio_slam.models.sensors import EcParams, MoxParams

EnvPolicy = Literal["last", "reference", "drop"]
BoutMethod = Literal["paper", "schmuker"]
EcEstimator = Literal["fit", "per_sample"]


def _nonneg(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class WarmupConfig:
    """Warm-up per sensor kind [s], counted from the first sample a sensor sends. Readings
    before it are flagged warm=False (the paper: MOX about 1 h, EC 1-2 min). A simulation
    starts after warm-up: :meth:`FrontendConfig.for_simulation` sets both to 0."""

    mox_s: float = 3600.0
    ec_s: float = 90.0

    def __post_init__(self) -> None:
        _nonneg("warmup.mox_s", self.mox_s)
        _nonneg("warmup.ec_s", self.ec_s)


@dataclass(frozen=True, slots=True, kw_only=True)
class ValidationConfig:
    """What counts as a bad sample.

    env_policy: for a missing (nan) or implausible T/RH: "last" (the sensor's last valid
    T/RH, else the reference conditions; counted), "reference" (always the reference
    conditions; counted) or "drop" (drop the sample; counted).
    mox_saturation_margin_v: a divider voltage within this of 0 or V_c is saturated [V].
    ec_saturation_a: a current at or above this is saturated [A].
    ec_negative_tolerance_a: currents in [-tolerance, 0) are kept (noise around a zero
    background); below that they are dropped as negative [A]. Default 0: any negative drops.
    ec_noise_floor_a: a negative current within this of zero is the cell's expected noise
    around a zero background: still dropped and counted (unless within the tolerance), but
    logged at DEBUG, not WARNING [A]; beyond it the drop is a warning (a wiring or bias fault).
    t_range_c / rh_range_pct: plausible T [C] / RH [%]; outside counts as missing.
    """

    env_policy: EnvPolicy = "last"
    mox_saturation_margin_v: float = 0.005
    ec_saturation_a: float = 1.0e-3
    ec_negative_tolerance_a: float = 0.0
    ec_noise_floor_a: float = 1.0e-7
    t_range_c: tuple[float, float] = (-40.0, 85.0)
    rh_range_pct: tuple[float, float] = (0.0, 100.0)

    def __post_init__(self) -> None:
        if self.env_policy not in ("last", "reference", "drop"):
            raise ConfigError(
                f"env_policy must be 'last', 'reference' or 'drop', got {self.env_policy!r}"
            )
        _nonneg("mox_saturation_margin_v", self.mox_saturation_margin_v)
        _nonneg("ec_negative_tolerance_a", self.ec_negative_tolerance_a)
        _nonneg("ec_noise_floor_a", self.ec_noise_floor_a)
        if not (math.isfinite(self.ec_saturation_a) and self.ec_saturation_a > 0):
            raise ConfigError(f"ec_saturation_a must be > 0, got {self.ec_saturation_a!r}")
        for name in ("t_range_c", "rh_range_pct"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ConfigError(f"{name} must be (low, high) with low < high, got {(lo, hi)!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class ActionConfig:
    """mox_action_s: MOX samples are averaged into one observation per sensing action of this
    length [s] (the paper: 1.0 s); 0 gives one observation per MOX sample.
    pair_max_dt_s: two sensors' observations at most this far apart [s] form a range window.
    """

    mox_action_s: float = 1.0
    pair_max_dt_s: float = 1.5

    def __post_init__(self) -> None:
        _nonneg("action.mox_action_s", self.mox_action_s)
        _nonneg("action.pair_max_dt_s", self.pair_max_dt_s)


@dataclass(frozen=True, slots=True, kw_only=True)
class MoxBaselineConfig:
    """Clean-air baseline R0 of each MOX unit. mode "config": MoxParams.r0_ohm as calibrated.
    mode "initial": the first n_samples valid samples of each sensor (clean air: the paper
    starts each episode outside the plume) give R0 = exp(mean log(R_s / g(T, RH))); those
    samples yield no observation. Units differ by several % from the nominal R0, which at
    low concentration matters (a 5 % R0 error reads as ~0.04 ppm)."""

    mode: Literal["config", "initial"] = "config"
    n_samples: int = 10

    def __post_init__(self) -> None:
        if self.mode not in ("config", "initial"):
            raise ConfigError(f"mox_baseline.mode must be 'config' or 'initial', got {self.mode!r}")
        if not (isinstance(self.n_samples, int) and self.n_samples >= 1):
            raise ConfigError(
                f"mox_baseline.n_samples must be an integer >= 1, got {self.n_samples!r}"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class EcFitConfig:
    """The EC window: samples of one potential step with window_start_s <= t_step_s <=
    window_end_s [s] are used; the observation is emitted when a later sample of the step (or
    a new step) shows the window is complete. min_samples: fewer are dropped (counted).
    estimator: "fit" (Cottrell regression) or "per_sample" (mean of per-sample inversions).
    fit_background: fit the background current instead of holding EcParams.i_background_a.
    """

    window_start_s: float = 0.05
    window_end_s: float = 0.5
    min_samples: int = 4
    fit_background: bool = True
    estimator: EcEstimator = "fit"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_start_s) and self.window_start_s > 0):
            raise ConfigError(f"ec_fit.window_start_s must be > 0, got {self.window_start_s!r}")
        if not (math.isfinite(self.window_end_s) and self.window_end_s > self.window_start_s):
            raise ConfigError("ec_fit.window_end_s must be finite and > window_start_s")
        if not (isinstance(self.min_samples, int) and self.min_samples >= 3):
            raise ConfigError(
                f"ec_fit.min_samples must be an integer >= 3, got {self.min_samples!r}"
            )
        if self.estimator not in ("fit", "per_sample"):
            raise ConfigError(
                f"ec_fit.estimator must be 'fit' or 'per_sample', got {self.estimator!r}"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class ResponseConfig:
    """The response lag of one sensor kind and the window its derivative is fitted over.

    tau_rise_s / tau_decay_s: first-order time constants of the sensor while the air
    concentration is above / below what it reads [s]: properties of the sensor (adsorption
    is faster than desorption on a MOX surface; an EC cell's membrane is slower still),
    not of the world. Datasheets give the rise as a t90 time: tau = t90 / ln 10.
    window_s: the derivative is the slope of a line through the sensor's points (MOX: raw
    samples; EC: one estimate per potential step) within this time before the observation's
    last one [s]. min_points: fewer points in the window and the observation is dropped
    (counted as dynamics_too_few); at least 3 for MOX (the scatter about the line gives the
    noise), 2 for EC (each step's estimate carries its standard error).
    """

    tau_rise_s: float
    tau_decay_s: float
    window_s: float
    min_points: int

    def __post_init__(self) -> None:
        for name in ("tau_rise_s", "tau_decay_s", "window_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"dynamics.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.min_points, int) and self.min_points >= 2):
            raise ConfigError(
                f"dynamics.min_points must be an integer >= 2, got {self.min_points!r}"
            )


def _mox_response() -> ResponseConfig:
    # MICS-6814-like MOX: t90 rise ~5 s (tau 2 s), recovery several times slower. Window:
    # one sensing action (10 samples at 10 Hz).
    return ResponseConfig(tau_rise_s=2.0, tau_decay_s=8.0, window_s=1.0, min_points=3)


def _ec_response() -> ResponseConfig:
    # Electrochemical cell: t90 ~10 s behind its membrane, slower recovery. Window: this
    # sensor's last steps (it measures every other action with the alternating pair).
    return ResponseConfig(tau_rise_s=4.0, tau_decay_s=12.0, window_s=4.5, min_points=2)


@dataclass(frozen=True, slots=True, kw_only=True)
class DynamicsConfig:
    """The response inversion (:mod:`oio_slam.frontend.dynamics`): before averaging and the
    range model, each observation's concentration becomes y + tau dy/dt, the air the sensor
    was exposed to rather than its lagged reading, and its standard error grows with the
    derivative's noise. enabled: off by default (the packaged range-model calibrations are
    fitted on the lagged readings). mox / ec: the response of each sensor kind.
    """

    enabled: bool = False
    mox: ResponseConfig = field(default_factory=_mox_response)
    ec: ResponseConfig = field(default_factory=_ec_response)

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"dynamics.enabled must be true or false, got {self.enabled!r}")
        for name in ("mox", "ec"):
            if not isinstance(getattr(self, name), ResponseConfig):
                raise ConfigError(f"dynamics.{name} must be a table of ResponseConfig fields")

    def response(self, kind: str) -> ResponseConfig:
        """The response of sensor kind "mox" or "ec"."""
        return self.mox if kind == "mox" else self.ec


@dataclass(frozen=True, slots=True, kw_only=True)
class FrontendConfig:
    """The whole frontend: one fingertip pair of sensors of one kind.

    sensor_ids: the two sensors (or one) of the pair; their samples must carry this kind.
    bout_method: which detector sets Observation.bout ("paper" or "schmuker"); its input is
    the per-action concentration estimate [ppm]. strict: raise MeasurementError on a bad
    sample instead of dropping and counting it. dynamics: the optional response inversion.
    """

    kind: Literal["mox", "ec"] = "mox"
    sensor_ids: tuple[int, ...] = (0, 1)
    bout_method: BoutMethod = "paper"
    strict: bool = False
    mox: MoxParams = field(default_factory=MoxParams)
    mox_baseline: MoxBaselineConfig = field(default_factory=MoxBaselineConfig)
    ec: EcParams = field(default_factory=EcParams)
    warmup: WarmupConfig = field(default_factory=WarmupConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    ec_fit: EcFitConfig = field(default_factory=EcFitConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    paper_bout: PaperBoutConfig = field(default_factory=PaperBoutConfig)
    schmuker: SchmukerConfig = field(default_factory=SchmukerConfig)
    rssi: RssiModel = field(default_factory=RssiModel)

    def __post_init__(self) -> None:
        if self.kind not in ("mox", "ec"):
            raise ConfigError(f"kind must be 'mox' or 'ec', got {self.kind!r}")
        ids = tuple(self.sensor_ids)
        if not ids or len(set(ids)) != len(ids) or not all(isinstance(i, int) for i in ids):
            raise ConfigError(f"sensor_ids must be distinct integers, got {self.sensor_ids!r}")
        if self.bout_method not in ("paper", "schmuker"):
            raise ConfigError(
                f"bout_method must be 'paper' or 'schmuker', got {self.bout_method!r}"
            )
        if not isinstance(self.strict, bool):
            raise ConfigError(f"strict must be true or false, got {self.strict!r}")

    @classmethod
    def for_simulation(cls, kind: Literal["mox", "ec"] = "mox", **overrides: Any) -> FrontendConfig:
        """The simulator's config: warm-up 0 (the paper starts after warm-up)."""
        overrides.setdefault("warmup", WarmupConfig(mox_s=0.0, ec_s=0.0))
        return cls(kind=kind, **overrides)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FrontendConfig:
        """Build from a TOML-shaped dict (see the module docstring). Unknown keys are errors."""
        return _build(cls, data, "frontend")

    @classmethod
    def from_toml(cls, text: str) -> FrontendConfig:
        """Parse TOML text. Raises ConfigError with the offending key."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"frontend config is not valid TOML: {e}") from e
        return cls.from_dict(data.get("frontend", data))

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(self)

    def to_toml(self) -> str:
        """TOML text that :meth:`from_toml` reads back to an equal config."""
        return tomli_w.dumps(self.to_dict())


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(x) for x in obj]
    return obj


def _build(cls: type, data: Any, where: str, base: Any = None) -> Any:
    """cls from a TOML-shaped table; keys the table leaves out keep base's values (the
    field's default instance for a nested table), else the class defaults."""
    if not isinstance(data, dict):
        raise ConfigError(f"[{where}] must be a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(
            f"unknown key(s) in [{where}]: {sorted(unknown)}; known: {sorted(fields)}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = fields[name]
        default = f.default
        if base is not None:
            default = getattr(base, name)
        elif default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{where}.{name}", default)
        elif isinstance(default, tuple):
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{where}.{name} must be an array, got {value!r}")
            kwargs[name] = tuple(value)
        elif isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            kwargs[name] = float(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
    except TypeError as e:
        raise ConfigError(f"bad [{where}] table: {e}") from e
