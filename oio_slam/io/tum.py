"""TUM trajectory files: one pose per line, ``t tx ty tz qx qy qz qw`` (quaternion x, y, z, w).

This is the format evo (evo_ape / evo_rpe) reads. Lines starting with '#' are comments.
Quaternion conversion goes through oio_slam.kinematics.conversions (the one place where
quaternion orders are handled).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import gtsam
import numpy as np

from oio_slam.errors import LogError
from oio_slam.kinematics.conversions import rotation_to_quat_xyzw, xyz_quat_xyzw_to_pose3

_HEADER = "# t tx ty tz qx qy qz qw  (oio_slam fingertip trajectory, world = robot base, metres)\n"


def _as_matrices(poses: Sequence[gtsam.Pose3] | np.ndarray) -> np.ndarray:
    if isinstance(poses, np.ndarray):
        T = np.asarray(poses, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise LogError(f"poses must be (N, 4, 4) matrices, got shape {T.shape}")
        return T
    return np.array([p.matrix() for p in poses], dtype=np.float64).reshape(-1, 4, 4)


def write_tum(
    path: str | os.PathLike[str],
    t_s: Sequence[float] | np.ndarray,
    poses: Sequence[gtsam.Pose3] | np.ndarray,
) -> int:
    """Write a trajectory as a TUM file. t_s (N,) [s]; poses: N gtsam.Pose3 or (N, 4, 4)
    world_T_ee matrices [m]. Returns the number of poses written."""
    t = np.asarray(t_s, dtype=np.float64).ravel()
    T = _as_matrices(poses)
    if len(t) != len(T):
        raise LogError(f"{len(t)} times but {len(T)} poses: they must match")
    if not (np.isfinite(t).all() and np.isfinite(T).all()):
        raise LogError("trajectory has NaN or infinite values: drop those poses first")
    lines = [_HEADER]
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
            raise LogError(f"{p}:{lineno}: expected 8 numbers 't tx ty tz qx qy qz qw', got {len(parts)}")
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
