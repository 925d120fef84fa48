"""Simulated fingertip sensors: MOX channel, electrochemical cell, T/RH, and the nose.

The steady-state maps come from :mod:`oio_slam.models.sensors` (the frontend inverts the
same functions); this module adds what real sensors add on top. Assumptions:

* MOX (MICS6814-like): the surface state follows the air concentration through a first-order
  lag with a faster rise (adsorption, ``tau_rise_s`` ~2 s) than decay (desorption,
  ``tau_decay_s`` ~8 s). We filter the concentration itself, c_eff, and read
  R_s = mox_resistance(c_eff, T, RH) * exp(baseline drift) * unit factor, so the frontend's
  steady inverse recovers c_eff exactly in the noiseless case. The clean-air resistance of
  each unit differs from MoxParams.r0_ohm by a lognormal factor (``r0_spread_frac``) and drifts
  as a slow log random walk. Noise: multiplicative on R_s plus additive on the voltage, then a
  ``adc_bits`` ADC over [0, adc_vref_v].
* Electrochemical: the electrode-side concentration follows the air through a slower lag than
  MOX. Each sensing action starts a potential step; the bulk concentration of the Cottrell
  equation is the cell concentration at the step (the diffusion layer is reset by the step), and
  the current is sampled at t_step = sample_period, 2 sample_period, ... within the action.
  Noise is larger than MOX (relative + absolute), the background current drifts, and the
  current is quantised to ``lsb_a`` (1 nA: the board's integer nA field).
* Temperature/humidity drive the sensor physics through the **true** ambient values (a slow OU
  process per trial, the same air for both fingertip sensors); each T/RH sensor reports them
  with its own bias, white noise and 0.01 resolution, so compensation is imperfect as on the
  bench.
* Alternation (the paper's redundancy scheme, ``read_mode = "alternate"``): sensing action a
  lasts ``sensing_period_s``; sensor ``a % S`` is enabled and sampled, the others rest (their
  chemistry still follows the air, they just produce no samples). With ``read_mode = "all"``
  every sensor is sampled in every action, at the same instants (the two fingertip sensors 3 cm
  apart then see the same puffs at the same time); for EC every cell makes its potential step
  at the start of every action. Sensors are warm at t = 0 (the paper starts after warm-up) and
  start at equilibrium with the air they sit in.
* Every random draw comes from the injected ``numpy.random.Generator``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.models.sensors import (
    EcParams,
    MoxParams,
    cottrell_current,
    mox_resistance,
    mox_voltage,
)
from oio_slam.types import SensorKind, SensorSample

logger = logging.getLogger(__name__)


def _nonneg(owner: str, names: tuple[str, ...], obj: object, *, strict: bool = False) -> None:
    for n in names:
        v = getattr(obj, n)
        if not (math.isfinite(v) and (v > 0 if strict else v >= 0)):
            raise ConfigError(
                f"{owner}.{n} must be {'> 0' if strict else '>= 0'} and finite, got {v!r}"
            )


def _lag(x: float, target: float, dt_s: float, tau_rise_s: float, tau_decay_s: float) -> float:
    """Exact first-order step toward target with the rise or decay time constant."""
    tau = tau_rise_s if target > x else tau_decay_s
    return target + (x - target) * math.exp(-dt_s / tau)


# --- MOX -------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class MoxSensorConfig:
    """Dynamics and imperfections of one MOX channel on top of :class:`MoxParams`.

    tau_rise_s / tau_decay_s: first-order time constants [s]. drift_sigma_per_sqrt_s: log-R0
    random-walk sigma [1/sqrt(s)]. r0_spread_frac: lognormal sigma of unit-to-unit R0 [-].
    noise_frac: multiplicative white noise on R_s [-]. noise_v: additive voltage noise [V].
    adc_bits: ADC resolution (0 = no quantisation); adc_vref_v: ADC full scale [V].
    """

    params: MoxParams = field(default_factory=MoxParams)
    tau_rise_s: float = 2.0
    tau_decay_s: float = 8.0
    drift_sigma_per_sqrt_s: float = 3.0e-4
    r0_spread_frac: float = 0.05
    noise_frac: float = 0.005
    noise_v: float = 0.002
    adc_bits: int = 12
    adc_vref_v: float = 5.0

    def __post_init__(self) -> None:
        if not isinstance(self.params, MoxParams):
            raise ConfigError("MoxSensorConfig.params must be a MoxParams")
        _nonneg("MoxSensorConfig", ("tau_rise_s", "tau_decay_s", "adc_vref_v"), self, strict=True)
        _nonneg(
            "MoxSensorConfig",
            ("drift_sigma_per_sqrt_s", "r0_spread_frac", "noise_frac", "noise_v"),
            self,
        )
        if not (0 <= int(self.adc_bits) <= 24) or int(self.adc_bits) != self.adc_bits:
            raise ConfigError(
                f"MoxSensorConfig.adc_bits must be an integer in 0..24, got {self.adc_bits!r}"
            )


class MoxChannel:
    """One MOX sensor's state: lagged concentration c_eff [ppm] and log baseline drift."""

    def __init__(
        self, config: MoxSensorConfig, rng: np.random.Generator, c0_ppm: float = 0.0
    ) -> None:
        self.config = config
        self._rng = rng
        self.c_eff_ppm = float(c0_ppm)
        self.unit_factor = float(math.exp(rng.normal(0.0, config.r0_spread_frac)))
        self.log_drift = 0.0

    def step(self, dt_s: float, c_ppm: float) -> None:
        """Advance dt_s [s] exposed to air at c_ppm [ppm]."""
        c = self.config
        self.c_eff_ppm = _lag(self.c_eff_ppm, float(c_ppm), dt_s, c.tau_rise_s, c.tau_decay_s)
        if c.drift_sigma_per_sqrt_s > 0:
            self.log_drift += c.drift_sigma_per_sqrt_s * math.sqrt(dt_s) * float(self._rng.normal())

    def resistance_ohm(self, t_c: float, rh_pct: float) -> float:
        """Noiseless R_s [ohm] at true ambient T [C] and RH [%]."""
        r = float(mox_resistance(self.c_eff_ppm, t_c, rh_pct, self.config.params))
        return r * self.unit_factor * math.exp(self.log_drift)

    def read_voltage(self, t_c: float, rh_pct: float) -> float:
        """One reading: the measured divider voltage [V], noisy and quantised."""
        c = self.config
        r = self.resistance_ohm(t_c, rh_pct)
        if c.noise_frac > 0:
            r *= math.exp(c.noise_frac * float(self._rng.normal()))
        v = float(mox_voltage(r, c.params))
        if c.noise_v > 0:
            v += c.noise_v * float(self._rng.normal())
        return quantise_adc(v, c.adc_bits, c.adc_vref_v)


