"""The exploration sweep, and the coverage baseline behind ``--algo sweep``.

:class:`ExplorationSweep` is the landmark seeker's exploration pattern: sweep the sensor
midpoint ("nose") across the shoulder-pan range at full joint speed (targets ``lead_rad``
ahead in azimuth), weaving in height and radius (``weave_amplitude_m`` over
``weave_period_steps`` actions) so that the positions are not all on one circle. The arm starts
at a pan limit, so a sweep toward the other limit covers the workspace; at the far end (the
azimuth limit, or no azimuth progress for two actions: the pan joint is at its limit before
the nose reaches the workspace's edge) it sweeps back on the next lap's radius and height.

:class:`SweepPolicy` is the honest coverage baseline: it uses the signal once. It sweeps (the
pattern above) for ``laps`` laps or until ``explore_s``, whichever comes first, remembering
the nose position of the strongest reading (each sensor's RSSI less its own first reading, so
the two sensors' calibration offsets do not decide; the position is that of the sensor
``lag_steps`` actions before the reading, for a slow sensor's response). Then it returns the
nose to that point and **declares** there: the declared position is the remembered point, once
the nose is within ``arrive_m`` of it (or after ``return_max_steps`` actions, wherever it got
to). A sweep whose strongest reading is not ``min_rise_db`` above its sensor's first reading
smelled nothing: it keeps sweeping and never declares. No reading steers the sweep, so passing
by the source during it counts only as the paper's first pass, never as a declaration.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.errors import ConfigError


@dataclass(frozen=True, slots=True, kw_only=True)
class SweepPattern:
    """The exploration sweep's shape [m, rad]: lead_rad, how far ahead of the nose's azimuth
    each target lies (enough to keep the pan joint at full speed); r_m / z_m, each lap's
    radius and height (cycled); weave_amplitude_m / weave_period_steps, the weave in radius
    and height along a lap."""

    lead_rad: float = 0.45
    r_m: tuple[float, ...] = (0.30, 0.22, 0.38, 0.30)
    z_m: tuple[float, ...] = (0.14, 0.24, 0.08, 0.30)
    weave_amplitude_m: float = 0.04
    weave_period_steps: int = 6

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lead_rad) and self.lead_rad > 0):
            raise ConfigError(f"SweepPattern.lead_rad must be positive, got {self.lead_rad!r}")
        if len(self.r_m) != len(self.z_m) or not self.r_m:
            raise ConfigError("sweep r_m and z_m need the same, non-zero length")
        if not (math.isfinite(self.weave_amplitude_m) and self.weave_amplitude_m >= 0):
            raise ConfigError("SweepPattern.weave_amplitude_m must be finite and >= 0")


class ExplorationSweep:
    """The sweep's state: direction, lap and progress check (see the module docstring)."""

    def __init__(
        self, pattern: SweepPattern | None = None, workspace: Workspace | None = None
    ) -> None:
        self.pattern = pattern or SweepPattern()
        self.workspace = workspace or Workspace()
        self.direction = 1.0
        self.lap = 0
        self._last_az: float | None = None
        self._stuck = 0

    def reset(self, world_t_ee0: np.ndarray) -> None:
        """Start toward the pan limit farther from the start position (3,) [m]."""
        az0 = math.atan2(world_t_ee0[1], world_t_ee0[0])
        ws = self.workspace
        mid = 0.5 * (ws.azimuth_min_rad + ws.azimuth_max_rad)
        self.direction = 1.0 if az0 <= mid else -1.0
        self.lap = 0
        self._last_az = None
        self._stuck = 0

    def restart(self) -> None:
        """Forget the progress check (after the sweep was interrupted by something else)."""
        self._last_az = None

    def next_target(self, k: int, nose_m: np.ndarray) -> np.ndarray:
        """The nose target (3,) [m] at action k from the nose position nose_m (3,) [m]."""
        c, ws = self.pattern, self.workspace
        az = math.atan2(nose_m[1], nose_m[0])
        if self._last_az is not None and self.direction * (az - self._last_az) < 0.03:
            self._stuck += 1
        else:
            self._stuck = 0
        self._last_az = az
        at_end = (self.direction > 0 and az >= ws.azimuth_max_rad - 0.05) or (
            self.direction < 0 and az <= ws.azimuth_min_rad + 0.05
        )
        if at_end or self._stuck >= 2:
            self.direction = -self.direction
            self.lap += 1
            self._stuck = 0
        lap = self.lap % len(c.r_m)
        phase = 2 * math.pi * k / max(c.weave_period_steps, 1)
        r = c.r_m[lap] + c.weave_amplitude_m * math.cos(phase)
        z = c.z_m[lap] + c.weave_amplitude_m * math.sin(phase)
        az_t = az + self.direction * c.lead_rad
        return ws.clip(np.array([r * math.cos(az_t), r * math.sin(az_t), z]))


