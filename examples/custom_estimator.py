"""Plug a new estimator into the closed loop.

An estimator is any object with ``name``, ``add_step(Step)`` and ``bank() -> LandmarkBank``
(oio_slam.estimation.estimator_base). This one keeps a single landmark at the
strength-weighted mean of the sensor positions of the strongest readings seen so far, with
their spread as its covariance: no factor graph, but the same bank the policies, the trial
summary and the recordings read. Run: ``python examples/custom_estimator.py``.
"""

from __future__ import annotations

import numpy as np

from oio_slam.app.loop import LoopConfig, Truth, run_trial
from oio_slam.app.pipeline import build_pipeline
from oio_slam.config import TrialConfig, TrialSpec
from oio_slam.kinematics import ArmModel
from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import SimWorld
from oio_slam.types import Landmark, LandmarkBank, Step


class StrongestReadings:
    """A landmark at the mean sensor position of the ``keep`` strongest readings."""

    name = "strongest"

    def __init__(self, arm_model: ArmModel, keep: int = 5) -> None:
        self.arm_model = arm_model
        self.keep = keep
        self.readings: list[tuple[float, np.ndarray]] = []
        self.t_s = 0.0

    def add_step(self, step: Step) -> None:
        self.t_s = step.t_s
        world_T_ee = step.world_T_ee
        for o in step.observations:
            mount = self.arm_model.ee_T_sensor[o.sensor_id]
            p = np.asarray(world_T_ee.transformFrom(mount.translation()), dtype=float)
            self.readings.append((o.rssi, p))
        self.readings = sorted(self.readings, key=lambda r: -r[0])[: self.keep]

    def bank(self) -> LandmarkBank:
        if len(self.readings) < self.keep:
            return LandmarkBank(self.t_s)
        pts = np.array([p for _, p in self.readings])
        cov = np.cov(pts.T) + 1e-4 * np.eye(3)
        lm = Landmark(0, pts.mean(axis=0), cov, float(self.readings[0][0]), len(pts))
        return LandmarkBank(self.t_s, (lm,))


def main(time_limit_s: float = 60.0, seed: int = 0) -> dict:
    """The sweep baseline steering, our estimator estimating; returns its final landmark."""
    arm_model = ArmModel.default()
    world = SimWorld(load_scenario("default").with_sensor("mox"), seed, arm_model=arm_model)
    pipe = build_pipeline(TrialConfig(trial=TrialSpec(algo="sweep", seed=seed)), arm_model)
    try:
        out = run_trial(
            arm=world.arm,
            nose=world.nose,
            clock=world.clock,
            arm_model=arm_model,
            observe=pipe.observe,
            policy=pipe.policy,
            estimator=StrongestReadings(arm_model),
            config=LoopConfig(time_limit_s=time_limit_s),
            rng=np.random.default_rng(seed),
            truth=Truth(world.truth.target_m, lambda: world.true_positions()[1:]),
        )
    finally:
        world.close()
    return {
        "landmark_error_m": out.landmark_error_m,
        "landmark_sigma_m": out.landmark_sigma_m,
        "first_landmark_s": out.first_landmark_s,
        "reason": out.reason,
    }


if __name__ == "__main__":
    print(main())
