"""oio_slam.frontend."""
