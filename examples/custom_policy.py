"""Plug a new policy into the closed loop.

A policy is any object with ``name``, ``reset(world_t_ee0, rng)`` and ``act(PolicyInput) ->
Command`` (oio_slam.control.policy_base). This one visits a fixed ring of waypoints, keeps
the nose position of the strongest reading, goes back there and declares it: a coverage
baseline in a dozen lines. Run: ``python examples/custom_policy.py``.
"""

from __future__ import annotations

import math

import numpy as np

from oio_slam.app.loop import LoopConfig, Truth, run_trial
from oio_slam.app.pipeline import build_pipeline, workspace_for
from oio_slam.config import TrialConfig, TrialSpec
from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.kinematics import ArmModel
from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import SimWorld


class RingThenBest:
    """Visit ``n_waypoints`` points on a ring, then declare at the strongest reading."""

    name = "ring"

    def __init__(
        self,
        workspace: Workspace,
        radius_m: float = 0.30,
        height_m: float = 0.12,
        n_waypoints: int = 8,
    ) -> None:
        az = np.linspace(workspace.azimuth_min_rad, workspace.azimuth_max_rad, n_waypoints)
        self.waypoints = [
            workspace.clip(np.array([radius_m * math.cos(a), radius_m * math.sin(a), height_m]))
            for a in az
        ]

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        self.i = 0
        self.steps_here = 0  # a waypoint the arm cannot reach is given up after 6 actions
        self.best: tuple[float, np.ndarray] | None = None

    def act(self, inp: PolicyInput) -> Command:
        nose = inp.world_t_sensors.mean(axis=0)
        for o in inp.observations:
            if self.best is None or o.rssi > self.best[0]:
                self.best = (o.rssi, nose.copy())
        self.steps_here += 1
        if self.i < len(self.waypoints):
            target = self.waypoints[self.i]
            if np.linalg.norm(nose - target) < 0.03 or self.steps_here > 6:
                self.i, self.steps_here = self.i + 1, 0
            return Command(target, frame="nose", phase="explore")
        goal = self.best[1] if self.best is not None else nose
        there = np.linalg.norm(nose - goal) < 0.02 or self.steps_here > 6
        return Command(
            goal, frame="nose", phase="return", done=bool(there), declared_position_m=goal
        )


def main(time_limit_s: float = 60.0, seed: int = 0) -> dict:
    """One simulated trial of RingThenBest; returns what the loop measured."""
    arm_model = ArmModel.default()
    scenario = load_scenario("default").with_sensor("mox")
    world = SimWorld(scenario, seed, arm_model=arm_model)
    config = TrialConfig(trial=TrialSpec(algo="sweep", seed=seed))
    pipe = build_pipeline(config, arm_model, with_policy=False)  # frontend + range model
    policy = RingThenBest(workspace_for(arm_model))
    try:
        out = run_trial(
            arm=world.arm,
            nose=world.nose,
            clock=world.clock,
            arm_model=arm_model,
            observe=pipe.observe,
            policy=policy,
            estimator=None,
            config=LoopConfig(time_limit_s=time_limit_s),
            rng=np.random.default_rng(seed),
            truth=Truth(world.truth.target_m, lambda: world.true_positions()[1:]),
        )
    finally:
        world.close()
    d = out.declaration
    return {
        "reason": out.reason,
        "first_pass_s": out.first_pass_s,
        "declared_error_m": None if d is None else d.error_m,
        "declared_success": None if d is None else d.success,
    }


if __name__ == "__main__":
    print(main())
