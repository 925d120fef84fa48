"""TUM trajectory files: quaternion order (x y z w), round trip, bad input."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from oio_slam.errors import LogError
from oio_slam.io.tum import read_tum, write_tum


def test_quaternion_order_with_a_z_rotation(tmp_path):
    p = tmp_path / "z.tum"
    pose = gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([0.1, 0.2, 0.3]))
    write_tum(p, [1.5], [pose])
    line = [s for s in p.read_text().splitlines() if not s.startswith("#")][0]
    t, x, y, z, qx, qy, qz, qw = (float(v) for v in line.split())
    assert (t, x, y, z) == (1.5, 0.1, 0.2, 0.3)
    assert qx == pytest.approx(0.0, abs=1e-15) and qy == pytest.approx(0.0, abs=1e-15)
    assert qz == pytest.approx(math.sin(0.15), abs=1e-15)
    assert qw == pytest.approx(math.cos(0.15), abs=1e-15)


def test_round_trip_pose_list_and_matrices(tmp_path, rng):
    poses = [gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3)) for _ in range(30)]
    t = np.cumsum(rng.uniform(0.01, 0.1, size=30))
    p = tmp_path / "a.tum"
    assert write_tum(p, t, poses) == 30
    t2, T2 = read_tum(p)
    assert np.array_equal(t2, t)
    assert np.allclose(T2, np.array([q.matrix() for q in poses]), atol=1e-12)
    q = tmp_path / "b.tum"
    write_tum(q, t, T2)
    t3, T3 = read_tum(q)
    assert np.allclose(T3, T2, atol=1e-12)


def test_scipy_agrees_on_the_order(tmp_path, rng):
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(rng.normal(size=3))
    T = np.eye(4)
    T[:3, :3] = R.as_matrix()
    p = tmp_path / "s.tum"
    write_tum(p, [0.0], T[None])
    v = np.array(p.read_text().splitlines()[1].split(), dtype=float)
    q = R.as_quat()  # x y z w
    q = q if q[3] >= 0 else -q
    assert np.allclose(v[4:], q, atol=1e-12)


def test_bad_input(tmp_path):
    with pytest.raises(LogError, match="match"):
        write_tum(tmp_path / "x.tum", [0.0, 1.0], [gtsam.Pose3()])
    with pytest.raises(LogError, match="NaN"):
        write_tum(tmp_path / "x.tum", [math.nan], [gtsam.Pose3()])
    with pytest.raises(LogError, match=r"\(N, 4, 4\)"):
        write_tum(tmp_path / "x.tum", [0.0], np.eye(3)[None])
    (tmp_path / "bad.tum").write_text("0 1 2 3 0 0 0\n")
    with pytest.raises(LogError, match="expected 8"):
        read_tum(tmp_path / "bad.tum")
    (tmp_path / "zero.tum").write_text("0 1 2 3 0 0 0 0\n")
    with pytest.raises(LogError, match="quaternion"):
        read_tum(tmp_path / "zero.tum")
    with pytest.raises(LogError, match="does not exist"):
        read_tum(tmp_path / "none.tum")
