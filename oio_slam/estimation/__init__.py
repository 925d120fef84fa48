"""oio_slam.estimation."""
