"""Arm kinematics: URDF model, FK to GTSAM poses, encoder model, odometry, IK, trajectories."""

from oio_slam.kinematics.encoder import EncoderModel
from oio_slam.kinematics.model import ArmModel, FkResult, IkResult, ToolConfig
from oio_slam.kinematics.trajectory import JointTrajectory, MotionLimits

__all__ = [
    "ArmModel",
    "EncoderModel",
    "FkResult",
    "IkResult",
    "JointTrajectory",
    "MotionLimits",
    "ToolConfig",
]
