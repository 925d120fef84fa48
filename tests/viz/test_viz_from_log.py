"""A trial log (MCAP) drawn in rerun: log_trial / log_trial_to_rrd / the `view` command."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.app.view import view
from oio_slam.errors import ConfigError
from oio_slam.io import TrialLogWriter
from oio_slam.types import JointState, Landmark, LandmarkBank, Observation, SensorSample
from oio_slam.viz import TrialViz, VizConfig, log_trial, log_trial_to_rrd


def _log(path, rng, n=40, truth=True):
    with TrialLogWriter(path, metadata={"algo": "isam2"}) as w:
        if truth:
            w.write_truth(np.array([[0.25, 0.05, 0.05]]))
        for k in range(n):
            t = 0.05 * k
            q = rng.uniform(-0.5, 0.5, 5)
            if k == 7:
                q[2] = math.nan  # a bad reading: skipped by the viewer, not a crash
            w.write_joint_state(JointState(t, q))
            w.write_sensor_sample(SensorSample(t, 0, "mox", 1.0 + 0.01 * k))
            w.write_observation(Observation(t, 0, -3.0, 0.3, 0.05, k % 4 == 0, 2.0))
            w.write_bank(
                LandmarkBank(
                    t, (Landmark(0, np.array([0.25, 0.05, 0.05]), np.eye(3) * 1e-4, 1.0, k),)
                )
            )
            w.write_command(t, world_t_target=np.array([0.2, 0.0, 0.1]))


def test_log_trial_draws_every_valid_joint_state(tmp_path, rng):
    from oio_slam.io import TrialLogReader

    p = tmp_path / "t.mcap"
    _log(p, rng)
    viz = TrialViz(VizConfig(memory=True, urdf_meshes=False, batch_steps=8))
    n = log_trial(TrialLogReader(p), viz)
    viz.close()
    assert n == 39
    assert len(viz.memory.drain_as_bytes()) > 10_000


def test_log_trial_to_rrd_and_view_command(tmp_path, rng, capsys):
    p = tmp_path / "t.mcap"
    _log(p, rng, truth=False)
    out = tmp_path / "t.rrd"
    assert log_trial_to_rrd(p, out, urdf_meshes=False) == 39
    assert out.stat().st_size > 10_000
    out2 = tmp_path / "v.rrd"
    assert view(p, rrd=out2, meshes=False) == 0
    assert out2.stat().st_size > 10_000 and "39 joint states" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="nothing to do"):
        view(p)
