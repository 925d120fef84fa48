"""oio_slam.viz."""
