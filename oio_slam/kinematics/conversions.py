"""The one place where Pinocchio, GTSAM and quaternion conventions meet.

- Pinocchio ``SE3`` tangent / Jacobian rows are ordered [v, w] (linear, angular).
- GTSAM ``Pose3`` tangent is ordered [w, v] (rotation, translation).
- Quaternions are x, y, z, w (scipy, rerun, Eigen ``coeffs()``, TUM files); GTSAM's factory
  ``Rot3.Quaternion`` takes w first, so it is called here only.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pinocchio as pin

#: Permutation taking a Pinocchio [v, w] 6-vector to GTSAM [w, v] (it is its own inverse).
PIN_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


def se3_to_pose3(M: pin.SE3) -> gtsam.Pose3:
    """Pinocchio SE3 -> gtsam.Pose3 (same rigid transform)."""
    return gtsam.Pose3(gtsam.Rot3(np.asarray(M.rotation)), np.asarray(M.translation))


def pose3_to_se3(T: gtsam.Pose3) -> pin.SE3:
    """gtsam.Pose3 -> Pinocchio SE3 (same rigid transform)."""
    return pin.SE3(T.rotation().matrix(), np.asarray(T.translation()))


def pin_to_gtsam_tangent(xi_vw: np.ndarray) -> np.ndarray:
    """Reorder a Pinocchio tangent (6,) [v, w] or Jacobian (6, n) rows to GTSAM [w, v]."""
    return np.asarray(xi_vw)[PIN_TO_GTSAM]


def gtsam_to_pin_tangent(xi_wv: np.ndarray) -> np.ndarray:
    """Reorder a GTSAM tangent (6,) [w, v] or Jacobian (6, n) rows to Pinocchio [v, w]."""
    return np.asarray(xi_wv)[PIN_TO_GTSAM]


def pin_to_gtsam_covariance(cov_vw: np.ndarray) -> np.ndarray:
    """Reorder a (6, 6) covariance from [v, w] to [w, v]."""
    c = np.asarray(cov_vw)
    return c[np.ix_(PIN_TO_GTSAM, PIN_TO_GTSAM)]


def pose3_to_xyz_quat_xyzw(T: gtsam.Pose3) -> np.ndarray:
    """(7,) [x, y, z, qx, qy, qz, qw] (TUM / rerun order)."""
    q = T.rotation().toQuaternion()
    # gtsam's stubs name the return type Quaternion without defining it
    return np.array([*np.asarray(T.translation()), q.x(), q.y(), q.z(), q.w()])  # type: ignore[attr-defined]


def xyz_quat_xyzw_to_pose3(v: np.ndarray) -> gtsam.Pose3:
    """Inverse of :func:`pose3_to_xyz_quat_xyzw`."""
    x, y, z, qx, qy, qz, qw = (float(a) for a in v)
    return gtsam.Pose3(gtsam.Rot3.Quaternion(qw, qx, qy, qz), np.array([x, y, z]))


def rotation_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> unit quaternion (4,) x, y, z, w with w >= 0."""
    q = gtsam.Rot3(np.asarray(R)).toQuaternion()
    out = np.array([q.x(), q.y(), q.z(), q.w()])  # type: ignore[attr-defined]  # as above
    return -out if out[3] < 0 else out
