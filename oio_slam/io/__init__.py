"""oio_slam.io."""
