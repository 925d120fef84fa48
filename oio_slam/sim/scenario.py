"""Scenarios: the paper's protocol (Experiments section) scaled to the SO-101, loadable from TOML.

The paper: 5 trials per experiment with a room purge between them, the source exposed 30 s
before tracking starts, a 60 s limit, success when the sensor is within 10 cm of the source,
10 deg/s joints, one 1.0 s sensing action at a time on two alternating fingertip sensors, and
the source placed so that the arm must turn at least 180 degrees about its base (2 m from the
shoulder in the paper's lab).

Scaled here (assumptions):

* The source is 0.25-0.35 m from the shoulder-pan axis (the SO-101 sensors reach ~0.45 m),
  at world azimuth -1.5..-1.3 rad about that axis, 0.10-0.20 m above the table (the lower
  half of the brief's 0.05-0.2 m range is left out so a plume at sensor height is reachable;
  put it back in a TOML file for harder trials). On the SO-101 model the fingertip's azimuth
  about the pan axis is -shoulder_pan, so this is shoulder_pan +1.3..+1.5 rad; the arm starts at
  the shoulder_pan limit -1.92 rad (fingertip azimuth +1.81), i.e. at least 3.2 rad (183 deg)
  of base rotation away **when reaching forward**. Caveat (measured): the SO-101 URDF has no
  self- or table-collision model and its shoulder_lift/elbow/wrist ranges let the arm fold back
  over its own base; sensors on the 100 mm boards can then touch a source at 0.25-0.40 m without
  turning the base at all (an IK seeded at the start pose finds shoulder_pan -1.77). The
  180-degree premise therefore holds only for forward reaching; constrain the workspace in the
  controller/oracle (or the arm model) if fold-back poses are not wanted.
* The mean wind (0.07 m/s along +x) carries the plume from the source across the arm's path
  between start and source, so the start is off-plume (the paper purges the room to start off
  plume) and the arm crosses the plume before it reaches the source.
* Positions are drawn per trial uniformly in each range from the trial seed; a range with
  equal bounds fixes the value. Times are simulated on a grid of ``dt_s``.
* Several vials: ``separation_m`` = [low, high] keeps every pair of sources that far apart
  (the whole draw is repeated until it holds, so a seed still fixes the placement). The
  ``pair`` and ``trio`` scenarios place two and three vials of the target compound this way;
  ``distractors`` adds vials of other compounds, sensed more weakly.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tomllib
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np

from oio_slam.config import load
from oio_slam.errors import ConfigError
from oio_slam.sim.plumes import PlumeSource, PuffPlumeConfig, SteadyPlumeConfig
from oio_slam.sim.sensors import NoseConfig
from oio_slam.types import SensorKind

logger = logging.getLogger(__name__)

#: Shoulder-pan axis of the SO-101 model in the world (base) frame, x, y [m] (fitted from FK).
SO101_PAN_AXIS_XY_M = (0.0388, 0.0)


def _range(name: str, r: tuple[float, ...]) -> None:
    if len(r) != 2 or not all(math.isfinite(float(x)) for x in r) or r[0] > r[1]:
        raise ConfigError(f"{name} must be [low, high] with low <= high, got {r!r}")


def _separated(positions_m: np.ndarray, lo_m: float, hi_m: float) -> bool:
    """Every pair of the (K, 3) positions [m] is lo_m..hi_m apart."""
    d = np.linalg.norm(positions_m[:, None, :] - positions_m[None, :, :], axis=2)
    pairs = d[np.triu_indices(len(positions_m), k=1)]
    return bool(np.all((pairs >= lo_m) & (pairs <= hi_m)))


@dataclass(frozen=True, slots=True, kw_only=True)
class SourcePlacement:
    """One vial: where it may be (cylindrical about the pan axis), how strong, how sensed.

    azimuth_rad / radius_m / z_m: [low, high] ranges, world frame [rad, m, m].
    emission_ppm_m3_s: Q [ppm m^3/s]. response_mox / response_ec: relative sensor response
    to this compound (target 1; distractors < 1: cross-sensitivity).
    """

    name: str = "target"
    azimuth_rad: tuple[float, float] = (-1.5, -1.3)
    radius_m: tuple[float, float] = (0.25, 0.35)
    z_m: tuple[float, float] = (0.10, 0.20)
    emission_ppm_m3_s: float = 0.01
    response_mox: float = 1.0
    response_ec: float = 1.0

    def __post_init__(self) -> None:
        _range(f"source {self.name!r} azimuth_rad", tuple(self.azimuth_rad))
        _range(f"source {self.name!r} radius_m", tuple(self.radius_m))
        _range(f"source {self.name!r} z_m", tuple(self.z_m))
        if self.radius_m[0] < 0:
            raise ConfigError(f"source {self.name!r} radius_m must be >= 0")
        if not (math.isfinite(self.emission_ppm_m3_s) and self.emission_ppm_m3_s > 0):
            raise ConfigError(f"source {self.name!r} emission_ppm_m3_s must be > 0")
        for n in ("response_mox", "response_ec"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"source {self.name!r} {n} must be >= 0")


@dataclass(frozen=True, slots=True, kw_only=True)
class ProtocolConfig:
    """Trial protocol.

    time_limit_s, success_radius_m (a sensor within it = success), preroll_s (plume
    development before t = 0), dt_s (simulation grid), start_pan_rad (shoulder_pan at start,
    other joints at the model's home) or start_q_rad (all joints; overrides), pan_axis_xy_m
    (origin of the source placement's cylindrical coordinates).
    """

    time_limit_s: float = 60.0
    success_radius_m: float = 0.10
    preroll_s: float = 30.0
    dt_s: float = 0.05
    start_pan_rad: float = -1.91986
    start_q_rad: tuple[float, ...] | None = None
    pan_axis_xy_m: tuple[float, float] = SO101_PAN_AXIS_XY_M

    def __post_init__(self) -> None:
        for n in ("time_limit_s", "success_radius_m", "dt_s"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"protocol.{n} must be > 0, got {v!r}")
        if not (math.isfinite(self.preroll_s) and self.preroll_s >= 0):
            raise ConfigError(f"protocol.preroll_s must be >= 0, got {self.preroll_s!r}")
        if not math.isfinite(self.start_pan_rad):
            raise ConfigError("protocol.start_pan_rad must be finite")
        if self.start_q_rad is not None and not all(
            math.isfinite(float(x)) for x in self.start_q_rad
        ):
            raise ConfigError("protocol.start_q_rad must be finite")
        if len(self.pan_axis_xy_m) != 2:
            raise ConfigError("protocol.pan_axis_xy_m must be [x, y]")


#: Draws of all sources tried before a separation_m constraint is called infeasible.
MAX_PLACEMENT_DRAWS = 10_000


@dataclass(frozen=True, slots=True, kw_only=True)
class Scenario:
    """A whole simulated trial setup. ``sources[0]`` is the target; the rest are other vials
    (distractors, or more sources of the target compound for the mapping task).

    separation_m: [low, high] distance [m] every pair of drawn sources must keep (None: the
    sources are drawn independently).
    """

    name: str = "default"
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    sources: tuple[SourcePlacement, ...] = (SourcePlacement(),)
    separation_m: tuple[float, float] | None = None
    plume_model: Literal["puff", "steady"] = "puff"
    puff: PuffPlumeConfig = field(default_factory=PuffPlumeConfig)
    steady: SteadyPlumeConfig = field(default_factory=SteadyPlumeConfig)
    nose: NoseConfig = field(default_factory=NoseConfig)

    def __post_init__(self) -> None:
        if len(self.sources) < 1:
            raise ConfigError("a scenario needs at least one source (the target first)")
        if self.separation_m is not None:
            _range("separation_m", tuple(self.separation_m))
            if self.separation_m[0] < 0:
                raise ConfigError("separation_m must be >= 0")
        if self.plume_model not in ("puff", "steady"):
            raise ConfigError(f"plume_model must be 'puff' or 'steady', got {self.plume_model!r}")
        for name, period in (
            ("sensing_period_s", self.nose.sensing_period_s),
            ("sample_period_s", self.nose.sample_period_s),
        ):
            r = period / self.protocol.dt_s
            if abs(r - round(r)) > 1e-6:
                raise ConfigError(
                    f"nose.{name} ({period}) must be a multiple of protocol.dt_s "
                    f"({self.protocol.dt_s})"
                )

    @property
    def sensor(self) -> SensorKind:
        return self.nose.kind

    def with_sensor(self, kind: SensorKind) -> Scenario:
        """The same scenario with both fingertip sensors of ``kind`` ("mox" | "ec")."""
        return dataclasses.replace(self, nose=dataclasses.replace(self.nose, kind=kind))

    def draw_sources(self, rng: np.random.Generator) -> np.ndarray:
        """(K, 3) source positions [m], drawn uniformly in each placement's ranges (the whole
        draw repeated until every pair keeps separation_m; ConfigError when
        MAX_PLACEMENT_DRAWS draws never do)."""
        if self.separation_m is None:
            return self._draw_once(rng)
        lo, hi = self.separation_m
        for _ in range(MAX_PLACEMENT_DRAWS):
            out = self._draw_once(rng)
            if _separated(out, lo, hi):
                return out
        raise ConfigError(
            f"scenario {self.name!r}: no placement of its {len(self.sources)} sources keeps "
            f"every pair {self.separation_m[0]}..{self.separation_m[1]} m apart in "
            f"{MAX_PLACEMENT_DRAWS} draws; widen separation_m or the placement ranges"
        )

    def _draw_once(self, rng: np.random.Generator) -> np.ndarray:
        ax, ay = self.protocol.pan_axis_xy_m
        out = np.empty((len(self.sources), 3))
        for k, s in enumerate(self.sources):
            az = rng.uniform(*s.azimuth_rad)
            r = rng.uniform(*s.radius_m)
            z = rng.uniform(*s.z_m)
            out[k] = (ax + r * math.cos(az), ay + r * math.sin(az), z)
        return out

    def responses(self) -> dict[str, np.ndarray]:
        """Each sensor kind's relative response to every source: {"mox": (K,), "ec": (K,)}."""
        return {
            "mox": np.array([s.response_mox for s in self.sources], dtype=float),
            "ec": np.array([s.response_ec for s in self.sources], dtype=float),
        }

    def plume_sources(self, positions_m: np.ndarray) -> tuple[PlumeSource, ...]:
        """PlumeSource records for drawn positions (K, 3) [m], weighted for this sensor kind."""
        kind = self.nose.kind
        return tuple(
            PlumeSource(
                position_m=(
                    float(positions_m[k][0]),
                    float(positions_m[k][1]),
                    float(positions_m[k][2]),
                ),
                emission_ppm_m3_s=s.emission_ppm_m3_s,
                weight=s.response_mox if kind == "mox" else s.response_ec,
            )
            for k, s in enumerate(self.sources)
        )


# --- TOML ------------------------------------------------------------------------------------


def from_dict(cls: type, data: dict, where: str = "scenario") -> object:
    """Build the frozen config dataclass ``cls`` from a TOML table, rejecting unknown keys
    (:func:`oio_slam.config.load`)."""
    return load(cls, data, where)


def scenario_from_toml(text: str, *, source: str = "<string>") -> Scenario:
    """Parse a scenario from TOML text (sections mirror the dataclasses; see data/scenarios)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source} is not valid TOML: {e}") from e
    if "sources" in data and not isinstance(data["sources"], list):
        raise ConfigError(f"{source}: 'sources' must be an array of tables ([[sources]])")
    return typing.cast(Scenario, from_dict(Scenario, data, where=source))


def builtin_scenarios() -> tuple[str, ...]:
    """Names of the scenario files shipped in oio_slam/data/scenarios."""
    root = resources.files("oio_slam") / "data" / "scenarios"
    return tuple(sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml")))


def load_scenario(name_or_path: str | Path = "default") -> Scenario:
    """A scenario from a TOML file path, or by name from oio_slam/data/scenarios."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"scenario file {p} does not exist")
        return scenario_from_toml(p.read_text(encoding="utf-8"), source=str(p))
    res = resources.files("oio_slam") / "data" / "scenarios" / f"{name_or_path}.toml"
    if not res.is_file():
        raise ConfigError(
            f"no built-in scenario {str(name_or_path)!r}; choose one of "
            f"{builtin_scenarios()} or pass a .toml path"
        )
    return scenario_from_toml(res.read_text(encoding="utf-8"), source=f"scenario {name_or_path}")


def default_scenario(sensor: SensorKind = "mox") -> Scenario:
    """The paper's protocol (data/scenarios/default.toml) with ``sensor`` on the fingertip."""
    return load_scenario("default").with_sensor(sensor)
