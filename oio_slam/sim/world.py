"""The simulated world: plume + simulated arm + fingertip nose on one clock.

``SimWorld(scenario, seed)`` builds everything from one seed. Independent random streams are
spawned from it (numpy SeedSequence) for the source placement, the plume, the nose and the arm,
so the plume and the sensor noise do not depend on what a controller commands: two algorithms
run with the same seed face the same odour world, and the same seed gives bit-identical
sensor streams for the same commands.

Time: trial time t = 0 is when tracking starts. The plume's own clock runs ``preroll_s``
ahead (the source opened ``preroll_s`` before, the paper's 30 s): the world queries
``plume.concentration(preroll_s + t, sensor_positions)``. A new SimWorld is a purged room.
The world advances on a grid of ``protocol.dt_s``: each step moves the arm, queries the plume
at the true sensor positions and advances the sensors. ``clock.sleep_until(t)`` runs the grid
up to the last step at or before t; ``clock.now()`` is the latest time slept to.

Compounds: a world that offers ``concentrations`` (one column per source) is read through
its ``responses`` for the nose's sensor kind (:meth:`CheckedPlume.sensed`); the built-in
plumes do, with each source's ``response_mox`` / ``response_ec`` from the scenario. The
scenarios' worlds are also plume factories for ``--plume`` (:func:`scenario_world`,
e.g. ``--plume oio_slam.sim.world:pair``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.kinematics import ArmModel
from oio_slam.sim.arm import SimArm
from oio_slam.sim.loader import CheckedPlume, load_plume_factory
from oio_slam.sim.plume_base import PlumeModel
from oio_slam.sim.plumes import PuffPlume, SteadyPlume
from oio_slam.sim.scenario import Scenario, default_scenario
from oio_slam.sim.sensors import SimNose

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class WorldTruth:
    """Ground truth for scoring. target_m: (3,) [m]; sources_m: (K, 3) [m], target first."""

    target_m: np.ndarray
    sources_m: np.ndarray


def _streams(seed: int) -> tuple[np.random.Generator, ...]:
    """The trial's independent generators: (sources, plume, nose, arm), in this fixed order."""
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(4))


def build_plume(scenario: Scenario, seed: int) -> PlumeModel:
    """The built-in plume SimWorld(scenario, seed) uses: same source draw, same plume stream.

    For callers that need the odour world without the arm and nose (RL training, plume
    statistics). Purged room, source opened at plume time 0.
    """
    rng_src, rng_plume = _streams(seed)[:2]
    srcs = scenario.plume_sources(scenario.draw_sources(rng_src))
    plume: PuffPlume | SteadyPlume
    if scenario.plume_model == "puff":
        plume = PuffPlume(srcs, scenario.puff, rng_plume)
    else:
        plume = SteadyPlume(srcs, scenario.steady)
    plume.responses = scenario.responses()
    return plume


def scenario_world(name: str, seed: int) -> PlumeModel:
    """The built-in plume of a packaged scenario (or TOML path) for a seed: what
    ``--scenario name`` simulates, as a world for ``--plume`` (same sources, same air)."""
    from oio_slam.sim.scenario import load_scenario

    return build_plume(load_scenario(name), seed)


def pair(seed: int) -> PlumeModel:
    """``--plume oio_slam.sim.world:pair``: the pair scenario's world."""
    return scenario_world("pair", seed)


def trio(seed: int) -> PlumeModel:
    """``--plume oio_slam.sim.world:trio``: the trio scenario's world."""
    return scenario_world("trio", seed)


def distractors(seed: int) -> PlumeModel:
    """``--plume oio_slam.sim.world:distractors``: the distractors scenario's world."""
    return scenario_world("distractors", seed)


