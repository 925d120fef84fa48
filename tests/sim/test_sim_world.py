"""SimWorld: determinism, protocol geometry, clock, arm, scenario loading."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from oio_slam.devices import Arm, Clock, Nose
from oio_slam.errors import ConfigError, DeviceError, KinematicsError
from oio_slam.kinematics import ArmModel
from oio_slam.sim.arm import SimArm
from oio_slam.sim.scenario import (
    Scenario,
    builtin_scenarios,
    default_scenario,
    load_scenario,
    scenario_from_toml,
)
from oio_slam.sim.world import SimWorld


@pytest.fixture(scope="module")
def model() -> ArmModel:
    return ArmModel.default()


def _run(world: SimWorld, seconds: float, plan=None):
    """Sleep in 0.1 s steps; plan(k, joint_state) may return a command. Returns the stream."""
    stream, joints = [], []
    for k in range(1, int(round(seconds * 10)) + 1):
        world.clock.sleep_until(0.1 * k)
        js = world.arm.read()
        joints.append((js.t_s, js.q_rad.copy(), js.ticks.copy()))
        stream += world.nose.read()
        if plan is not None:
            q = plan(k, js)
            if q is not None:
                world.arm.command(q)
    return stream, joints


def _sweep(k, js):
    if k == 1:
        q = js.q_rad.copy()
        q[0] = 1.4
        q[1] = 0.3
        return q
    return None


@pytest.mark.parametrize("kind", ["mox", "ec"])
def test_same_seed_gives_bit_identical_streams(model, kind):
    sc = load_scenario("distractors").with_sensor(kind)
    a, ja = _run(SimWorld(sc, 11, arm_model=model), 12.0, _sweep)
    b, jb = _run(SimWorld(sc, 11, arm_model=model), 12.0, _sweep)
    c, _ = _run(SimWorld(sc, 12, arm_model=model), 12.0, _sweep)
    assert len(a) == len(b) == 120
    assert a == b  # frozen dataclasses: field-by-field, floats exactly
    for (ta, qa, ka), (tb, qb, kb) in zip(ja, jb, strict=True):
        assert ta == tb
        np.testing.assert_array_equal(qa, qb)
        np.testing.assert_array_equal(ka, kb)
    assert [s.value for s in a] != [s.value for s in c]


def test_the_odour_world_does_not_depend_on_the_commands(model):
    sc = default_scenario()
    still = SimWorld(sc, 5, arm_model=model)
    moving = SimWorld(sc, 5, arm_model=model)
    _run(still, 5.0)
    _run(moving, 5.0, _sweep)
    np.testing.assert_array_equal(still.truth.sources_m, moving.truth.sources_m)
    pts = np.array([[0.2, -0.2, 0.15], [0.3, -0.25, 0.12]])
    np.testing.assert_array_equal(
        still.plume.concentration(40.0, pts), moving.plume.concentration(40.0, pts)
    )


def test_default_protocol_geometry(model):
    """Start at the pan limit, >= 180 deg of base rotation to a reachable source, off plume."""
    sc = default_scenario()
    assert sc.protocol.time_limit_s == 60.0 and sc.protocol.success_radius_m == 0.10
    assert sc.protocol.preroll_s == 30.0 and sc.nose.sensing_period_s == 1.0
    for seed in range(5):
        w = SimWorld(sc, seed, arm_model=model)
        q0 = w.arm.true_q_rad
        assert q0[0] == pytest.approx(model.lower_rad[0], abs=1e-4)
        assert w.sensor_distance_m() > 0.5
        # reaching forward (IK seeded facing the source) needs >= 180 deg of base rotation;
        # note the URDF also allows folding back over the base (no collision model), which
        # an IK seeded at the start pose may find; see the scenario module docstring
        q_fwd = q0.copy()
        q_fwd[0] = -math.atan2(
            w.truth.target_m[1] - sc.protocol.pan_axis_xy_m[1],
            w.truth.target_m[0] - sc.protocol.pan_axis_xy_m[0],
        )
        ik = model.ik(w.truth.target_m, q_fwd, frame=0)
        assert ik.reached, ik
        assert ik.q_rad[0] - q0[0] >= math.pi
        near = w.truth.target_m + np.array([[0.03, 0.0, 0.0]])
        c_start = w.last_concentration_ppm.max()
        c_near = np.mean(
            [w.plume.concentration(w.preroll_s + 0.05 * i, near)[0] for i in range(1, 41)]
        )
        assert c_start < 0.01 * c_near


def test_oracle_reaches_the_source_within_the_limit(model):
    w = SimWorld(default_scenario(), 2, arm_model=model)
    q_fwd = w.arm.true_q_rad
    q_fwd[0] = 1.4
    ik = model.ik(w.truth.target_m, q_fwd, frame=0)
    w.arm.command(ik.q_rad)
    for k in range(1, 601):
        w.clock.sleep_until(0.1 * k)
        if w.first_success_s is not None:
            break
    assert w.first_success_s is not None
    assert 15.0 < w.first_success_s < w.scenario.protocol.time_limit_s
    assert w.min_sensor_distance_m <= 0.10


def test_clock_and_nose_timing(model):
    w = SimWorld(default_scenario(), 0, arm_model=model)
    assert isinstance(w.clock, Clock) and isinstance(w.nose, Nose) and isinstance(w.arm, Arm)
    w.clock.sleep_until(2.0)
    assert w.clock.now() == 2.0 and w.t_s == pytest.approx(2.0)
    s = w.nose.read()
    assert len(s) == 20 and [x.sensor_id for x in s] == [0] * 10 + [1] * 10
    w.clock.sleep_until(1.0)  # the past: no-op
    assert w.clock.now() == 2.0
    w.clock.sleep_until(2.07)  # between grid points: the grid stops at 2.05
    assert w.clock.now() == 2.07 and w.arm.read().t_s == pytest.approx(2.05)
    with pytest.raises(ConfigError):
        w.clock.sleep_until(float("nan"))


def test_arm_moves_at_the_paper_speed_and_reads_quantised_ticks(model):
    arm = SimArm(model, model.home_q_rad, np.random.default_rng(0))
    q = model.home_q_rad.copy()
    q[0] = 1.0
    arm.command(q)
    for _ in range(20):  # 1 s
        arm.advance(0.05)
    moved = arm.true_q_rad[0] - model.home_q_rad[0]
    assert 0.5 * math.radians(10) < moved <= math.radians(10) + 1e-3
    js = arm.read()
    tick = 2 * math.pi / 4096
    assert js.ticks.dtype.kind == "i"
    np.testing.assert_allclose(js.q_rad / tick, np.round(js.q_rad / tick), atol=1e-9)
    assert np.all(np.abs(js.q_rad - (arm.true_q_rad + arm.bias_rad)) <= tick / 2 + 1e-12)


def test_encoder_bias_is_a_random_walk_with_the_encoder_diffusion(model):
    t_end, finals = 20.0, []
    for seed in range(300):
        arm = SimArm(model, model.home_q_rad, np.random.default_rng(seed))
        for _ in range(40):
            arm.advance(0.5)
        finals.append(arm.bias_rad)
    var = np.var(np.array(finals), axis=0)
    np.testing.assert_allclose(var, model.encoder.drift_variance_rad2_per_s * t_end, rtol=0.25)


def test_servo_tracks_its_encoder_so_drift_moves_the_true_joint(model):
    arm = SimArm(model, model.home_q_rad, np.random.default_rng(1))
    for _ in range(200):
        arm.advance(0.5)
    # at rest the servo holds its encoder value: the truth is off by minus the bias
    np.testing.assert_allclose(arm.true_q_rad, model.home_q_rad - arm.bias_rad, atol=1e-12)
    assert np.abs(arm.bias_rad).max() > 1e-3


def test_bad_commands_and_closed_arm(model):
    arm = SimArm(model, model.home_q_rad, np.random.default_rng(0))
    with pytest.raises(KinematicsError):
        arm.command(np.zeros(4))
    with pytest.raises(KinematicsError):
        arm.command(np.array([0.0, np.nan, 0, 0, 0]))
    arm.command(np.full(5, 10.0))  # clipped to the limits on the arm side
    np.testing.assert_allclose(arm.target_rad, model.upper_rad)
    arm.close()
    with pytest.raises(DeviceError):
        arm.read()


def test_builtin_scenarios_load_and_validate():
    assert {"default", "distractors", "steady"} <= set(builtin_scenarios())
    for name in builtin_scenarios():
        sc = load_scenario(name)
        assert isinstance(sc, Scenario)
    d = load_scenario("distractors")
    assert len(d.sources) == 3 and d.sources[0].name == "target"
    assert all(s.response_mox < 1 and s.response_ec < s.response_mox for s in d.sources[1:])
    assert default_scenario("ec").nose.kind == "ec"
    # the TOML default equals the dataclass default, so the file documents the code
    assert load_scenario("default") == Scenario()


def test_distractor_weights_follow_the_sensor_kind(model):
    sc = load_scenario("distractors")
    wm = SimWorld(sc.with_sensor("mox"), 0, arm_model=model)
    we = SimWorld(sc.with_sensor("ec"), 0, arm_model=model)
    np.testing.assert_array_equal(wm.truth.sources_m, we.truth.sources_m)
    np.testing.assert_allclose(wm.plume.response("mox"), [1.0, 0.4, 0.3])
    np.testing.assert_allclose(we.plume.response("ec"), [1.0, 0.15, 0.1])
    # what the sensors read: each source's compound weighted by the kind's response
    pts = np.array([[0.2, -0.2, 0.15], [0.3, 0.0, 0.12]])
    cols = wm.plume.concentrations(45.0, pts)
    np.testing.assert_allclose(wm.plume.sensed(45.0, pts, "mox"), cols @ [1.0, 0.4, 0.3])


def test_steady_scenario_runs(model):
    w = SimWorld(load_scenario("steady"), 0, arm_model=model)
    np.testing.assert_allclose(w.truth.target_m[2], 0.15)
    stream, _ = _run(w, 2.0)
    assert len(stream) == 20


@pytest.mark.parametrize(
    "text, match",
    [
        ("bogus = 1", "unknown key"),
        ("[protocol]\ntime_limit_s = -5", "time_limit_s"),
        ("[nose]\nkind = 'pid'", "kind"),
        ("[[sources]]\nradius_m = [0.4, 0.2]", "radius_m"),
        ("sources = []", "at least one source"),
        ("[nose]\nsample_period_s = 0.07", "divide"),
        ("[protocol\n", "not valid TOML"),
        ("[puff]\nwind_mps = 'east'", "wind_mps"),
    ],
)
def test_bad_scenarios_raise_config_error(text, match):
    with pytest.raises(ConfigError, match=match):
        scenario_from_toml(text)


def test_scenario_file_path_and_missing_name(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text("name = 'mine'\n[protocol]\ntime_limit_s = 30\n[nose]\nkind = 'ec'\n")
    sc = load_scenario(p)
    assert sc.name == "mine" and sc.protocol.time_limit_s == 30.0 and sc.sensor == "ec"
    assert dataclasses.replace(sc, name="x").name == "x"
    with pytest.raises(ConfigError, match="no built-in scenario"):
        load_scenario("nope")
    with pytest.raises(ConfigError, match="does not exist"):
        load_scenario(tmp_path / "missing.toml")


def test_build_plume_is_the_worlds_plume(model):
    from oio_slam.sim.world import build_plume

    sc = load_scenario("distractors")
    w = SimWorld(sc, 9, arm_model=model)
    alone = build_plume(sc, 9)
    np.testing.assert_array_equal(alone.sources_m, w.truth.sources_m)
    pts = np.array([[0.2, -0.2, 0.15], [0.4, 0.1, 0.12]])
    np.testing.assert_array_equal(alone.concentration(45.0, pts), w.plume.concentration(45.0, pts))


def test_toml_reaches_the_shared_physics_params():
    sc = scenario_from_toml(
        "[nose]\nkind = 'ec'\n[nose.mox.params]\nr0_ohm = 30000\n"
        "topology = 'low_side'\n[nose.ec.params]\nn_electrons = 1\n"
        "[puff]\nrelease_hz = 5\n"
    )
    assert sc.nose.mox.params.r0_ohm == 30000.0 and sc.nose.mox.params.topology == "low_side"
    assert sc.nose.ec.params.n_electrons == 1 and sc.puff.release_hz == 5.0
    with pytest.raises(ConfigError, match="n_electrons"):
        scenario_from_toml("[nose.ec.params]\nn_electrons = 0\n")
