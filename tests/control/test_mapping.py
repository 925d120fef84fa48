"""MapExplorer: the mapping task's policy seeks, keeps a declaration, then sweeps on."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.control.mapping import MapExplorer, MapExplorerConfig
from oio_slam.control.policy_base import Command, PolicyInput
from oio_slam.errors import ConfigError

SENSORS = np.array([[0.25, -0.05, 0.15], [0.25, -0.03, 0.15]])


class Scripted:
    """A policy that walks +x by 2 cm an action and declares at declare_k (None: never)."""

    name = "scripted"

    def __init__(self, declare_k: int | None = None, step_m: float = 0.02) -> None:
        self.declare_k = declare_k
        self.step_m = step_m
        self.calls = 0

    def reset(self, world_t_ee0, rng) -> None:
        self.calls = 0

    def act(self, inp: PolicyInput) -> Command:
        self.calls += 1
        target = np.array([0.2 + self.step_m * inp.k, 0.0, 0.15])
        if self.declare_k is not None and inp.k >= self.declare_k:
            return Command(target, done=True, declared_position_m=np.array([0.3, -0.1, 0.12]))
        return Command(target, frame="nose", phase="localise")


def _drive(policy: MapExplorer, n: int) -> list[Command]:
    policy.reset(np.array([0.1, 0.3, 0.2]), np.random.default_rng(0))
    return [policy.act(PolicyInput(k, float(k), SENSORS[0], SENSORS)) for k in range(n)]


def test_a_declaration_is_kept_and_the_search_goes_on_as_a_sweep():
    inner = Scripted(declare_k=5)
    cmds = _drive(MapExplorer(inner), 30)
    assert not any(c.done for c in cmds)
    assert [c.phase for c in cmds[:5]] == ["localise"] * 5
    assert all(c.phase == "map" for c in cmds[5:])
    assert inner.calls == 6  # the wrapped policy is not asked once the sweep has taken over
    explorer = MapExplorer(Scripted(declare_k=5))
    _drive(explorer, 8)
    assert len(explorer.declarations) == 1
    t, where = explorer.declarations[0]
    assert t == 5.0
    np.testing.assert_array_equal(where, [0.3, -0.1, 0.12])
    targets = np.array([c.world_t_target for c in cmds[5:]])
    assert np.all(np.isfinite(targets)) and np.ptp(np.arctan2(targets[:, 1], targets[:, 0])) > 0.5


def test_the_sweep_takes_over_after_seek_s_and_after_a_still_policy():
    cmds = _drive(MapExplorer(Scripted(), config=MapExplorerConfig(seek_s=12.0)), 20)
    assert [c.phase for c in cmds].index("map") == 12
    still = _drive(MapExplorer(Scripted(step_m=0.0), config=MapExplorerConfig(still_actions=4)), 10)
    assert [c.phase for c in still].index("map") == 4


@pytest.mark.parametrize("kw", [{"seek_s": -1.0}, {"still_actions": 0}, {"still_m": 0.0}])
def test_bad_configs_are_config_errors(kw):
    with pytest.raises(ConfigError):
        MapExplorerConfig(**kw)
