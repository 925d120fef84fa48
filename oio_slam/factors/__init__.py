"""oio_slam.factors."""
