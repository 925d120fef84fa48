"""Moved to :mod:`oio_slam.app.nees`; this name stays for one release."""

from __future__ import annotations

from oio_slam.app.nees import nees_trial, summarise  # noqa: F401
