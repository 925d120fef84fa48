"""TrialViz over a memory recording or a .rrd in tmp_path (never a viewer)."""

from __future__ import annotations

import argparse
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from oio_slam.errors import ConfigError, ModelError
from oio_slam.types import Landmark, LandmarkBank, Observation, SensorSample
from oio_slam.viz import TrialViz, VizConfig, add_rerun_args, plane_grid, so101_urdf_path


def _fill(v: TrialViz, rng: np.random.Generator, n: int = 30) -> None:
    v.log_truth(np.array([[0.3, 0.1, 0.05]]))
    for k in range(n):
        t = 0.05 * k
        v.log_step(k, t, rng.uniform(-1, 1, 5), rng.normal(size=(3, 3)) * 0.1)
        v.log_sample(SensorSample(t, k % 2, "mox", 1.0 + 0.01 * k))
        v.log_observation(Observation(t, k % 2, -3.0 + 0.01 * k, 0.3, 0.05, k % 5 == 0, 2.0))
        A = rng.normal(size=(3, 3)) * 0.01
        v.log_bank(
            LandmarkBank(
                t,
                (
                    Landmark(0, np.array([0.3, 0.1, 0.05]), A @ A.T, 1.0, k, 0),
                    Landmark(1, np.array([0.2, 0.0, 0.05]), 2 * A @ A.T, 1.0, k, 1),
                ),
            ),
            k,
        )
        v.log_command(t, np.array([0.25, 0.0, 0.1]), k)
    pts = plane_grid((0.0, 0.5), (-0.3, 0.3), 0.05, 10)
    v.log_plume_slice(0.0, pts, np.exp(-np.sum((pts - [0.3, 0.1, 0.05]) ** 2, axis=1) / 0.01))
    v.log_belief_spheres(1.0, np.zeros((2, 3)), np.array([0.1, 0.2]))
    v.log_bank(LandmarkBank(2.0, ()), n)  # an empty bank clears the ellipsoids


def test_memory_recording_gets_data(rng):
    v = TrialViz(VizConfig(memory=True, urdf_meshes=False, batch_steps=7))
    v.log_arm()
    before = len(v.memory.drain_as_bytes())
    _fill(v, rng)
    v.close()
    assert before > 0
    assert len(v.memory.drain_as_bytes()) > 10_000
    v.close()  # idempotent


def test_buffers_are_sent_on_flush(rng):
    v = TrialViz(VizConfig(memory=True, urdf_meshes=False, batch_steps=1000))
    v.log_arm()
    _fill(v, rng, n=5)
    assert v._steps and any(ts for ts, _ in v._scalars.values())
    v.flush()
    assert not v._steps and not any(ts for ts, _ in v._scalars.values())
    v.close()
    v.memory is not None and v.memory.drain_as_bytes()


def test_saved_rrd_verifies(tmp_path, rng):
    path = tmp_path / "trial.rrd"
    with TrialViz(VizConfig(rrd_path=str(path), urdf_meshes=True)) as v:
        v.log_arm(so101_urdf_path())
        _fill(v, rng)
    assert path.stat().st_size > 1_000_000  # meshes are in
    exe = shutil.which("rerun") or str(Path(__import__("sys").executable).parent / "rerun")
    if not Path(exe).exists():
        pytest.skip("rerun CLI not available")
    out = subprocess.run(
        [exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]


def test_disabled_viz_is_a_no_op(rng):
    v = TrialViz(VizConfig())
    assert not v.enabled and v.rec is None
    v.log_arm(Path("/does/not/matter.urdf"))
    _fill(v, rng, n=3)
    v.close()
    v.memory is not None and v.memory.drain_as_bytes()
    assert v._steps == []


def test_bad_arm_and_inputs(tmp_path):
    v = TrialViz(VizConfig(memory=True, urdf_meshes=False))
    with pytest.raises(ModelError, match="not found"):
        v.log_arm(tmp_path / "none.urdf")
    with pytest.raises(ModelError, match="no joints"):
        v.log_arm(joint_names=("shoulder_pan", "elbow"))
    v.log_arm()
    with pytest.raises(ConfigError, match="5 joints"):
        v.log_step(0, 0.0, np.zeros(4))
    with pytest.raises(ConfigError, match="radii"):
        v.log_belief_spheres(0.0, np.zeros((2, 3)), np.ones(3))
    with pytest.raises(ConfigError, match="concentrations"):
        v.log_plume_slice(0.0, np.zeros((2, 3)), np.ones(3))
    # a broken covariance is drawn as a point, not a crash
    v.log_bank(LandmarkBank(0.0, (Landmark(0, np.zeros(3), np.full((3, 3), np.nan), 1.0, 1),)))
    v.close()
    v.memory is not None and v.memory.drain_as_bytes()


def test_config_and_args(tmp_path):
    p = argparse.ArgumentParser()
    add_rerun_args(p)
    c = VizConfig.from_args(p.parse_args(["--rrd", str(tmp_path / "a.rrd")]))
    assert c.rrd_path == str(tmp_path / "a.rrd") and c.live == "none" and c.enabled
    c = VizConfig.from_args(
        p.parse_args(["--save", "x.rrd", "--connect", "--url", "rerun+http://127.0.0.1:9876/proxy"])
    )
    assert c.live == "connect" and c.url.startswith("rerun+http") and c.rrd_path == "x.rrd"
    assert VizConfig.from_args(p.parse_args(["--spawn"])).live == "spawn"
    assert not VizConfig.from_args(p.parse_args(["--headless"])).enabled
    with pytest.raises(SystemExit):
        p.parse_args(["--spawn", "--serve"])
    with pytest.raises(ConfigError, match="live"):
        VizConfig(live="viewer")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="--url"):
        VizConfig(url="x")
    with pytest.raises(ConfigError, match="batch_steps"):
        VizConfig(batch_steps=0)
    with pytest.raises(ConfigError, match="unknown"):
        VizConfig.from_dict({"rrd": "x"})
    assert VizConfig.from_dict({"rrd_path": "x.rrd", "batch_steps": 10}).batch_steps == 10
    with pytest.raises(ConfigError, match="does not exist"):
        TrialViz(VizConfig(rrd_path=str(tmp_path / "no" / "x.rrd")))


class _Plume:
    sources_m = np.array([[0.3, 0.1, 0.05]])

    def __init__(self, bad: bool = False) -> None:
        self.bad = bad
        self.calls: list[tuple[float, int]] = []

    def concentration(self, t_s, points_m):
        self.calls.append((t_s, len(points_m)))
        if self.bad:
            return np.zeros(3)
        return 40.0 * np.exp(-np.sum((points_m - self.sources_m[0]) ** 2, axis=1) / 0.01)


def test_plume_model_slice():
    from oio_slam.errors import PlumeError

    v = TrialViz(VizConfig(memory=True, urdf_meshes=False))
    plume = _Plume()
    v.log_plume_model_slice(1.5, plume, z_m=0.05, n=12)
    assert plume.calls == [(1.5, 144)]
    with pytest.raises(PlumeError, match="shape"):
        v.log_plume_model_slice(2.0, _Plume(bad=True), z_m=0.05)
    v.close()
    assert len(v.memory.drain_as_bytes()) > 0
