"""Joint encoder model: ticks <-> radians, quantisation, per-joint drift.

The STS3215 magnetic encoder has 4096 ticks per revolution (0.0879 deg per tick); we use
2*pi/4096 rad per tick everywhere (LeRobot's DEGREES mode uses 360/4095; use that only when
comparing against LeRobot data). Tick 2048 is the joint zero (middle of the range, the SO-101
"new calibration" convention).

Drift: the paper's Table I ("Encoder drift per limb", unit printed as deg/s^2: base 2e-2,
shoulder 1e-2, elbow 3e-3, wrist tilt 1e-3, wrist rotation 1e-3). We read each value q as the
diffusion of a bias random walk, i.e. the bias variance grows by q [deg^2] per second of
operation (deg^2/s): after a 60 s trial the base bias has sigma sqrt(0.02 * 60) = 1.1 deg,
which at 0.35 m is about 7 mm, small against the 10 cm success radius as the paper's results
imply. Reading the unit literally (a bias acceleration) would give a 36 deg base error after
60 s, which the paper's arm could not have localised through.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from oio_slam.errors import ConfigError

TICKS_PER_REV = 4096
ZERO_TICK = 2048

#: The paper's Table I, base..wrist rotation, read as deg^2/s (see module docstring).
PAPER_DRIFT_DEG2_PER_S = (2e-2, 1e-2, 3e-3, 1e-3, 1e-3)


@dataclass(frozen=True, slots=True, kw_only=True)
class EncoderModel:
    """Encoder of each arm joint.

    ticks_per_rev: encoder resolution. drift_deg2_per_s: (J,) bias random-walk diffusion.
    noise_rad: white reading noise on top of quantisation (1-sigma) [rad].
    """

    ticks_per_rev: int = TICKS_PER_REV
    drift_deg2_per_s: tuple[float, ...] = field(default=PAPER_DRIFT_DEG2_PER_S)
    noise_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.ticks_per_rev < 2:
            raise ConfigError(f"ticks_per_rev must be >= 2, got {self.ticks_per_rev}")
        if any((not math.isfinite(d)) or d < 0 for d in self.drift_deg2_per_s):
            raise ConfigError(f"drift rates must be finite and >= 0, got {self.drift_deg2_per_s}")
        if not (math.isfinite(self.noise_rad) and self.noise_rad >= 0):
            raise ConfigError(f"noise_rad must be finite and >= 0, got {self.noise_rad}")

    @property
    def rad_per_tick(self) -> float:
        return 2.0 * math.pi / self.ticks_per_rev

    @property
    def zero_tick(self) -> int:
        return self.ticks_per_rev // 2

    @property
    def quantisation_sigma_rad(self) -> float:
        """1-sigma of rounding to a tick (uniform error over one tick: tick / sqrt(12))."""
        return self.rad_per_tick / math.sqrt(12.0)

    @property
    def reading_sigma_rad(self) -> float:
        """1-sigma of one reading: quantisation and white noise."""
        return math.hypot(self.quantisation_sigma_rad, self.noise_rad)

    @property
    def drift_variance_rad2_per_s(self) -> np.ndarray:
        """(J,) bias random-walk diffusion [rad^2/s]."""
        return np.asarray(self.drift_deg2_per_s, dtype=float) * (math.pi / 180.0) ** 2

    def to_ticks(self, q_rad: np.ndarray) -> np.ndarray:
        """Joint angles [rad] -> integer ticks (rounded; zero at ``zero_tick``)."""
        return (
            np.rint(np.asarray(q_rad, dtype=float) / self.rad_per_tick).astype(np.int64)
            + self.zero_tick
        )

    def to_rad(self, ticks: np.ndarray) -> np.ndarray:
        """Integer ticks -> joint angles [rad]."""
        return (np.asarray(ticks, dtype=float) - self.zero_tick) * self.rad_per_tick

    def read(
        self, q_true_rad: np.ndarray, bias_rad: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """One reading in ticks of the true angles plus the current bias and white noise."""
        q = np.asarray(q_true_rad, dtype=float) + np.asarray(bias_rad, dtype=float)
        if self.noise_rad > 0:
            q = q + rng.normal(0.0, self.noise_rad, size=q.shape)
        return self.to_ticks(q)

    def advance_bias(
        self, bias_rad: np.ndarray, dt_s: float, rng: np.random.Generator
    ) -> np.ndarray:
        """The bias random walk after dt_s more seconds."""
        sd = np.sqrt(self.drift_variance_rad2_per_s[: len(bias_rad)] * max(dt_s, 0.0))
        return np.asarray(bias_rad, dtype=float) + rng.normal(0.0, 1.0, size=len(bias_rad)) * sd
