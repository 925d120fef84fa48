"""Golden replays: each sample log in data/, replayed through the frontend and every estimator,
gives the estimates stored in tests/data/golden_replays.json (a refactoring of the model, the
factors or the estimators must not change them). OIO_SLAM_REGENERATE_GOLDEN=1 rewrites the
file instead, for an intended change of results."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from oio_slam.estimation import ESTIMATORS

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "data" / "golden_replays.json"
LOGS = (
    "trial_isam2_mox_default_seed0",
    "trial_isam2_ec_wide_seed3",
    "trial_isam2_mox_stillair_seed18",
)
RTOL, ATOL = 1e-9, 1e-12  # rounding across platforms; any change of the algorithm is far larger


def _replay(log: str, name: str) -> dict:
    from oio_slam.app.replay import replay
    from oio_slam.io import TrialLogReader

    obs: list[list] = []

    def on_step(k, js, samples, step_obs):
        obs.extend([o.t_s, o.sensor_id, o.rssi, o.range_m, o.range_sigma_m] for o in step_obs)

    res = replay(TrialLogReader(ROOT / "data" / f"{log}.mcap"), name, on_step=on_step)
    est, traj, banks = res.estimator, res.trajectory, res.banks
    return {
        "n_poses": len(traj),
        "final_pose_m": traj[-1][1].matrix().tolist() if traj else None,
        "best_per_step_m": [
            None if b.best() is None else b.best().position_m.tolist() for b in banks
        ],
        "final": [
            {
                "j": lm.j,
                "position_m": lm.position_m.tolist(),
                "covariance_m2": lm.covariance_m2.tolist(),
                "strength": lm.source_strength,
                "n_observations": lm.n_observations,
                "rank": lm.rank,
            }
            for lm in est.bank().landmarks
        ],
        "observations": obs,
    }


def _close(got, want, where: str) -> None:
    if isinstance(want, dict):
        assert set(got) == set(want), where
        for k in want:
            _close(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), (
            f"{where}: length {len(got)} != {len(want)}"
        )
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _close(g, w, f"{where}[{i}]")
    elif isinstance(want, float):
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL, err_msg=where)
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


@pytest.mark.skipif(
    os.environ.get("OIO_SLAM_REGENERATE_GOLDEN") != "1", reason="regenerate on demand"
)
def test_regenerate_golden_replays():
    out = json.loads(GOLDEN.read_text())
    out["replays"] = {f"{log}/{name}": _replay(log, name) for log in LOGS for name in ESTIMATORS}
    GOLDEN.write_text(json.dumps(out, indent=1))


@pytest.mark.parametrize("log", LOGS)
@pytest.mark.parametrize("name", ESTIMATORS)
def test_replay_matches_the_golden_estimates(log, name):
    want = json.loads(GOLDEN.read_text())["replays"][f"{log}/{name}"]
    _close(_replay(log, name), want, f"{log}/{name}")


def test_golden_file_holds_a_landmark_for_every_estimator():
    """The stillair log localises a source with each estimator: the check above is not vacuous."""
    replays = json.loads(GOLDEN.read_text())["replays"]
    for name in ESTIMATORS:
        assert replays[f"trial_isam2_mox_stillair_seed18/{name}"]["final"], name
