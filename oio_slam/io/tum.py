"""Trajectories and landmark tracks as text files other tools read.

TUM trajectory files: one pose per line, ``t tx ty tz qx qy qz qw`` (quaternion x, y, z, w).
This is the format evo (evo_ape / evo_rpe) reads. Lines starting with '#' are comments.
Quaternion conversion goes through oio_slam.kinematics.conversions (the one place where
quaternion orders are handled).

- write_tum / read_tum: times and poses;
- write_trajectory_tum: (t_s, pose) pairs, e.g. the estimated fingertip trajectory of a replay;
- write_true_trajectory_tum: the true fingertip trajectory of a simulated trial's log;
- write_landmarks_csv / read_landmarks_csv: landmark estimates over time, one row per
  landmark per bank: ``t_s,j,x,y,z,sigma_m,rank``.

A pose is a gtsam.Pose3, a (4, 4) homogeneous matrix, or a (7,) vector
[x, y, z, qx, qy, qz, qw]; positions in metres, world = robot base frame.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from oio_slam.errors import LogError
from oio_slam.kinematics.conversions import rotation_to_quat_xyzw, xyz_quat_xyzw_to_pose3
from oio_slam.types import LandmarkBank

if TYPE_CHECKING:
    from oio_slam.io.log import TrialLogReader

PoseLike = gtsam.Pose3 | np.ndarray

_HEADER = "# t tx ty tz qx qy qz qw  (oio_slam fingertip trajectory, world = robot base, metres)\n"
_TRUE_HEADER = (
    "# t tx ty tz qx qy qz qw  (oio_slam TRUE fingertip trajectory, world = robot base, metres)\n"
)
LANDMARK_COLUMNS = ("t_s", "j", "x", "y", "z", "sigma_m", "rank")


def pose_matrix(pose: PoseLike) -> np.ndarray:
    """One pose (gtsam.Pose3, (4, 4) matrix or (7,) [x y z qx qy qz qw]) -> (4, 4) matrix."""
    if isinstance(pose, gtsam.Pose3):
        return pose.matrix()
    a = np.asarray(pose, dtype=np.float64)
    if a.shape == (4, 4):
        return a
    if a.shape == (7,):
        q = a[3:]
        n = float(np.linalg.norm(q))
        if not (n > 1e-9 and np.isfinite(a).all()):
            raise LogError(f"pose {a.tolist()} has a zero or non-finite quaternion")
        return xyz_quat_xyzw_to_pose3(np.concatenate([a[:3], q / n])).matrix()
    raise LogError(
        "a pose must be a gtsam.Pose3, a (4, 4) matrix or (7,) [x y z qx qy qz qw]; "
        f"got shape {a.shape}"
    )


def _as_matrices(poses: Sequence[PoseLike] | np.ndarray) -> np.ndarray:
    if isinstance(poses, np.ndarray):
        T = np.asarray(poses, dtype=np.float64)
        if T.ndim == 2 and T.shape[1] == 7:
            return np.array([pose_matrix(v) for v in T], dtype=np.float64).reshape(-1, 4, 4)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise LogError(
                f"poses must be (N, 4, 4) matrices or (N, 7) vectors, got shape {T.shape}"
            )
        return T
    return np.array([pose_matrix(p) for p in poses], dtype=np.float64).reshape(-1, 4, 4)


def write_tum(
    path: str | os.PathLike[str],
    t_s: Sequence[float] | np.ndarray,
    poses: Sequence[PoseLike] | np.ndarray,
    *,
    header: str = _HEADER,
) -> int:
    """Write a trajectory as a TUM file. t_s (N,) [s]; poses: N poses (see the module
    docstring), an (N, 4, 4) or an (N, 7) array of world_T_ee [m]. Returns the number of
    poses written."""
    t = np.asarray(t_s, dtype=np.float64).ravel()
    T = _as_matrices(poses)
    if len(t) != len(T):
        raise LogError(f"{len(t)} times but {len(T)} poses: they must match")
    if not (np.isfinite(t).all() and np.isfinite(T).all()):
        raise LogError("trajectory has NaN or infinite values: drop those poses first")
    lines = [header if header.endswith("\n") else header + "\n"]
    for ti, Ti in zip(t, T, strict=True):
        q = rotation_to_quat_xyzw(Ti[:3, :3])
        x, y, z = Ti[:3, 3]
        # repr of a Python float is the shortest string that reads back bit for bit
        lines.append(" ".join(repr(float(v)) for v in (ti, x, y, z, *q)) + "\n")
    out = Path(path)
    try:
        out.write_text("".join(lines), encoding="utf-8")
    except OSError as e:
        raise LogError(f"cannot write TUM file {out}: {e}") from e
    return len(T)


def read_tum(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (t (N,) [s], world_T_ee (N, 4, 4)). Quaternions are normalised."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"TUM file {p} does not exist")
    ts: list[float] = []
    mats: list[np.ndarray] = []
    for lineno, line in enumerate(p.read_text(encoding="utf-8").splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise LogError(
                f"{p}:{lineno}: expected 8 numbers 't tx ty tz qx qy qz qw', got {len(parts)}"
            )
        try:
            v = [float(x) for x in parts]
        except ValueError as e:
            raise LogError(f"{p}:{lineno}: not a number: {e}") from e
        qx, qy, qz, qw = v[4:]
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not (n > 1e-9 and all(math.isfinite(x) for x in v)):
            raise LogError(f"{p}:{lineno}: invalid quaternion or non-finite value")
        T = xyz_quat_xyzw_to_pose3(np.array([*v[1:4], qx / n, qy / n, qz / n, qw / n])).matrix()
        ts.append(v[0])
        mats.append(T)
    return np.array(ts, dtype=np.float64), np.array(mats, dtype=np.float64).reshape(-1, 4, 4)


def write_trajectory_tum(
    path: str | os.PathLike[str], samples: Iterable[tuple[float, PoseLike]]
) -> int:
    """Write (t_s [s], pose) pairs, e.g. the estimated fingertip trajectory, as a TUM file.
    Returns the number of poses written."""
    pairs = list(samples)
    return write_tum(path, [float(t) for t, _ in pairs], [p for _, p in pairs])


def write_true_trajectory_tum(path: str | os.PathLike[str], reader: TrialLogReader) -> int:
    """Write the true fingertip trajectory of a simulated trial's log (its /sim/true_pose
    records) as a TUM file; returns the number of poses. LogError when the log has none
    (a hardware trial, or a log recorded without true poses)."""
    truth = reader.true_poses()
    if not truth:
        raise LogError(
            f"{reader.path} has no true trajectory (/sim/true_pose): it is a hardware trial or "
            "was recorded without write_true_pose(); only the estimated trajectory can be written"
        )
    return write_tum(
        path, [p.t_s for p in truth], [p.world_T_ee for p in truth], header=_TRUE_HEADER
    )


def write_landmarks_csv(path: str | os.PathLike[str], banks: Iterable[LandmarkBank]) -> int:
    """Landmark estimates over time as CSV with the header ``t_s,j,x,y,z,sigma_m,rank``: one
    row per landmark of each bank (t_s [s], position [m], sigma_m = sqrt of the largest
    covariance eigenvalue [m], inf when unknown; rank 0 = best). Returns the number of rows."""
    out = Path(path)
    n = 0
    try:
        with open(out, "w", encoding="utf-8", newline="") as f:
            w = csv.writer(f)
            w.writerow(LANDMARK_COLUMNS)
            for bank in banks:
                for lm in bank.landmarks:
                    x, y, z = (
                        float(v) for v in np.asarray(lm.position_m, dtype=np.float64).reshape(3)
                    )
                    w.writerow(
                        [
                            repr(float(bank.t_s)),
                            int(lm.j),
                            repr(x),
                            repr(y),
                            repr(z),
                            repr(float(lm.sigma_m)),
                            int(lm.rank),
                        ]
                    )
                    n += 1
    except OSError as e:
        raise LogError(f"cannot write landmark CSV {out}: {e}") from e
    return n


def read_landmarks_csv(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a file of write_landmarks_csv -> structured array with fields t_s, j, x, y, z,
    sigma_m, rank (float64, except j and rank int64)."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"landmark CSV {p} does not exist")
    dtype = [(c, np.int64 if c in ("j", "rank") else np.float64) for c in LANDMARK_COLUMNS]
    rows: list[tuple] = []
    with open(p, encoding="utf-8", newline="") as f:
        r = csv.reader(f)
        head = next(r, None)
        if head is None or tuple(head) != LANDMARK_COLUMNS:
            raise LogError(f"{p}: header must be {','.join(LANDMARK_COLUMNS)}, got {head}")
        for lineno, row in enumerate(r, start=2):
            if len(row) != len(LANDMARK_COLUMNS):
                raise LogError(
                    f"{p}:{lineno}: expected {len(LANDMARK_COLUMNS)} values, got {len(row)}"
                )
            try:
                rows.append(
                    tuple(
                        int(v) if c in ("j", "rank") else float(v)
                        for c, v in zip(LANDMARK_COLUMNS, row, strict=True)
                    )
                )
            except ValueError as e:
                raise LogError(f"{p}:{lineno}: not a number: {e}") from e
    return np.array(rows, dtype=dtype)
