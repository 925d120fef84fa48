"""Shared fixtures for the trial-log tests: a small, seeded, fully populated trial."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from oio_slam.io.log import TrialLogWriter
from oio_slam.types import (
    JointState,
    Landmark,
    LandmarkBank,
    Observation,
    Odometry,
    SensorSample,
    Step,
)


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n) * 1e-3


def make_trial(rng: np.random.Generator, n_steps: int = 50) -> dict[str, list]:
    """Records of a fake trial, every field exercised (NaN, None ticks, empty banks)."""
    out: dict[str, list] = {k: [] for k in ("js", "ss", "obs", "step", "bank", "cmd", "raw")}
    prev = gtsam.Pose3()
    for k in range(n_steps):
        t = 0.01 * k + float(rng.uniform(0, 1e-3))
        q = rng.uniform(-1.5, 1.5, size=5)
        ticks = None if k % 7 == 0 else rng.integers(0, 4096, size=5)
        out["js"].append(JointState(t, q, ticks))
        out["ss"].append(
            SensorSample(
                t,
                int(k % 2),
                "mox" if k % 3 else "ec",
                float(rng.normal()),
                temperature_c=math.nan if k % 5 == 0 else float(rng.uniform(20, 25)),
                humidity_pct=float(rng.uniform(30, 60)),
                t_step_s=float(rng.uniform(0, 1)) if k % 3 == 0 else math.nan,
                step_id=k // 3 if k % 3 == 0 else -1,
            )
        )
        obs = Observation(
            t,
            int(k % 2),
            float(rng.normal()),
            float(rng.uniform(0, 1)),
            float(rng.uniform(0.01, 0.1)),
            bool(k % 4 == 0),
            float(rng.normal()),
            warm=k > 3,
        )
        out["obs"].append(obs)
        pose = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
        odo = None if k == 0 else Odometry(t - 0.01, t, prev.between(pose), _spd(rng, 6))
        out["step"].append(Step(k, t, pose, odo, (obs,) if k % 2 else ()))
        prev = pose
        lms = tuple(
            Landmark(j, rng.normal(size=3), _spd(rng, 3), float(rng.uniform(1, 3)), k + j, rank=r)
            for r, j in enumerate(rng.permutation(3)[: k % 4])
        )
        out["bank"].append(LandmarkBank(t, lms))
        out["cmd"].append((t, rng.normal(size=3), rng.normal(size=5), f"step {k}"))
        out["raw"].append(
            (t, bytes(rng.integers(0, 256, size=int(rng.integers(1, 40)), dtype=np.uint8)))
        )
    return out


def write_trial(path, trial: dict[str, list], *, finish: bool = True, **kw) -> TrialLogWriter:
    w = TrialLogWriter(path, metadata={"algo": "isam2", "seed": 7, "gains": [1.0, 2.5]}, **kw)
    w.write_config({"algo": "isam2", "sensor": "mox", "estimator": {"lag_s": 10.0}})
    w.write_robot("so101", None, calibration={"shoulder_pan": {"homing_offset": 12}})
    w.write_truth(
        np.array([[0.3, 0.1, 0.05], [0.2, -0.1, 0.1]]), {"model": "gaussian", "q_ppm": 40.0}
    )
    for i in range(len(trial["js"])):
        w.write_raw(
            "arm",
            trial["raw"][i][1],
            t_s=trial["raw"][i][0],
            host_time_ns=1_700_000_000_000_000_000 + i,
        )
        w.write_joint_state(trial["js"][i])
        w.write_sensor_sample(trial["ss"][i])
        w.write_observation(trial["obs"][i])
        w.write_step(trial["step"][i])
        w.write_bank(trial["bank"][i])
        t, ft, jt, note = trial["cmd"][i]
        w.write_command(t, world_t_target=ft, joint_target_rad=jt, note=note)
        w.write_true_pose(trial["step"][i].t_s, trial["step"][i].world_T_ee)
    if finish:
        w.write_summary(
            {"algo": "isam2", "success": True, "time_to_localize_s": None, "n_steps": 50}
        )
        w.close()
    return w


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def trial(rng: np.random.Generator) -> dict[str, list]:
    return make_trial(rng)


@pytest.fixture
def trial_writer():
    """write_trial(path, trial, finish=True, **writer_kwargs) -> TrialLogWriter."""
    return write_trial
