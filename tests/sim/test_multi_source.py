"""Worlds of several sources: the pair / trio scenarios, compounds through the world protocol
(``concentrations`` and ``responses``), and the scenarios' worlds as ``--plume`` factories."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.errors import ConfigError, PlumeError
from oio_slam.kinematics import ArmModel
from oio_slam.sim.plumes import PlumeSource, PuffPlume, SteadyPlume
from oio_slam.sim.scenario import load_scenario, scenario_from_toml
from oio_slam.sim.world import SimWorld, build_plume


@pytest.fixture(scope="module")
def model() -> ArmModel:
    return ArmModel.default()


def _pairwise(src: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(src[:, None, :] - src[None, :, :], axis=2)
    return d[np.triu_indices(len(src), k=1)]


@pytest.mark.parametrize("name, k", [("pair", 2), ("trio", 3)])
def test_pair_and_trio_keep_their_separation_and_vary_per_seed(name, k):
    sc = load_scenario(name)
    assert sc.protocol.time_limit_s == 120.0 and sc.separation_m == (0.12, 0.30)
    draws = [build_plume(sc, seed).sources_m for seed in range(12)]
    for src in draws:
        assert src.shape == (k, 3)
        d = _pairwise(src)
        assert np.all(d >= 0.12) and np.all(d <= 0.30), d
    assert len({tuple(np.round(s.ravel(), 9)) for s in draws}) == len(draws)
    np.testing.assert_array_equal(build_plume(sc, 5).sources_m, draws[5])
    # one compound: every vial is sensed alike
    assert all(np.all(w == 1.0) for w in sc.responses().values())


def test_an_infeasible_separation_is_a_config_error():
    text = """
separation_m = [0.5, 0.6]
[[sources]]
radius_m = [0.3, 0.3]
azimuth_rad = [-1.0, -1.0]
[[sources]]
radius_m = [0.3, 0.3]
azimuth_rad = [-0.9, -0.9]
"""
    sc = scenario_from_toml(text)
    with pytest.raises(ConfigError, match="separation_m"):
        sc.draw_sources(np.random.default_rng(0))
    with pytest.raises(ConfigError, match="separation_m"):
        scenario_from_toml("separation_m = [0.3, 0.1]")


def _sources(weights):
    pos = ((0.2, -0.2, 0.15), (0.3, 0.0, 0.12), (0.1, 0.2, 0.1))
    return tuple(
        PlumeSource(position_m=p, emission_ppm_m3_s=0.01, weight=w)
        for p, w in zip(pos, weights, strict=False)
    )


def test_builtin_plumes_give_one_column_per_compound():
    pts = np.random.default_rng(1).uniform([-0.1, -0.4, 0.05], [0.5, 0.3, 0.3], (40, 3))
    w = np.array([1.0, 0.4, 0.3])
    for make in (
        lambda s: PuffPlume(s, None, np.random.default_rng(4)),
        lambda s: SteadyPlume(s),
    ):
        plume = make(_sources(w))
        plume.concentration(20.0, pts[:1])  # advance the puffs
        cols = plume.concentrations(20.0, pts)
        assert cols.shape == (40, 3) and np.all(cols >= 0) and np.all(cols.max(axis=0) > 0)
        np.testing.assert_allclose(plume.concentration(20.0, pts), cols @ w, rtol=1e-12)
        # a source's column is that source alone
        alone = make(_sources(w)[1:2])
        alone.concentration(20.0, pts[:1])
        if isinstance(plume, SteadyPlume):
            np.testing.assert_allclose(alone.concentrations(20.0, pts)[:, 0], cols[:, 1])


class TwoCompounds:
    """An external world of two compounds with fixed air: 1 ppm of A and 2 ppm of B."""

    def __init__(self, responses=None, bad_shape=False):
        self.sources_m = np.array([[0.2, -0.2, 0.15], [0.3, 0.0, 0.12]])
        if responses is not None:
            self.responses = responses
        self.bad_shape = bad_shape

    def concentration(self, t_s, points_m):
        return np.full(len(points_m), 3.0)

    def concentrations(self, t_s, points_m):
        n = len(points_m)
        return np.zeros((n, 3)) if self.bad_shape else np.tile([1.0, 2.0], (n, 1))


def test_the_simulator_applies_each_sensor_kinds_response(model):
    world = TwoCompounds({"mox": [1.0, 0.5], "ec": [1.0, 0.0]})
    mox = SimWorld(load_scenario("default").with_sensor("mox"), 0, plume=world, arm_model=model)
    ec = SimWorld(
        load_scenario("default").with_sensor("ec"), 0, plume=TwoCompounds(world.responses)
    )
    np.testing.assert_allclose(mox.last_concentration_ppm, 2.0)
    np.testing.assert_allclose(ec.last_concentration_ppm, 1.0)
    # no responses: one compound per column, unit responses
    unit = SimWorld(load_scenario("default"), 0, plume=TwoCompounds(), arm_model=model)
    np.testing.assert_allclose(unit.last_concentration_ppm, 3.0)


@pytest.mark.parametrize(
    "world, match",
    [
        (TwoCompounds({"mox": [1.0, 0.5]}), "no entry for sensor kind 'ec'"),
        (TwoCompounds({"ec": [1.0]}), "1 values for 2 sources"),
        (TwoCompounds({"ec": [1.0, -1.0]}), ">= 0"),
        (TwoCompounds(bad_shape=True), "concentrations returned shape"),
    ],
)
def test_bad_compound_worlds_fail_with_a_plume_error(model, world, match):
    with pytest.raises(PlumeError, match=match):
        SimWorld(load_scenario("default").with_sensor("ec"), 0, plume=world, arm_model=model)


@pytest.mark.parametrize("name", ["pair", "trio", "distractors"])
def test_the_scenarios_worlds_work_through_plume(model, name):
    sc = load_scenario(name).with_sensor("ec")
    native = SimWorld(sc, 3, arm_model=model)
    plugged = SimWorld(sc, 3, plume=f"oio_slam.sim.world:{name}", arm_model=model)
    np.testing.assert_array_equal(plugged.truth.sources_m, native.truth.sources_m)
    for _ in range(40):
        native.step()
        plugged.step()
    np.testing.assert_array_equal(plugged.last_concentration_ppm, native.last_concentration_ppm)
