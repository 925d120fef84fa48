"""Geometry helpers shared by the policy tests (imported by module name: tests/control is on
sys.path under pytest's default import mode)."""

from __future__ import annotations

import math

import numpy as np


def cyl(r, az, z):
    """(3,) point from cylindrical coordinates about the base z axis [m, rad, m]."""
    return np.array([r * math.cos(az), r * math.sin(az), z])


def radial_nose(p):
    """Two sensors 9 cm radially out from the fingertip and 4 cm below, 3 cm apart (SO-101-like)."""
    az = math.atan2(p[1], p[0])
    out = np.array([math.cos(az), math.sin(az), 0.0])
    side = np.array([-math.sin(az), math.cos(az), 0.0])
    c = p + 0.09 * out + np.array([0.0, 0.0, -0.04])
    return np.array([c - 0.015 * side, c + 0.015 * side])