def quantise_adc(v: float, bits: int, vref_v: float) -> float:
    """Voltage [V] through an unsigned ``bits`` ADC over [0, vref_v] (bits 0: unchanged)."""
    if bits <= 0:
        return v
    full = (1 << bits) - 1
    code = min(max(round(v / vref_v * full), 0), full)
    return code * vref_v / full


# --- electrochemical -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class EcSensorConfig:
    """Dynamics and imperfections of one chronoamperometric cell on top of :class:`EcParams`.

    tau_rise_s / tau_decay_s: cell concentration lag [s] (slower than MOX).
    noise_frac / noise_a: relative and absolute white current noise [-, A].
    background_drift_a_per_sqrt_s: random walk of the background current [A/sqrt(s)].
    lsb_a: current quantisation step [A] (0 = none).
    """

    params: EcParams = field(default_factory=EcParams)
    tau_rise_s: float = 4.0
    tau_decay_s: float = 12.0
    noise_frac: float = 0.04
    noise_a: float = 1.0e-8
    background_drift_a_per_sqrt_s: float = 5.0e-10
    lsb_a: float = 1.0e-9

    def __post_init__(self) -> None:
        if not isinstance(self.params, EcParams):
            raise ConfigError("EcSensorConfig.params must be an EcParams")
        _nonneg("EcSensorConfig", ("tau_rise_s", "tau_decay_s"), self, strict=True)
        _nonneg(
            "EcSensorConfig",
            ("noise_frac", "noise_a", "background_drift_a_per_sqrt_s", "lsb_a"),
            self,
        )


