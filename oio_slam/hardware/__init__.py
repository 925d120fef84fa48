"""oio_slam.hardware."""
