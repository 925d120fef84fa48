"""oio_slam: olfactory inertial odometry for a robot arm.

Joint encoders give the fingertip pose (Pinocchio), the odour sensors on the fingertip give
RSSI-style range evidence, and a GTSAM iSAM2 graph estimates odour-source landmarks.
"""

from __future__ import annotations

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
