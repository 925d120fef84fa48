"""The Policy contract (oio_slam.control.Policy), run against every policy.

A subclass provides the ``policy`` fixture (a fresh policy) and ``uses_bank`` (whether it
steers by an estimator's landmark bank, which the loop then passes in every PolicyInput).
The flat field is a world without odour: every sensor reads the range model's floor, the
rssi of zero concentration, and no landmark ever appears. The fingertip goes where each
command sends it (IK of the arm model, as the closed loop does; one descent, no restarts).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.control.policy_base import Command, Policy, PolicyInput
from oio_slam.kinematics import ArmModel
from oio_slam.models.rssi import RssiModel
from oio_slam.types import LandmarkBank, Observation

#: actions of one flat-field trial: the default protocol's 60 s at one action per second
FLAT_ACTIONS = 60
SENSING_PERIOD_S = 1.0


def flat_observations(t_s: float, n_sensors: int, model: RssiModel) -> tuple[Observation, ...]:
    """One action's observations with no odour: each sensor at the floor's rssi."""
    rssi = 10.0 * math.log10(model.floor_ppm)
    r = model.range_from_rssi(rssi)
    return tuple(
        Observation(
            t_s=t_s,
            sensor_id=i,
            rssi=rssi,
            range_m=r.range_m,
            range_sigma_m=r.sigma_m,
            bout=False,
            value=1.0,
            warm=True,
        )
        for i in range(n_sensors)
    )


def _finite3(x: object) -> bool:
    a = np.asarray(x, dtype=float)
    return a.shape == (3,) and bool(np.all(np.isfinite(a)))


class PolicyContract:
    """Base class of the Policy contract tests; subclasses name themselves ``Test...``."""

    #: the policy steers by the estimator's bank (the loop passes a LandmarkBank, else None)
    uses_bank: bool = False

    @pytest.fixture
    def policy(self) -> Policy:
        raise NotImplementedError("a contract subclass provides the policy fixture")

    @pytest.fixture
    def range_model(self) -> RssiModel:
        raise NotImplementedError("a contract subclass provides the range model")

    def _input(self, k: int, positions: np.ndarray, model: RssiModel) -> PolicyInput:
        t = k * SENSING_PERIOD_S
        obs = flat_observations(t, positions.shape[0] - 1, model) if k > 0 else ()
        bank = LandmarkBank(t_s=t) if self.uses_bank else None
        return PolicyInput(k, t, positions[0], positions[1:], obs, bank)

    def _check_command(self, policy: Policy, cmd: object) -> None:
        assert isinstance(cmd, Command), f"{policy.name}: act returned {type(cmd).__name__}"
        assert _finite3(cmd.world_t_target), f"{policy.name}: target {cmd.world_t_target!r}"
        assert isinstance(cmd.phase, str), f"{policy.name}: phase {cmd.phase!r}"
        assert isinstance(cmd.frame, str | int)
        if cmd.done and cmd.declared_position_m is not None:
            assert _finite3(cmd.declared_position_m), cmd.declared_position_m
        if cmd.declared_covariance_m2 is not None:
            c = np.asarray(cmd.declared_covariance_m2, dtype=float)
            assert c.shape == (3, 3) and np.all(np.isfinite(c)), c

    def test_is_a_policy(self, policy):
        assert isinstance(policy, Policy)
        assert isinstance(policy.name, str) and policy.name

    def test_reset_then_act_gives_a_finite_command(self, policy, arm_model, range_model):
        positions = arm_model.positions(arm_model.home_q_rad)
        policy.reset(positions[0], np.random.default_rng(0))
        cmd = policy.act(self._input(0, positions, range_model))
        self._check_command(policy, cmd)

    def test_no_declaration_on_a_flat_field(self, policy, arm_model: ArmModel, range_model):
        q = arm_model.home_q_rad.copy()
        positions = arm_model.positions(q)
        policy.reset(positions[0], np.random.default_rng(1))
        for k in range(FLAT_ACTIONS):
            cmd = policy.act(self._input(k, positions, range_model))
            self._check_command(policy, cmd)
            assert not cmd.done, (
                f"{policy.name} declared the source at action {k} of a field with no odour "
                f"(at {cmd.declared_position_m}, phase {cmd.phase!r}, note {cmd.note!r})"
            )
            target = np.asarray(cmd.world_t_target, dtype=float)
            q = arm_model.ik(target, q, frame=cmd.frame, restarts=0).q_rad
            positions = arm_model.positions(q)

    def test_reset_starts_over(self, policy, arm_model, range_model):
        """Two trials from the same start and seed give the same first commands."""
        positions = arm_model.positions(arm_model.home_q_rad)
        runs = []
        for _ in range(2):
            policy.reset(positions[0], np.random.default_rng(2))
            cmds = [policy.act(self._input(k, positions, range_model)) for k in range(3)]
            runs.append(np.array([c.world_t_target for c in cmds], dtype=float))
        np.testing.assert_allclose(runs[0], runs[1], atol=1e-12)