class EcCell:
    """One electrochemical cell: lagged cell concentration, background drift, current steps."""

    def __init__(
        self, config: EcSensorConfig, rng: np.random.Generator, c0_ppm: float = 0.0
    ) -> None:
        self.config = config
        self._rng = rng
        self.c_cell_ppm = float(c0_ppm)
        self.c_step_ppm = float(c0_ppm)
        self.background_offset_a = 0.0

    def step(self, dt_s: float, c_ppm: float) -> None:
        c = self.config
        self.c_cell_ppm = _lag(self.c_cell_ppm, float(c_ppm), dt_s, c.tau_rise_s, c.tau_decay_s)
        if c.background_drift_a_per_sqrt_s > 0:
            self.background_offset_a += (
                c.background_drift_a_per_sqrt_s * math.sqrt(dt_s) * float(self._rng.normal())
            )

    def potential_step(self) -> None:
        """Start a potential step: the Cottrell bulk concentration is frozen at the cell's now."""
        self.c_step_ppm = self.c_cell_ppm

    def current_a(self, t_step_s: float, t_c: float, rh_pct: float) -> float:
        """Noiseless current [A] at t_step_s > 0 after the step."""
        i = float(cottrell_current(self.c_step_ppm, t_step_s, t_c, rh_pct, self.config.params))
        return i + self.background_offset_a

    def read_current(self, t_step_s: float, t_c: float, rh_pct: float) -> float:
        c = self.config
        i = self.current_a(t_step_s, t_c, rh_pct)
        sd = math.hypot(c.noise_frac * abs(i), c.noise_a)
        if sd > 0:
            i += sd * float(self._rng.normal())
        if c.lsb_a > 0:
            i = round(i / c.lsb_a) * c.lsb_a
        return i


# --- temperature / humidity ------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class AmbientConfig:
    """Room air: T and RH as slow OU processes around their means.

    t_mean_c / rh_mean_pct: means [C, %]. t_sigma_c / rh_sigma_pct: stationary 1-sigma.
    tau_s: correlation time [s] (slow: minutes).
    """

    t_mean_c: float = 24.0
    rh_mean_pct: float = 45.0
    t_sigma_c: float = 0.3
    rh_sigma_pct: float = 1.5
    tau_s: float = 1800.0

    def __post_init__(self) -> None:
        for n in ("t_mean_c", "rh_mean_pct"):
            if not math.isfinite(getattr(self, n)):
                raise ConfigError(f"AmbientConfig.{n} must be finite")
        if not 0.0 <= self.rh_mean_pct <= 100.0:
            raise ConfigError("AmbientConfig.rh_mean_pct must be within 0..100")
        _nonneg("AmbientConfig", ("t_sigma_c", "rh_sigma_pct"), self)
        _nonneg("AmbientConfig", ("tau_s",), self, strict=True)


