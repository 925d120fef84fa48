from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.app.loop import LoopConfig, Truth, oracle_time_s, run_trial
from oio_slam.app.pipeline import frontend_config
from oio_slam.control.policy_base import Command, PolicyInput
from oio_slam.errors import ConfigError
from oio_slam.frontend import Frontend
from oio_slam.kinematics import ArmModel, MotionLimits
from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import SimWorld


class GoTo:
    """Scripted policy: send the nose to a fixed point (the oracle when it is the source) and
    declare it once the nose is within 1 cm of it (``declare=False``: never declare)."""

    name = "goto"

    def __init__(self, p, declare=True, declared_position=None):
        self.p = np.asarray(p, float)
        self.declare = declare
        self.declared_position = declared_position

    def reset(self, world_t_ee0, rng):
        pass

    def act(self, inp: PolicyInput) -> Command:
        at = np.linalg.norm(inp.world_t_sensors.mean(axis=0) - self.p) <= 0.01
        return Command(
            self.p,
            frame="nose",
            done=bool(self.declare and at),
            declared_position_m=self.declared_position,
        )


class Still:
    name = "still"

    def reset(self, world_t_ee0, rng):
        self.p = None

    def act(self, inp):
        if self.p is None:
            self.p = inp.world_t_ee.copy()
        return Command(self.p)


class BadTarget(Still):
    name = "bad"

    def act(self, inp):
        return Command(np.array([np.nan, 0.0, 0.0]))


@pytest.fixture(autouse=True)
def _loop_plumes_on_path(monkeypatch):
    """The test worlds (tests/control/loop_plumes.py) load through the --plume protocol."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "control"))


@pytest.fixture(scope="module")
def arm_model():
    return ArmModel.default()


def _run(world, policy, arm_model, **cfg):
    fe = Frontend(frontend_config("mox"))
    truth = Truth(world.truth.target_m, lambda: world.true_positions()[1:])
    return run_trial(
        arm=world.arm,
        nose=world.nose,
        clock=world.clock,
        arm_model=arm_model,
        observe=lambda s: fe.feed_many(s) + fe.flush(),
        policy=policy,
        estimator=None,
        config=LoopConfig(**cfg),
        rng=np.random.default_rng(0),
        truth=truth,
    )


def test_oracle_policy_matches_oracle_time(arm_model):
    world = SimWorld(load_scenario("default"), 3, arm_model=arm_model)
    q0 = world.arm.read().q_rad
    src = world.truth.target_m
    t_oracle = oracle_time_s(arm_model, q0, src, limits=MotionLimits(), success_radius_m=0.10)
    # the base must turn > 180 deg at 10 deg/s: no controller can be faster than that allows
    turn = abs(arm_model.facing_angle(src) - q0[0])
    assert turn > math.pi
    assert t_oracle >= (turn - 0.6) / MotionLimits().v_rad_s
    out = _run(world, GoTo(src), arm_model)
    assert out.success
    # the closed loop re-plans every 1 s from encoder readings: within 1.5 s of the oracle
    assert t_oracle - 0.1 <= out.time_to_localize_s <= t_oracle + 1.5
    assert out.final_distance_m <= 0.10
    assert out.reason == "policy declared the source found"
    d = out.declaration
    assert d is not None and d.success and d.source_index == 0
    assert d.error_m <= 0.01 and d.sensor_distance_m <= 0.10
    assert out.path_length_m > 0.3  # the base turned more than 180 degrees
    assert len(out.decision_ms) == out.n_steps


def test_stalled_policy_ends_with_a_reason(arm_model):
    world = SimWorld(load_scenario("default"), 1, arm_model=arm_model)
    out = _run(world, Still(), arm_model, stall_s=5.0)
    assert not out.success and "stalled" in out.reason
    assert out.n_steps < 10


def test_bad_policy_target_ends_the_trial(arm_model):
    world = SimWorld(load_scenario("default"), 1, arm_model=arm_model)
    out = _run(world, BadTarget(), arm_model)
    assert not out.success and "bad target" in out.reason


@pytest.mark.parametrize(
    "factory,match", [("loop_plumes:failing", "PlumeError"), ("loop_plumes:nan_after", "NaN")]
)
def test_plume_failing_mid_trial_ends_with_reason(arm_model, factory, match):
    world = SimWorld(load_scenario("default"), 1, plume=factory, arm_model=arm_model)
    out = _run(world, GoTo(world.truth.target_m), arm_model)
    assert not out.success
    assert match in out.reason
    assert 4 <= out.n_steps <= 7  # it ran until the plume failed at 5 s of trial time


def test_unreachable_source_times_out_cleanly(arm_model):
    world = SimWorld(load_scenario("default"), 1, plume="loop_plumes:outside", arm_model=arm_model)
    out = _run(world, GoTo(world.truth.target_m), arm_model, time_limit_s=10.0)
    assert not out.success and out.reason == "time limit reached"
    assert out.final_distance_m > 1.5
    assert (
        oracle_time_s(
            arm_model,
            world.arm.read().q_rad,
            world.truth.target_m,
            limits=MotionLimits(),
            success_radius_m=0.10,
        )
        is None
    )


def test_loop_config_validation():
    with pytest.raises(ConfigError):
        LoopConfig(time_limit_s=0)
    with pytest.raises(ConfigError):
        LoopConfig(sensing_period_s=0.1, score_dt_s=0.5)


def test_passing_by_does_not_end_a_trial(arm_model):
    """The paper's first pass is recorded, but only a declaration ends the search."""
    world = SimWorld(load_scenario("default"), 3, arm_model=arm_model)
    out = _run(world, GoTo(world.truth.target_m, declare=False), arm_model, stall_s=5.0)
    assert out.success and out.time_to_localize_s is not None
    assert out.declaration is None and "stalled" in out.reason


