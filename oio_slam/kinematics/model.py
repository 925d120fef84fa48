"""The arm model: a URDF loaded with Pinocchio, forward kinematics to GTSAM poses, IK.

Default: the SO-101 from the PyPI package ``example-robot-data``, found through the installed
distribution. The 5 arm joints (shoulder_pan, shoulder_lift, elbow_flex, wrist_flex,
wrist_roll) drive the fingertip frame ``gripper_frame_link``; the gripper joint is locked at
its configured value. Two odour sensors sit on 100 mm boards at the fingertip: on the SO-101
the fingertip frame's +z axis points away from the wrist, so the default sensor offsets are
ee_t_sensor = (0, +-0.015, +0.10) m (boards side by side, 30 mm apart).
"""

from __future__ import annotations

import importlib.metadata
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
import pinocchio as pin

from oio_slam.errors import ConfigError, KinematicsError, ModelError
from oio_slam.kinematics.conversions import (
    pin_to_gtsam_covariance,
    pin_to_gtsam_tangent,
    se3_to_pose3,
)
from oio_slam.kinematics.encoder import EncoderModel
from oio_slam.types import Odometry

logger = logging.getLogger(__name__)

SO101_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")
SO101_EE_FRAME = "gripper_frame_link"
_ERD_ROBOTS = "cmeel.prefix/share/example-robot-data/robots"


