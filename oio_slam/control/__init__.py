"""oio_slam.control."""
