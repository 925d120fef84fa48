"""The mapping task's policy: map every source in the time budget instead of declaring one.

:class:`MapExplorer` wraps a source-seeking policy. It lets the policy seek until the policy
declares a source, holds still for ``still_actions`` actions, or has sought for ``seek_s``:
the first source is then as well observed as the policy would have it, and a declaration is
kept (``declarations``), not obeyed. From then on the nose runs the exploration sweep over
the workspace (:class:`~oio_slam.control.sweep.ExplorationSweep`) so that the other sources
are sensed too, and the policy never ends the trial: the mapping task always runs to its time limit,
and what it is scored on is the estimator's final landmark bank.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from oio_slam.control.policy_base import Command, Policy, PolicyInput, Workspace
from oio_slam.control.sweep import ExplorationSweep, SweepPattern
from oio_slam.errors import ConfigError


@dataclass(frozen=True, slots=True, kw_only=True)
class MapExplorerConfig:
    """still_actions: the wrapped policy's target moving less than still_m [m] for this many
    actions in a row hands over to the sweep, as a declaration does. seek_s: trial time [s]
    after which the sweep takes over in any case (a third of the pair scenario's 120 s).
    pattern: the sweep."""

    seek_s: float = 40.0
    still_actions: int = 10
    still_m: float = 5e-3
    pattern: SweepPattern = field(default_factory=SweepPattern)

    def __post_init__(self) -> None:
        if not (isinstance(self.still_actions, int) and self.still_actions >= 1):
            raise ConfigError(
                f"MapExplorerConfig.still_actions must be an integer >= 1, "
                f"got {self.still_actions!r}"
            )
        if not (math.isfinite(self.seek_s) and self.seek_s >= 0):
            raise ConfigError(f"MapExplorerConfig.seek_s must be >= 0, got {self.seek_s!r}")
        if not self.still_m > 0:
            raise ConfigError(f"MapExplorerConfig.still_m must be > 0, got {self.still_m!r}")


class MapExplorer:
    """Seek with the wrapped policy, then sweep to the time limit (see the module docstring).

    declarations: (t_s, position_m (3,)) of each declaration the wrapped policy made.
    """

    def __init__(
        self,
        inner: Policy,
        workspace: Workspace | None = None,
        config: MapExplorerConfig | None = None,
    ) -> None:
        self.inner = inner
        self.name = f"map:{inner.name}"
        self.config = config or MapExplorerConfig()
        self.workspace = workspace or Workspace()
        self._sweep = ExplorationSweep(self.config.pattern, self.workspace)
        self.phase = "seek"
        self.declarations: list[tuple[float, np.ndarray]] = []
        self._last_target: np.ndarray | None = None
        self._still = 0

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        self.inner.reset(world_t_ee0, rng)
        self._sweep.reset(world_t_ee0)
        self.phase = "seek"
        self.declarations = []
        self._last_target = None
        self._still = 0

    def _sweep_command(self, inp: PolicyInput, note: str) -> Command:
        nose = np.asarray(inp.world_t_sensors, dtype=float).mean(axis=0)
        return Command(self._sweep.next_target(inp.k, nose), frame="nose", note=note, phase="map")

    def act(self, inp: PolicyInput) -> Command:
        if self.phase == "seek" and inp.t_s >= self.config.seek_s:
            self.phase = "map"
            self._sweep.restart()
        if self.phase == "map":
            return self._sweep_command(inp, f"map sweep lap {self._sweep.lap}")
        cmd = self.inner.act(inp)
        if cmd.done:
            where = cmd.declared_position_m
            if where is None:
                where = np.asarray(inp.world_t_sensors, dtype=float).mean(axis=0)
            self.declarations.append((inp.t_s, np.asarray(where, dtype=float).copy()))
            self.phase = "map"
            self._sweep.restart()
            return self._sweep_command(inp, f"{self.inner.name} declared: map sweep")
        target = np.asarray(cmd.world_t_target, dtype=float)
        moved = (
            self._last_target is None
            or float(np.linalg.norm(target - self._last_target)) > self.config.still_m
        )
        self._still = 0 if moved else self._still + 1
        self._last_target = target
        if self._still >= self.config.still_actions:
            self.phase = "map"
            self._sweep.restart()
            return self._sweep_command(inp, f"{self.inner.name} held still: map sweep")
        return cmd
