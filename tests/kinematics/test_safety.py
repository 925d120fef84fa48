"""The safety checks of commanded targets: the table, self-collision, vials, the workspace box,
the straight path to a target, and the GuardedArm that holds instead of sending a refused one."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from oio_slam.config import SafetyConfig, TrialConfig, TrialSpec, read_trial_config
from oio_slam.errors import ConfigError, KinematicsError
from oio_slam.kinematics import ArmModel
from oio_slam.kinematics.safety import GuardedArm, SafetyChecker
from oio_slam.sim.arm import SimArm

#: (shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll) [rad] on the SO-101
THROUGH_TABLE = np.array([0.0, 0.64, 0.0, 0.0, 0.0])  # sensors 5 cm below the table top
BOARDS_INTO_TABLE = np.array([0.0, 0.0, 0.0, 1.6, 0.0])  # wrist bent down: boards under it
FOLDED = np.array([0.0, 0.0, 1.69, -1.6, 0.0])  # elbow folded shut: forearm into shoulder
REACH_DOWN = np.array([0.0, 0.3, 0.0, 0.3, 0.0])  # a normal reach forward and down


@pytest.fixture(scope="module")
def arm_model() -> ArmModel:
    return ArmModel.default()


@pytest.fixture(scope="module")
def checker(arm_model) -> SafetyChecker:
    return SafetyChecker(arm_model)


def test_home_and_a_normal_reach_pass(checker, arm_model):
    assert checker.check(arm_model.home_q_rad).ok
    assert checker.check(REACH_DOWN).ok
    assert checker.check_move(arm_model.home_q_rad, REACH_DOWN).ok


def test_a_target_through_the_table_is_refused(checker, arm_model):
    v = checker.check(THROUGH_TABLE)
    assert not v.ok and "below the table" in v.reason
    np.testing.assert_allclose(v.q_rad, THROUGH_TABLE)
    # the sensor boards' capsules touch the table before any joint origin or sensor does
    bent = checker.check(BOARDS_INTO_TABLE)
    assert not bent.ok and "table" in bent.reason
    # without a table the same targets are fine (what refused them was the table)
    free = SafetyChecker(arm_model, SafetyConfig(table=False, workspace_min_m=(-1, -1, -1)))
    assert free.check(THROUGH_TABLE).ok and free.check(BOARDS_INTO_TABLE).ok


def test_a_target_that_folds_the_arm_into_itself_is_refused(checker, arm_model):
    v = checker.check(FOLDED)
    assert not v.ok and "self-collision" in v.reason
    assert SafetyChecker(arm_model, SafetyConfig(self_collision=False)).check(FOLDED).ok


def test_a_declared_vial_refuses_a_reach_into_it(arm_model):
    nose = arm_model.point(REACH_DOWN, "nose")
    below = (nose[0], nose[1], nose[2] + 0.03)  # the nose would sit 3 cm inside the vial
    v = SafetyChecker(arm_model, SafetyConfig(vials_m=(below,))).check(REACH_DOWN)
    assert not v.ok and "vial 0" in v.reason
    # a vial elsewhere on the table is no obstacle; vials_m wins over the caller's vials
    aside = SafetyChecker(arm_model, SafetyConfig(vials_m=((-0.2, 0.3, 0.1),)), vials_m=[below])
    assert aside.check(REACH_DOWN).ok


def test_the_workspace_box_bounds_every_point_of_the_arm(arm_model):
    tight = SafetyChecker(
        arm_model,
        SafetyConfig(workspace_min_m=(-0.3, -0.3, -0.05), workspace_max_m=(0.3, 0.3, 0.5)),
    )
    v = tight.check(arm_model.home_q_rad)  # the sensors reach 0.49 m forward at home
    assert not v.ok and "workspace box" in v.reason
    wide = SafetyChecker(
        arm_model,
        SafetyConfig(workspace_min_m=(-0.6, -0.3, -0.05), workspace_max_m=(0.6, 0.3, 0.5)),
    )
    assert wide.check(arm_model.home_q_rad).ok


def test_the_path_to_a_target_is_checked_not_only_the_target(arm_model):
    # both ends are clear of the vial; turning the base from one to the other sweeps the
    # sensor boards through it
    nose = arm_model.point(REACH_DOWN, "nose")
    vial = SafetyConfig(vials_m=((nose[0], nose[1], nose[2] + 0.03),))
    a, b = REACH_DOWN.copy(), REACH_DOWN.copy()
    a[0], b[0] = -0.6, 0.6
    c = SafetyChecker(arm_model, vial)
    assert c.check(a).ok and c.check(b).ok
    v = c.check_move(a, b)
    assert not v.ok and v.reason.startswith("on the way to the target") and "vial" in v.reason
    target_only = SafetyChecker(arm_model, dataclasses.replace(vial, path_step_rad=0.0))
    assert target_only.check_move(a, b).ok


def test_disabled_checks_pass_everything(arm_model):
    off = SafetyChecker(arm_model, SafetyConfig(enabled=False))
    assert off.check(THROUGH_TABLE).ok and off.check_move(FOLDED, THROUGH_TABLE).ok


def test_a_guarded_arm_holds_instead_of_sending_a_refused_target(arm_model, checker):
    sim = SimArm(arm_model, arm_model.home_q_rad, np.random.default_rng(0))
    arm = GuardedArm(sim, checker)
    here = arm.read().q_rad
    arm.command(REACH_DOWN)
    np.testing.assert_allclose(sim.target_rad, REACH_DOWN)
    assert arm.refusals == 0
    arm.command(THROUGH_TABLE)
    assert arm.refusals == 1 and "table" in arm.last_refusal.reason
    np.testing.assert_allclose(sim.target_rad, here)  # held where it last read, not clipped
    assert sim.n_commands == 2
    n = checker.n_checks
    arm.command(here)  # a hold where it last read is sent without a check
    assert sim.n_commands == 3 and checker.n_checks == n and arm.refusals == 1
    with pytest.raises(KinematicsError):  # bad targets keep the arm's own error contract
        arm.command(np.array([np.nan, 0, 0, 0, 0]))
    assert arm.refusals == 1
    arm.close()


def test_the_safety_table_is_validated():
    with pytest.raises(ConfigError, match="workspace_min_m"):
        SafetyConfig(workspace_min_m=(0.0, 0.0, 0.0), workspace_max_m=(1.0, -1.0, 1.0))
    with pytest.raises(ConfigError, match="vials_m"):
        SafetyConfig(vials_m=((0.1, 0.2),))
    with pytest.raises(ConfigError, match="tool_radius_m"):
        SafetyConfig(tool_radius_m=-0.01)
    with pytest.raises(ConfigError, match="table_z_m"):
        SafetyConfig(table_z_m=float("nan"))
    with pytest.raises(ConfigError, match="table must be true or false"):
        SafetyConfig(table=1)  # type: ignore[arg-type]


def test_a_trial_file_sets_the_safety_table(tmp_path):
    p = tmp_path / "trial.toml"
    p.write_text("[safety]\ntable_z_m = 0.02\nvials_m = [[0.1, -0.3, 0.12]]\n")
    cfg = read_trial_config(p)
    s = cfg.safety_config()
    assert s.table_z_m == 0.02 and s.vials_m == ((0.1, -0.3, 0.12),)
    p.write_text("[safety]\ntable_height = 0.02\n")
    with pytest.raises(ConfigError, match=r"\[safety\].*unknown key.*table_z_m"):
        read_trial_config(p)
    p.write_text("[safety]\nvials_m = [[0.1, 0.2]]\n")
    with pytest.raises(ConfigError, match="vials_m"):
        read_trial_config(p)


def test_a_trial_config_pickles_with_its_tables():
    cfg = TrialConfig(trial=TrialSpec(seed=3), safety={"table_z_m": 0.01}, loop={"stall_s": 9.0})
    back = pickle.loads(pickle.dumps(cfg))
    assert back.trial == cfg.trial and dict(back.safety) == {"table_z_m": 0.01}
    assert dict(back.loop) == {"stall_s": 9.0}


def test_a_normal_trial_has_no_refusals_and_a_vial_in_the_way_is_refused():
    from oio_slam.app.trial import run_sim_trial

    spec = TrialSpec(algo="gradient", seed=1, time_limit_s=30.0)
    normal = run_sim_trial(TrialConfig(trial=spec))
    assert normal["safety_refusals"] == 0  # checked (0, not None) and nothing refused
    # the same trial with a vial standing under the source: the seeker reaches into it
    vial = run_sim_trial(TrialConfig(trial=spec, safety={"vials_at_sources": True}))
    assert vial["safety_refusals"] > 0
    off = run_sim_trial(TrialConfig(trial=spec, safety={"enabled": False}))
    assert off["safety_refusals"] is None
    assert off["n_steps"] == normal["n_steps"] and off["success"] == normal["success"]
