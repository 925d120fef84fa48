"""The one error hierarchy of oio_slam.

Every error raised on purpose by this package derives from :class:`OioSlamError`, so a
caller (the CLI above all) can turn it into one line that says what to do next. Messages
are written for the person running the tool: what was wrong, and how to fix it.
"""

from __future__ import annotations


class OioSlamError(Exception):
    """Base class of every error oio_slam raises on purpose."""


class ConfigError(OioSlamError, ValueError):
    """A configuration value, file or command-line argument is invalid."""


class ModelError(OioSlamError):
    """A robot model (URDF) cannot be loaded or lacks a joint/frame we need."""


class KinematicsError(OioSlamError, ValueError):
    """A joint vector or pose handed to kinematics is unusable (wrong length, NaN, limits)."""


class MeasurementError(OioSlamError, ValueError):
    """A sensor reading or observation is invalid (NaN, out of range, time going backwards)."""


class EstimationError(OioSlamError):
    """An estimator failed (e.g. GTSAM reported an indeterminant system)."""


class DeviceError(OioSlamError):
    """A hardware device or its simulated twin misbehaved (port, timeout, servo error)."""


class ProtocolError(DeviceError):
    """Bytes on a serial line do not form a valid frame (checksum, length, header)."""


class DeviceTimeoutError(DeviceError):
    """A device did not answer in time."""


class LogError(OioSlamError):
    """A trial log is missing, truncated, corrupt or of an unsupported schema version."""


class PlumeError(OioSlamError):
    """A plume model (built-in or loaded with --plume) failed or returned bad values."""


class EStopError(OioSlamError):
    """The run was ended by the software emergency stop (a key in the terminal)."""