def example_robot_data_path(relative: str) -> Path:
    """Path of a file inside the installed example-robot-data ``robots/`` folder."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as e:
        raise ModelError(
            "example-robot-data is not installed; run `pip install example-robot-data`"
        ) from e
    path = Path(str(dist.locate_file(f"{_ERD_ROBOTS}/{relative}")))
    if not path.exists():
        raise ModelError(
            f"{relative} not found in example-robot-data ({path}); reinstall the package"
        )
    return path


def so101_urdf_path() -> Path:
    return example_robot_data_path("so_arm_description/urdf/so101.urdf")


@dataclass(frozen=True, slots=True, kw_only=True)
class ToolConfig:
    """The fingertip tool: where each odour sensor sits in the fingertip frame.

    ee_t_sensor_m: one (x, y, z) offset per sensor [m] (sensor orientation = fingertip's).
    """

    ee_t_sensor_m: tuple[tuple[float, float, float], ...] = (
        (0.0, 0.015, 0.10),
        (0.0, -0.015, 0.10),
    )

    def __post_init__(self) -> None:
        if len(self.ee_t_sensor_m) < 1:
            raise ConfigError("the tool needs at least one sensor offset")
        for t in self.ee_t_sensor_m:
            if len(t) != 3 or not all(math.isfinite(float(x)) for x in t):
                raise ConfigError(f"sensor offset must be 3 finite numbers, got {t!r}")

    @property
    def ee_T_sensor(self) -> tuple[gtsam.Pose3, ...]:  # noqa: N802 (frame convention a_T_b)
        return tuple(
            gtsam.Pose3(gtsam.Rot3(), np.asarray(t, dtype=float)) for t in self.ee_t_sensor_m
        )


@dataclass(frozen=True, slots=True)
class FkResult:
    world_T_ee: gtsam.Pose3
    world_T_sensors: tuple[gtsam.Pose3, ...]


@dataclass(frozen=True, slots=True)
class IkResult:
    """q_rad: (J,) solution; reached: error below tolerance; error_m: remaining distance."""

    q_rad: np.ndarray
    reached: bool
    error_m: float
    iterations: int


class ArmModel:
    """Kinematics of a serial arm: J actuated joints driving one fingertip frame.

    Pose3 tangent order everywhere in this class's outputs is GTSAM's [w, v].
    """

    def __init__(
        self,
        urdf_path: str | Path,
        *,
        ee_frame: str,
        joint_names: tuple[str, ...] | None = None,
        locked_q: dict[str, float] | None = None,
        tool: ToolConfig | None = None,
        encoder: EncoderModel | None = None,
        home_q_rad: np.ndarray | None = None,
        facing_joint: str | None = None,
        facing_window_rad: float = 0.15,
    ) -> None:
        path = Path(urdf_path)
        if not path.is_file():
            raise ModelError(f"URDF {path} does not exist; pass the path of a readable .urdf file")
        try:
            full = pin.buildModelFromUrdf(str(path))
        except Exception as e:  # Pinocchio raises ValueError/RuntimeError on parse errors
            raise ModelError(f"could not parse URDF {path}: {e}") from e
        self.urdf_path = path
        names = [full.names[i] for i in range(1, full.njoints)]
        locked_q = dict(locked_q or {})
        if joint_names is None:
            joint_names = tuple(
                n for n in names if n not in locked_q and full.joints[full.getJointId(n)].nq == 1
            )
        for n in (*joint_names, *locked_q):
            if n not in names:
                raise ModelError(f"joint {n!r} not in {path.name}; its joints are {names}")
        to_lock = [n for n in names if n not in joint_names]
        q_ref = pin.neutral(full)
        for n, v in locked_q.items():
            q_ref[full.joints[full.getJointId(n)].idx_q] = v
        lock_ids = [full.getJointId(n) for n in to_lock]
        self.model = pin.buildReducedModel(full, lock_ids, q_ref) if lock_ids else full
        #: the locked joints (ids in the URDF's full model) and the full model's configuration
        #: they are locked at, for models built beside this one (collision geometry)
        self.lock_joint_ids = tuple(lock_ids)
        self.q_ref_full = q_ref.copy()
        self.data = self.model.createData()
        if self.model.nq != len(joint_names) or self.model.nv != len(joint_names):
            raise ModelError(f"joints {joint_names} must each be 1-DoF revolute/prismatic")
        self.joint_names = tuple(self.model.names[i] for i in range(1, self.model.njoints))
        if not self.model.existFrame(ee_frame):
            raise ModelError(
                f"frame {ee_frame!r} not in {path.name}; "
                f"frames: {[f.name for f in self.model.frames]}"
            )
        self.ee_frame = ee_frame
        self._ee_id = self.model.getFrameId(ee_frame)
        self.lower_rad = np.array(self.model.lowerPositionLimit, dtype=float)
        self.upper_rad = np.array(self.model.upperPositionLimit, dtype=float)
        self.tool = tool or ToolConfig()
        self.ee_T_sensor = self.tool.ee_T_sensor
        self._ee_t_sensor = np.array(self.tool.ee_t_sensor_m, dtype=float)
        self.encoder = encoder or EncoderModel(
            drift_deg2_per_s=EncoderModel().drift_deg2_per_s[: self.n_joints]
            + (1e-3,) * max(0, self.n_joints - 5)
        )
        if facing_joint is not None and facing_joint not in self.joint_names:
            raise ModelError(f"facing_joint {facing_joint!r} is not one of {self.joint_names}")
        self.facing_joint = None if facing_joint is None else self.joint_names.index(facing_joint)
        self.facing_window_rad = float(facing_window_rad)
        self.home_q_rad = (
            np.zeros(self.n_joints)
            if home_q_rad is None
            else self.check_q(np.asarray(home_q_rad, dtype=float))
        )
        if self.facing_joint is not None:
            self._init_facing()

    # ---- construction ------------------------------------------------------------------------
    @classmethod
    def default(cls, tool: ToolConfig | None = None) -> ArmModel:
        """The SO-101 with the default two-sensor tool."""
        return cls(
            so101_urdf_path(),
            ee_frame=SO101_EE_FRAME,
            joint_names=SO101_JOINTS,
            locked_q={"gripper": 0.0},
            tool=tool,
            facing_joint="shoulder_pan",
        )

    @property
    def n_joints(self) -> int:
        return self.model.nq

    @property
    def n_sensors(self) -> int:
        return len(self.ee_T_sensor)

    # ---- validation --------------------------------------------------------------------------
    def check_q(self, q: np.ndarray, *, limits: bool = True, tol: float = 1e-6) -> np.ndarray:
        """Validated float copy of a joint vector (J,) [rad]; raises KinematicsError."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,):
            raise KinematicsError(
                f"joint vector must have {self.n_joints} values "
                f"({', '.join(self.joint_names)}), got shape {q.shape}"
            )
        if not np.all(np.isfinite(q)):
            raise KinematicsError(f"joint vector has NaN/inf: {q}")
        if limits:
            bad = (q < self.lower_rad - tol) | (q > self.upper_rad + tol)
            if np.any(bad):
                j = int(np.flatnonzero(bad)[0])
                raise KinematicsError(
                    f"joint {self.joint_names[j]} = {q[j]:.4f} rad outside "
                    f"[{self.lower_rad[j]:.4f}, {self.upper_rad[j]:.4f}]; clip it or recalibrate"
                )
        return q

    def frame_offset(self, frame: int | str) -> np.ndarray:
        """Offset (3,) of a tool point in the fingertip frame: -1/"ee", sensor i, or "nose"."""
        if frame == -1 or frame == "ee":
            return np.zeros(3)
        if frame == "nose":
            return self._ee_t_sensor.mean(axis=0)
        if isinstance(frame, (int, np.integer)) and 0 <= frame < self.n_sensors:
            return self._ee_t_sensor[frame]
        raise KinematicsError(
            f"unknown frame {frame!r}: use -1/'ee', 'nose' "
            f"or a sensor index 0..{self.n_sensors - 1}"
        )

    # ---- forward kinematics ------------------------------------------------------------------
    def _fk(self, q: np.ndarray) -> pin.SE3:
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self._ee_id)

    def fk(self, q: np.ndarray) -> FkResult:
        q = self.check_q(q, limits=False)
        world_T_ee = se3_to_pose3(self._fk(q))
        return FkResult(world_T_ee, tuple(world_T_ee.compose(s) for s in self.ee_T_sensor))

    def world_T_ee(self, q: np.ndarray) -> gtsam.Pose3:  # noqa: N802 (frame convention a_T_b)
        return se3_to_pose3(self._fk(self.check_q(q, limits=False)))

    def positions(self, q: np.ndarray) -> np.ndarray:
        """(1 + S, 3) fingertip then sensor positions, world frame [m]."""
        M = self._fk(self.check_q(q, limits=False))
        R, t = M.rotation, M.translation
        return np.vstack([t, self._ee_t_sensor @ R.T + t])

    def point(self, q: np.ndarray, frame: int | str = -1) -> np.ndarray:
        """(3,) world position of a tool point (see :meth:`frame_offset`)."""
        M = self._fk(self.check_q(q, limits=False))
        return M.rotation @ self.frame_offset(frame) + M.translation

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, J) body Jacobian of the fingertip in GTSAM order [w; v]:
        world_T_ee(q + dq) ~= world_T_ee(q) * Expmap(J dq)."""
        q = self.check_q(q, limits=False)
        J = pin.computeFrameJacobian(self.model, self.data, q, self._ee_id, pin.LOCAL)
        return pin_to_gtsam_tangent(J)

    def point_jacobian(self, q: np.ndarray, frame: int | str = -1) -> np.ndarray:
        """(3, J) Jacobian of a tool point's world position."""
        q = self.check_q(q, limits=False)
        J = pin.computeFrameJacobian(self.model, self.data, q, self._ee_id, pin.LOCAL_WORLD_ALIGNED)
        M = self.data.oMf[self._ee_id]
        r = M.rotation @ self.frame_offset(frame)
        # v_point = v_ee + w x r = v_ee - [r]x w
        rx = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
        return J[:3] - rx @ J[3:]

    # ---- inverse kinematics ------------------------------------------------------------------
    def ik(
        self,
        world_t_target: np.ndarray,
        q0: np.ndarray | None = None,
        *,
        frame: int | str = -1,
        tol_m: float = 1e-4,
        max_iter: int = 200,
        damping: float = 1e-3,
        restarts: int = 8,
        rng: np.random.Generator | None = None,
        face_target: bool | None = None,
    ) -> IkResult:
        """Damped least squares to a tool-point position, within joint limits.

        face_target (default: on for arms with a base yaw joint, ``facing_joint``, such as the
        SO-101's shoulder_pan): the yaw joint is held within ``facing_window_rad`` of the
        target's azimuth, so the arm reaches forward instead of folding back over its base
        (the URDF has no collision model; a real arm folding over its base hits it, and the
        paper's protocol, turning at least 180 deg to reach the source, assumes it cannot).
        Unreachable targets return the closest configuration found (reached=False, error_m > tol).
        Restarts from seeded random configurations when the first descent stalls.
        """
        target = np.asarray(world_t_target, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise KinematicsError(
                f"IK target must be a finite 3-vector [m], got {world_t_target!r}"
            )
        self.frame_offset(frame)
        lower, upper = self.lower_rad.copy(), self.upper_rad.copy()
        if (self.facing_joint is not None) if face_target is None else face_target:
            if self.facing_joint is None:
                raise KinematicsError("face_target needs a base yaw joint (ArmModel.facing_joint)")
            j = self.facing_joint
            q_face = self.facing_angle(target)
            lo = min(max(q_face - self.facing_window_rad, self.lower_rad[j]), self.upper_rad[j])
            hi = max(min(q_face + self.facing_window_rad, self.upper_rad[j]), self.lower_rad[j])
            lower[j], upper[j] = lo, hi
        q = self.home_q_rad.copy() if q0 is None else self.check_q(q0, limits=False)
        q = np.clip(q, lower, upper)
        best = self._dls(target, q, frame, tol_m, max_iter, damping, lower, upper)
        rng = rng or np.random.default_rng(0)
        tries = 0
        while best[1] > tol_m and tries < restarts:
            tries += 1
            qr = rng.uniform(lower, upper)
            cand = self._dls(target, qr, frame, tol_m, max_iter, damping, lower, upper)
            if cand[1] < best[1]:
                best = cand
        q, err, it = best
        return IkResult(q, bool(err <= tol_m), float(err), it)

    def _init_facing(self) -> None:
        """Calibrate the yaw joint's facing map: q_yaw = sign * (azimuth about its axis - az0)."""
        j = self.facing_joint
        assert j is not None  # called only when a facing joint is named
        q = self.home_q_rad.copy()
        pin.forwardKinematics(self.model, self.data, q)
        self._facing_axis_xy = np.array(self.data.oMi[j + 1].translation[:2])

        def az(qj: float) -> float:
            qq = q.copy()
            qq[j] = qj
            p = self.point(qq, "nose")[:2] - self._facing_axis_xy
            return math.atan2(p[1], p[0])

        self._facing_az0 = az(0.0)
        d = az(0.1) - self._facing_az0
        self._facing_sign = 1.0 if math.remainder(d, 2 * math.pi) > 0 else -1.0

    def facing_angle(self, world_t_target: np.ndarray) -> float:
        """Yaw joint angle [rad] that turns the arm's plane toward world_t_target (3,)."""
        if self.facing_joint is None:
            raise KinematicsError("this arm has no facing joint")
        p = np.asarray(world_t_target, dtype=float)[:2] - self._facing_axis_xy
        az = math.atan2(p[1], p[0])
        return self._facing_sign * math.remainder(az - self._facing_az0, 2 * math.pi)

    def _dls(self, target, q, frame, tol_m, max_iter, damping, lower, upper, max_step_rad=0.3):
        """One damped-least-squares descent. The damping grows with the error (Levenberg-style:
        long steps far away are shortened, the final approach is Gauss-Newton), joints at a
        limit that the step would push further out are frozen, and steps are capped at
        max_step_rad so the linearisation stays valid."""
        best_q, best_e = q.copy(), math.inf
        for it in range(1, max_iter + 1):
            e = target - self.point(q, frame)
            err_n = float(np.linalg.norm(e))
            if err_n < best_e:
                best_q, best_e = q.copy(), err_n
            if err_n <= tol_m:
                return q, err_n, it
            J = self.point_jacobian(q, frame)
            g = J.T @ e
            pinned = ((q <= lower + 1e-9) & (g < 0)) | ((q >= upper - 1e-9) & (g > 0))
            Jf = J * ~pinned
            lam2 = damping**2 + (0.5 * err_n) ** 2
            dq = Jf.T @ np.linalg.solve(Jf @ Jf.T + lam2 * np.eye(3), e)
            n = float(np.linalg.norm(dq))
            if n > max_step_rad:
                dq *= max_step_rad / n
            q_new = np.clip(q + dq, lower, upper)
            if np.allclose(q_new, q, atol=1e-12):
                break
            q = q_new
        return best_q, best_e, max_iter

    # ---- odometry ----------------------------------------------------------------------------
    def odometry(
        self,
        q0: np.ndarray,
        q1: np.ndarray,
        t0_s: float,
        t1_s: float,
        reading_sigma_rad: float | None = None,
    ) -> Odometry:
        """Relative fingertip motion between two encoder readings with its covariance.

        Each reading carries white noise (quantisation + encoder noise, sigma
        ``reading_sigma_rad``) and the bias random walk adds drift variance
        ``drift_variance * (t1 - t0)`` to the later reading. Linearised propagation:
        xi = J1 dq1 - Ad(ee1_T_ee0) J0 dq0 (GTSAM [w, v] body tangent of ee0_T_ee1).
        Treating the white noise of consecutive odometry links as independent double-counts
        the shared reading: the covariance is conservative, never overconfident.
        """
        q0 = self.check_q(q0, limits=False)
        q1 = self.check_q(q1, limits=False)
        dt = float(t1_s) - float(t0_s)
        if not math.isfinite(dt) or dt < 0:
            raise KinematicsError(f"odometry needs t1_s >= t0_s, got {t0_s} -> {t1_s}")
        sigma = self.encoder.reading_sigma_rad if reading_sigma_rad is None else reading_sigma_rad
        T0 = self.world_T_ee(q0)
        J0 = self.jacobian(q0)
        T1 = self.world_T_ee(q1)
        J1 = self.jacobian(q1)
        T01 = T0.between(T1)
        A = T01.inverse().AdjointMap()
        white = np.eye(self.n_joints) * sigma**2
        drift = np.diag(self.encoder.drift_variance_rad2_per_s * dt)
        cov = J1 @ (white + drift) @ J1.T + A @ J0 @ white @ J0.T @ A.T
        cov = 0.5 * (cov + cov.T) + np.eye(6) * 1e-12
        return Odometry(float(t0_s), float(t1_s), T01, cov)

    def pose_covariance(self, q: np.ndarray, joint_sigma_rad: np.ndarray | float) -> np.ndarray:
        """(6, 6) [w, v] covariance of world_T_ee from independent joint errors (e.g. a prior
        on the start pose from the calibrated home position)."""
        J = self.jacobian(q)
        s = np.broadcast_to(np.asarray(joint_sigma_rad, dtype=float), (self.n_joints,))
        cov = J @ np.diag(s**2) @ J.T
        return 0.5 * (cov + cov.T) + np.eye(6) * 1e-12


__all__ = [
    "ArmModel",
    "FkResult",
    "IkResult",
    "ToolConfig",
    "example_robot_data_path",
    "so101_urdf_path",
    "pin_to_gtsam_covariance",
]