@dataclass(frozen=True, slots=True, kw_only=True)
class SweepConfig:
    """Coverage baseline settings. laps / explore_s: the sweep ends after this many laps or
    at this trial time [s], whichever first (the default leaves time to return within the
    paper's 60 s). arrive_m: the nose within this of the strongest point declares [m].
    return_max_steps: actions of return after which it declares wherever the nose is.
    lag_steps: the strongest reading is attributed to the sensor's position this many actions
    before it (0: where it was read). min_rise_db: the strongest reading must stand this far
    above its sensor's first reading [dB], else nothing was smelled and the sweep goes on."""

    pattern: SweepPattern = field(default_factory=SweepPattern)
    laps: int = 2
    explore_s: float = 38.0
    arrive_m: float = 0.03
    return_max_steps: int = 20
    lag_steps: int = 1
    min_rise_db: float = 3.0

    def __post_init__(self) -> None:
        if not (isinstance(self.laps, int) and self.laps >= 1):
            raise ConfigError(f"SweepConfig.laps must be an integer >= 1, got {self.laps!r}")
        for name in ("explore_s", "arrive_m", "min_rise_db"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"SweepConfig.{name} must be positive, got {v!r}")
        if not (isinstance(self.return_max_steps, int) and self.return_max_steps >= 1):
            raise ConfigError("SweepConfig.return_max_steps must be an integer >= 1")
        if not (isinstance(self.lag_steps, int) and self.lag_steps >= 0):
            raise ConfigError("SweepConfig.lag_steps must be an integer >= 0")


class SweepPolicy:
    """Sweep, then return to the strongest reading and declare there (module docstring)."""

    name = "sweep"

    def __init__(
        self, config: SweepConfig | None = None, workspace: Workspace | None = None
    ) -> None:
        self.config = config or SweepConfig()
        self.workspace = workspace or Workspace()
        self._sweep = ExplorationSweep(self.config.pattern, self.workspace)
        self.reset(np.array([0.25, 0.0, 0.2]), np.random.default_rng(0))

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        self._sweep.reset(world_t_ee0)
        self.phase = "explore"
        self._first: dict[int, float] = {}
        self._history: deque[np.ndarray] = deque(maxlen=self.config.lag_steps + 1)
        self.best_db = -math.inf
        self.best_m: np.ndarray | None = None
        self._return_steps = 0

    def _remember(self, inp: PolicyInput) -> None:
        sensors = np.asarray(inp.world_t_sensors, dtype=float).reshape(-1, 3)
        self._history.append(sensors.copy())
        then = self._history[0]
        for o in inp.observations:
            if not (o.warm and math.isfinite(o.rssi)) or not 0 <= o.sensor_id < len(then):
                continue
            first = self._first.setdefault(o.sensor_id, o.rssi)
            if o.rssi - first > self.best_db:
                self.best_db = o.rssi - first
                self.best_m = then[o.sensor_id].copy()

    def act(self, inp: PolicyInput) -> Command:
        c = self.config
        nose = inp.world_t_sensors.mean(axis=0)
        if self.phase == "explore":
            self._remember(inp)
            if self._sweep.lap < c.laps and inp.t_s < c.explore_s:
                return Command(
                    self._sweep.next_target(inp.k, nose),
                    frame="nose",
                    note=f"sweep lap {self._sweep.lap}",
                    phase="explore",
                )
            if self.best_m is None or self.best_db < c.min_rise_db:
                # nothing stood out of the first readings: keep sweeping, never declare
                return Command(
                    self._sweep.next_target(inp.k, nose),
                    note="sweep: no reading",
                    frame="nose",
                    phase="explore",
                )
            self.phase = "return"
        assert self.best_m is not None  # the return phase starts only at a strongest reading
        goal = self.workspace.clip(self.best_m)
        self._return_steps += 1
        arrived = float(np.linalg.norm(nose - goal)) <= c.arrive_m
        if arrived or self._return_steps > c.return_max_steps:
            self.phase = "declare"
            return Command(
                goal,
                done=True,
                frame="nose",
                declared_position_m=self.best_m.copy(),
                note=f"declare at the strongest reading ({self.best_db:+.1f} dB)",
                phase="declare",
            )
        return Command(goal, note="return to the strongest reading", frame="nose", phase="return")