class Ambient:
    """True ambient temperature [C] and relative humidity [%] (one room, one process)."""

    def __init__(self, config: AmbientConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        self._dev = rng.normal(0.0, 1.0, 2) * np.array([config.t_sigma_c, config.rh_sigma_pct])

    @property
    def t_c(self) -> float:
        return self.config.t_mean_c + float(self._dev[0])

    @property
    def rh_pct(self) -> float:
        return min(max(self.config.rh_mean_pct + float(self._dev[1]), 0.0), 100.0)

    def step(self, dt_s: float) -> None:
        c = self.config
        a = math.exp(-dt_s / c.tau_s)
        sig = np.array([c.t_sigma_c, c.rh_sigma_pct]) * math.sqrt(1.0 - a * a)
        self._dev = self._dev * a + self._rng.normal(0.0, 1.0, 2) * sig


@dataclass(frozen=True, slots=True, kw_only=True)
class ThSensorConfig:
    """A T/RH sensor beside each odour sensor (SHT31-like).

    bias_sigma_c / bias_sigma_pct: per-unit constant bias 1-sigma. noise_c / noise_pct: white
    noise per reading. resolution_c / resolution_pct: reporting resolution (0.01 on the wire).
    """

    bias_sigma_c: float = 0.2
    bias_sigma_pct: float = 1.5
    noise_c: float = 0.05
    noise_pct: float = 0.3
    resolution_c: float = 0.01
    resolution_pct: float = 0.01

    def __post_init__(self) -> None:
        _nonneg("ThSensorConfig", ("bias_sigma_c", "bias_sigma_pct", "noise_c", "noise_pct"), self)
        _nonneg("ThSensorConfig", ("resolution_c", "resolution_pct"), self, strict=True)


def _to_resolution(x: float, step: float) -> float:
    """x rounded to a multiple of step, printed without binary noise (0.01 -> 2 decimals)."""
    digits = max(0, -math.floor(math.log10(step)) + 2)
    return round(round(x / step) * step, digits)


class ThSensor:
    """One T/RH sensor: reads the ambient with its own bias and noise."""

    def __init__(self, config: ThSensorConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        self.bias = rng.normal(0.0, 1.0, 2) * np.array([config.bias_sigma_c, config.bias_sigma_pct])

    def read(self, ambient: Ambient) -> tuple[float, float]:
        """(temperature [C], humidity [%]) as reported."""
        c = self.config
        n = self._rng.normal(0.0, 1.0, 2)
        t = ambient.t_c + self.bias[0] + c.noise_c * n[0]
        rh = min(max(ambient.rh_pct + self.bias[1] + c.noise_pct * n[1], 0.0), 100.0)
        return _to_resolution(t, c.resolution_c), _to_resolution(rh, c.resolution_pct)


# --- the nose --------------------------------------------------------------------------------

#: NoseConfig.read_mode: one sensor per action in turn, or every sensor in every action
READ_MODES = ("alternate", "all")


@dataclass(frozen=True, slots=True, kw_only=True)
class NoseConfig:
    """The fingertip board: which sensor kind, timing, and each part's config.

    kind: "mox" or "ec" (both fingertip sensors are of this kind).
    sensing_period_s: one sensing action [s] (the paper: 1.0). read_mode: "alternate" (the
    paper: one sensor enabled per action, in turn) or "all" (every sensor read in every
    action, simultaneously). sample_period_s: samples of each enabled sensor within an action
    [s] (must divide sensing_period_s; for EC these are the t_step_s values).
    """

    kind: SensorKind = "mox"
    read_mode: str = "alternate"
    sensing_period_s: float = 1.0
    sample_period_s: float = 0.1
    mox: MoxSensorConfig = field(default_factory=MoxSensorConfig)
    ec: EcSensorConfig = field(default_factory=EcSensorConfig)
    ambient: AmbientConfig = field(default_factory=AmbientConfig)
    th: ThSensorConfig = field(default_factory=ThSensorConfig)

    def __post_init__(self) -> None:
        if self.kind not in ("mox", "ec"):
            raise ConfigError(f"sensor kind must be 'mox' or 'ec', got {self.kind!r}")
        if self.read_mode not in READ_MODES:
            raise ConfigError(
                f"NoseConfig.read_mode must be one of {READ_MODES}, got {self.read_mode!r}"
            )
        _nonneg("NoseConfig", ("sensing_period_s", "sample_period_s"), self, strict=True)
        ratio = self.sensing_period_s / self.sample_period_s
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(
                "NoseConfig.sample_period_s must divide sensing_period_s "
                f"(got {self.sample_period_s} and {self.sensing_period_s})"
            )


class SimNose:
    """Implements :class:`oio_slam.devices.Nose` for the simulator.

    The world drives it on its time grid (tick n at t = n dt): :meth:`advance` with the air
    concentration at each sensor; samples become available to :meth:`read`. The nose never
    sees the plume itself, only concentrations queried through PlumeModel.concentration.
    """

    def __init__(
        self,
        config: NoseConfig,
        n_sensors: int,
        dt_s: float,
        rng: np.random.Generator,
        c0_ppm: np.ndarray,
    ) -> None:
        if n_sensors < 1:
            raise ConfigError("the nose needs at least one sensor")
        self.config = config
        self.n_sensors = int(n_sensors)
        self.dt_s = float(dt_s)
        ticks_action = config.sensing_period_s / dt_s
        ticks_sample = config.sample_period_s / dt_s
        for name, v in (("sensing_period_s", ticks_action), ("sample_period_s", ticks_sample)):
            if abs(v - round(v)) > 1e-6 or round(v) < 1:
                raise ConfigError(f"{name} must be a whole number of simulation steps dt_s={dt_s}")
        self._m_action = int(round(ticks_action))
        self._m_sample = int(round(ticks_sample))
        self._rng = rng
        self.ambient = Ambient(config.ambient, rng)
        self.th = [ThSensor(config.th, rng) for _ in range(self.n_sensors)]
        c0 = np.asarray(c0_ppm, dtype=float)
        if config.kind == "mox":
            self.channels: list[MoxChannel | EcCell] = [
                MoxChannel(config.mox, rng, float(c0[i])) for i in range(self.n_sensors)
            ]
        else:
            self.channels = [EcCell(config.ec, rng, float(c0[i])) for i in range(self.n_sensors)]
        self._tick = 0
        self._pending: list[SensorSample] = []
        self._start_action(0)

    @property
    def enabled_sensor(self) -> int:
        """Index of the sensor enabled in the current action (with read_mode "alternate";
        with "all" every sensor is: see :meth:`enabled_sensors`)."""
        return (self._tick // self._m_action) % self.n_sensors

    def enabled_sensors(self, a: int | None = None) -> tuple[int, ...]:
        """Indices of the sensors read in action a (None: the current one)."""
        if self.config.read_mode == "all":
            return tuple(range(self.n_sensors))
        a = self._tick // self._m_action if a is None else a
        return (a % self.n_sensors,)

    def _start_action(self, a: int) -> None:
        if self.config.kind == "ec":
            for i in self.enabled_sensors(a):
                self.channels[i].potential_step()  # type: ignore[union-attr]

    def advance(self, c_ppm: np.ndarray) -> None:
        """One grid step of dt_s; c_ppm (S,) is the air at each sensor at the new time [ppm]."""
        dt = self.dt_s
        self.ambient.step(dt)
        for i, ch in enumerate(self.channels):
            ch.step(dt, float(c_ppm[i]))
        self._tick += 1
        n = self._tick
        a_prev = (n - 1) // self._m_action
        k_in = n - a_prev * self._m_action
        if k_in % self._m_sample == 0:
            for i in self.enabled_sensors(a_prev):
                self._emit(i, a_prev, k_in * dt, n * dt)
        if n % self._m_action == 0:
            self._start_action(n // self._m_action)

    def _emit(self, i: int, a: int, t_step_s: float, t_s: float) -> None:
        """Sample sensor i in action a (t_step_s [s] into it, at time t_s [s])."""
        amb = self.ambient
        t_rep, rh_rep = self.th[i].read(amb)
        ch = self.channels[i]
        if self.config.kind == "mox":
            v = ch.read_voltage(amb.t_c, amb.rh_pct)  # type: ignore[union-attr]
            self._pending.append(
                SensorSample(
                    t_s=t_s,
                    sensor_id=i,
                    kind="mox",
                    value=v,
                    temperature_c=t_rep,
                    humidity_pct=rh_rep,
                )
            )
        else:
            cur = ch.read_current(t_step_s, amb.t_c, amb.rh_pct)  # type: ignore[union-attr]
            self._pending.append(
                SensorSample(
                    t_s=t_s,
                    sensor_id=i,
                    kind="ec",
                    value=cur,
                    temperature_c=t_rep,
                    humidity_pct=rh_rep,
                    t_step_s=t_step_s,
                    step_id=a,
                )
            )

    def read(self) -> list[SensorSample]:
        out, self._pending = self._pending, []
        return out

    def close(self) -> None:
        self._pending = []
