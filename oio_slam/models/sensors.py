"""Sensor physics shared by the simulator (forward) and the frontend (inverse).

Pure functions, no state, no I/O. The simulator adds dynamics (time constants, drift, noise,
quantisation) on top of the forward maps; the frontend inverts them. Both sides use the same
parameter dataclasses, so a calibration file configures both.

MOX (MICS6814-like, reducing channel), power law with temperature/humidity factors::

    R_s(c, T, RH) = R0 * (1 + c / c_ref) ** (-beta) * g(T, RH)
    g(T, RH)      = (1 + k_t * (T - T_ref)) * (1 + k_rh * (RH - RH_ref))

read through a voltage divider with supply V_c and load R_L. ``high_side`` (the paper's
layout): the sensor sits between V_c and the measured node, V_RL = V_c * R_L / (R_s + R_L), so
R_s = (V_c / V_RL - 1) * R_L. ``low_side`` (Pimoroni boards): the measured node is across the
sensor, V = V_c * R_s / (R_s + R_L), so R_s = V * R_L / (V_c - V).

Electrochemical chronoamperometry, the Cottrell equation with the paper's units::

    I(t) = n F A c sqrt(D) / sqrt(pi t) * h(T, RH)

with A [cm^2], c [mol/cm^3], D [cm^2/s], t [s] since the potential step, I [A]. The gas-phase
concentration [ppm] maps to the electrode concentration through a partition factor,
c = k_partition * ppm [mol/cm^3 per ppm]; a background current i_background is added.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from oio_slam.errors import ConfigError

FARADAY_C_PER_MOL = 96485.33212

Topology = Literal["high_side", "low_side"]


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class MoxParams:
    """One MOX channel: power-law response, divider, T/RH sensitivity.

    r0_ohm: clean-air resistance at T_ref, RH_ref. c_ref_ppm, beta: power-law knee and slope.
    k_t_per_c / k_rh_per_pct: fractional resistance change per degree C / per % RH.
    """

    r0_ohm: float = 50_000.0
    c_ref_ppm: float = 0.5
    beta: float = 0.6
    v_c_v: float = 5.0
    r_load_ohm: float = 47_000.0
    topology: Topology = "high_side"
    k_t_per_c: float = -0.012
    k_rh_per_pct: float = -0.004
    t_ref_c: float = 25.0
    rh_ref_pct: float = 50.0

    def __post_init__(self) -> None:
        for name in ("r0_ohm", "c_ref_ppm", "beta", "v_c_v", "r_load_ohm"):
            _positive(name, getattr(self, name))
        if self.topology not in ("high_side", "low_side"):
            raise ConfigError(f"topology must be 'high_side' or 'low_side', got {self.topology!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class EcParams:
    """One electrochemical cell read by chronoamperometry (the paper: A = 2.25 cm^2).

    n_electrons, diffusion_cm2_s: the analyte's n and D. k_partition: mol/cm^3 per ppm.
    """

    n_electrons: int = 2
    area_cm2: float = 2.25
    diffusion_cm2_s: float = 1.0e-5
    k_partition: float = 1.0e-9
    i_background_a: float = 2.0e-8
    k_t_per_c: float = 0.02
    k_rh_per_pct: float = 0.002
    t_ref_c: float = 25.0
    rh_ref_pct: float = 50.0

    def __post_init__(self) -> None:
        if self.n_electrons < 1:
            raise ConfigError(f"n_electrons must be >= 1, got {self.n_electrons}")
        for name in ("area_cm2", "diffusion_cm2_s", "k_partition"):
            _positive(name, getattr(self, name))
        if not (math.isfinite(self.i_background_a) and self.i_background_a >= 0):
            raise ConfigError("i_background_a must be finite and >= 0")


def env_factor(k_t: float, k_rh: float, t_c, rh_pct, t_ref: float, rh_ref: float):
    """Multiplicative temperature/humidity factor (1 at the reference conditions)."""
    return (1.0 + k_t * (np.asarray(t_c) - t_ref)) * (1.0 + k_rh * (np.asarray(rh_pct) - rh_ref))


# --- MOX -------------------------------------------------------------------------------------


def mox_resistance(c_ppm, t_c, rh_pct, p: MoxParams):
    """Steady-state sensor resistance [ohm] at concentration c_ppm (>= 0)."""
    g = env_factor(p.k_t_per_c, p.k_rh_per_pct, t_c, rh_pct, p.t_ref_c, p.rh_ref_pct)
    return p.r0_ohm * (1.0 + np.asarray(c_ppm) / p.c_ref_ppm) ** (-p.beta) * g


def mox_voltage(r_s_ohm, p: MoxParams):
    """Measured divider voltage [V] for sensor resistance r_s_ohm (V_RL for high_side)."""
    r_s = np.asarray(r_s_ohm)
    if p.topology == "high_side":
        return p.v_c_v * p.r_load_ohm / (r_s + p.r_load_ohm)
    return p.v_c_v * r_s / (r_s + p.r_load_ohm)


def mox_resistance_from_voltage(v, p: MoxParams):
    """Inverse of :func:`mox_voltage`: R_s [ohm] from the measured voltage [V], 0 < v < V_c.

    high_side: the paper's R_s = (V_c / V_RL - 1) * R_L.
    """
    v = np.asarray(v)
    if p.topology == "high_side":
        return (p.v_c_v / v - 1.0) * p.r_load_ohm
    return v * p.r_load_ohm / (p.v_c_v - v)


def mox_concentration(r_s_ohm, t_c, rh_pct, p: MoxParams):
    """Inverse of :func:`mox_resistance`: concentration [ppm] (>= 0) from R_s and T/RH."""
    g = env_factor(p.k_t_per_c, p.k_rh_per_pct, t_c, rh_pct, p.t_ref_c, p.rh_ref_pct)
    ratio = p.r0_ohm * g / np.asarray(r_s_ohm)  # R0(T,RH) / R_s >= 1 in gas
    return np.maximum(p.c_ref_ppm * (np.maximum(ratio, 0.0) ** (1.0 / p.beta) - 1.0), 0.0)


# --- Electrochemical ---------------------------------------------------------------------------


def cottrell_current(c_ppm, t_step_s, t_c, rh_pct, p: EcParams):
    """Chronoamperometric current [A] at t_step_s > 0 after the potential step."""
    c_mol_cm3 = p.k_partition * np.asarray(c_ppm)
    h = env_factor(p.k_t_per_c, p.k_rh_per_pct, t_c, rh_pct, p.t_ref_c, p.rh_ref_pct)
    faradaic = (
        p.n_electrons
        * FARADAY_C_PER_MOL
        * p.area_cm2
        * c_mol_cm3
        * math.sqrt(p.diffusion_cm2_s)
        / np.sqrt(math.pi * np.asarray(t_step_s))
    )
    return faradaic * h + p.i_background_a


def cottrell_slope(t_c, rh_pct, p: EcParams):
    """Current per ppm per t^-1/2: I(t) = i_bg + slope * c_ppm / sqrt(t)  [A s^1/2 / ppm]."""
    h = env_factor(p.k_t_per_c, p.k_rh_per_pct, t_c, rh_pct, p.t_ref_c, p.rh_ref_pct)
    return (
        p.n_electrons
        * FARADAY_C_PER_MOL
        * p.area_cm2
        * p.k_partition
        * math.sqrt(p.diffusion_cm2_s)
        / math.sqrt(math.pi)
        * h
    )


def cottrell_concentration(i_a, t_step_s, t_c, rh_pct, p: EcParams):
    """Inverse of :func:`cottrell_current` at one sample: concentration [ppm] (>= 0)."""
    slope = cottrell_slope(t_c, rh_pct, p)
    return np.maximum((np.asarray(i_a) - p.i_background_a) * np.sqrt(t_step_s) / slope, 0.0)