class SimClock:
    """Implements :class:`oio_slam.devices.Clock`; sleeping advances the world."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self._now = 0.0

    def now(self) -> float:
        return self._now

    def sleep_until(self, t_s: float) -> None:
        if not math.isfinite(t_s):
            raise ConfigError(f"sleep_until needs a finite time, got {t_s!r}")
        if t_s <= self._now:
            return
        self._world.advance_to(t_s)
        self._now = float(t_s)


class SimWorld:
    """One simulated trial (see module docstring).

    scenario: the setup (default: data/scenarios/default.toml). seed: the trial seed.
    plume: an external PlumeModel or a ``"pkg.module:factory"`` spec (then ``factory(seed)``);
    default builds the scenario's built-in model. Either way it is wrapped in CheckedPlume.
    arm_model: kinematics (default ArmModel.default()).
    """

    def __init__(
        self,
        scenario: Scenario | None = None,
        seed: int = 0,
        *,
        plume: PlumeModel | str | None = None,
        arm_model: ArmModel | None = None,
    ) -> None:
        self.scenario = scenario or default_scenario()
        self.seed = int(seed)
        sc = self.scenario
        _, _, rng_nose, rng_arm = _streams(self.seed)
        if plume is None:
            inner = build_plume(sc, self.seed)
            self.plume = CheckedPlume(inner, name=f"{sc.plume_model} plume", check_outputs=False)
        elif isinstance(plume, str):
            self.plume = load_plume_factory(plume, self.seed)
        else:
            self.plume = CheckedPlume(plume, name=type(plume).__name__)
        src = np.array(self.plume.sources_m, dtype=float)
        self.truth = WorldTruth(target_m=src[0].copy(), sources_m=src.copy())
        self.sensor_kind: str = sc.nose.kind
        if self.plume.multi_compound:
            self.plume.response(self.sensor_kind)  # fails now when the world has none for it

        self.arm_model = arm_model or ArmModel.default()
        p = sc.protocol
        if p.start_q_rad is not None:
            q0 = np.asarray(p.start_q_rad, dtype=float)
        else:
            q0 = np.asarray(self.arm_model.home_q_rad, dtype=float).copy()
            q0[0] = p.start_pan_rad
        self.arm = SimArm(self.arm_model, q0, rng_arm)
        self.dt_s = p.dt_s
        self.preroll_s = p.preroll_s
        self._tick = 0
        # pre-roll: the plume develops for preroll_s with the source open
        sensors0 = self.arm.true_positions()[1:]
        c0 = self.plume.sensed(self.preroll_s, sensors0, self.sensor_kind)
        self.nose = SimNose(sc.nose, sensors0.shape[0], self.dt_s, rng_nose, c0)
        self.clock = SimClock(self)
        self._last_c = c0
        self.first_success_s: float | None = None
        self.min_sensor_distance_m = float(
            np.min(np.linalg.norm(sensors0 - self.truth.target_m, axis=1))
        )
        self._check_success(0.0, sensors0)
        logger.debug(
            "SimWorld seed %d: target %s, %d sources", self.seed, self.truth.target_m, src.shape[0]
        )

    @property
    def t_s(self) -> float:
        """Simulated time of the world grid [s]."""
        return self._tick * self.dt_s

    @property
    def last_concentration_ppm(self) -> np.ndarray:
        """(S,) air concentration at each sensor at the last grid step [ppm] (truth)."""
        return self._last_c.copy()

    def step(self) -> None:
        """One grid step of dt_s: arm, then plume at the new sensor positions, then sensors."""
        self._tick += 1
        t = self._tick * self.dt_s
        self.arm.advance(self.dt_s)
        self.arm.set_time(t)
        sensors = self.arm.true_positions()[1:]
        c = self.plume.sensed(self.preroll_s + t, sensors, self.sensor_kind)
        self.nose.advance(c)
        self._last_c = c
        self._check_success(t, sensors)

    def advance_to(self, t_s: float) -> None:
        """Run grid steps up to the last one at or before t_s."""
        n = int(math.floor(t_s / self.dt_s + 1e-9))
        while self._tick < n:
            self.step()

    def _check_success(self, t_s: float, sensors: np.ndarray) -> None:
        rel = sensors - self.truth.target_m
        d = math.sqrt(float(np.min(np.einsum("ij,ij->i", rel, rel))))
        self.min_sensor_distance_m = min(self.min_sensor_distance_m, d)
        if self.first_success_s is None and d <= self.scenario.protocol.success_radius_m:
            self.first_success_s = t_s

    # ---- truth for scoring -------------------------------------------------------------------
    def true_positions(self) -> np.ndarray:
        """(1 + S, 3) true fingertip then sensor positions now [m]."""
        return self.arm.true_positions()

    def sensor_distance_m(self) -> float:
        """Distance of the nearest sensor to the target now [m]."""
        return float(
            np.min(np.linalg.norm(self.true_positions()[1:] - self.truth.target_m, axis=1))
        )

    def fingertip_distance_m(self) -> float:
        """Distance of the fingertip to the target now [m]."""
        return float(np.linalg.norm(self.true_positions()[0] - self.truth.target_m))

    def close(self) -> None:
        self.arm.close()
        self.nose.close()
