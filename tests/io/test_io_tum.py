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
    poses = [
        gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3)) for _ in range(30)
    ]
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


def _read_rows(path) -> np.ndarray:
    """Parse a TUM file as evo does: whitespace-separated floats, '#' comments, 8 columns."""
    return np.loadtxt(path, comments="#", dtype=np.float64, ndmin=2)


def test_trajectory_from_pairs_of_every_pose_form(tmp_path, rng):
    from oio_slam.io.tum import write_trajectory_tum
    from oio_slam.kinematics.conversions import pose3_to_xyz_quat_xyzw

    poses = [
        gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3)) for _ in range(9)
    ]
    forms = [
        poses[k]
        if k % 3 == 0
        else poses[k].matrix()
        if k % 3 == 1
        else pose3_to_xyz_quat_xyzw(poses[k])
        for k in range(9)
    ]
    t = np.cumsum(rng.uniform(0.05, 0.2, size=9))
    p = tmp_path / "est.tum"
    assert write_trajectory_tum(p, zip(t, forms, strict=True)) == 9
    rows = _read_rows(p)
    assert rows.shape == (9, 8) and np.array_equal(rows[:, 0], t)
    _, T2 = read_tum(p)
    assert np.allclose(T2, [q.matrix() for q in poses], atol=1e-12)
    with pytest.raises(LogError, match=r"\(7,\)"):
        write_trajectory_tum(tmp_path / "bad.tum", [(0.0, np.zeros(3))])
    with pytest.raises(LogError, match="quaternion"):
        write_trajectory_tum(tmp_path / "bad.tum", [(0.0, np.zeros(7))])


def test_true_trajectory_from_a_log_and_a_log_without_one(tmp_path, rng):
    from oio_slam.io import TrialLogReader, TrialLogWriter
    from oio_slam.io.tum import write_true_trajectory_tum

    poses = [gtsam.Pose3(gtsam.Rot3.Rz(0.1 * k), np.array([0.2, 0.01 * k, 0.1])) for k in range(12)]
    log = tmp_path / "t.mcap"
    with TrialLogWriter(log, metadata={}) as w:
        for k, pose in enumerate(poses):
            w.write_true_pose(0.5 * k, pose)
        with pytest.raises(LogError, match="Pose3"):
            w.write_true_pose(0.0, np.eye(4))
    r = TrialLogReader(log)
    out = tmp_path / "true.tum"
    assert write_true_trajectory_tum(out, r) == 12
    assert "TRUE" in out.read_text().splitlines()[0]
    t, T = read_tum(out)
    assert np.array_equal(t, 0.5 * np.arange(12))
    assert np.allclose(T, [p.matrix() for p in poses], atol=1e-12)
    empty = tmp_path / "hw.mcap"
    with TrialLogWriter(empty, metadata={}) as w:
        w.write_raw("nose", b"x", t_s=0.0)
    with pytest.raises(LogError, match="no true trajectory"):
        write_true_trajectory_tum(tmp_path / "none.tum", TrialLogReader(empty))


def test_landmark_csv_round_trip(tmp_path, trial):
    from oio_slam.io.tum import LANDMARK_COLUMNS, read_landmarks_csv, write_landmarks_csv

    banks = trial["bank"]
    p = tmp_path / "lm.csv"
    n = write_landmarks_csv(p, banks)
    assert n == sum(len(b.landmarks) for b in banks) > 20
    assert p.read_text().splitlines()[0] == ",".join(LANDMARK_COLUMNS)
    got = read_landmarks_csv(p)
    want = [(b.t_s, lm.j, *lm.position_m, lm.sigma_m, lm.rank) for b in banks for lm in b.landmarks]
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert tuple(g) == pytest.approx(w, abs=0, rel=0)  # exact: floats written as repr
    assert got["j"].dtype == np.int64 and got["rank"].dtype == np.int64
    (tmp_path / "bad.csv").write_text("t,j\n")
    with pytest.raises(LogError, match="header"):
        read_landmarks_csv(tmp_path / "bad.csv")