def test_declaration_away_from_the_source_is_scored_false(arm_model):
    world = SimWorld(load_scenario("default"), 3, arm_model=arm_model)
    src = world.truth.target_m
    out = _run(world, GoTo(src, declared_position=src + np.array([0.0, 0.0, 0.15])), arm_model)
    d = out.declaration
    assert d is not None and not d.success and d.source_index is None
    assert d.sensor_distance_m <= 0.10 and abs(d.error_m - 0.15) < 1e-9


def test_declaration_scoring_names_the_nearest_source():
    from oio_slam.control.loop import score_declaration

    sources = np.array([[0.3, 0.0, 0.1], [0.0, 0.3, 0.1]])
    truth = Truth(sources[0], lambda: np.array([[0.0, 0.29, 0.1], [0.0, 0.31, 0.1]]), sources)
    d = score_declaration(12.0, sources[1] + [0.02, 0.0, 0.0], None, truth, 0.10)
    assert d.source_index == 1 and d.success is False and d.sigma_m is None
    d = score_declaration(12.0, sources[0], np.diag([4e-4, 1e-4, 1e-4]), truth, 0.10)
    assert d.source_index == 0 and d.success is False  # no sensor at the source
    assert abs(d.sigma_m - 0.02) < 1e-12
    assert score_declaration(1.0, sources[0], None, None, 0.1).success is None


def test_shuffled_readings_come_from_random_earlier_moments():
    from oio_slam.app.loop import ShuffledReadings
    from oio_slam.types import Observation

    def obs(t, i, rssi):
        return Observation(t, i, rssi, 0.1, 0.05, False, 1.0)

    stream = [(obs(float(k), k % 2, -30.0 + k),) for k in range(40)]
    assert ShuffledReadings(np.random.default_rng(1))(()) == ()  # nothing in: nothing out
    sh = ShuffledReadings(np.random.default_rng(1))
    out = [sh(o) for o in stream]
    got = np.array([o[0].rssi for o in out])
    # the slots (time, sensor) are kept; each content is one measured at or before its slot
    assert [(o[0].t_s, o[0].sensor_id) for o in out] == [(s[0].t_s, s[0].sensor_id) for s in stream]
    measured_at = got + 30.0
    assert np.all(measured_at <= np.arange(40)) and np.all(measured_at == np.round(measured_at))
    assert np.mean(measured_at < np.arange(40)) > 0.5  # mostly from another moment
    again = ShuffledReadings(np.random.default_rng(1))
    assert [again(o)[0].rssi for o in stream] == got.tolist()  # seeded: bit for bit
