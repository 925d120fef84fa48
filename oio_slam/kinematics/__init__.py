"""oio_slam.kinematics."""
