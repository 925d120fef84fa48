"""Moved to :mod:`oio_slam.app.trial` (assembly lives in oio_slam.app); this name stays for
one release."""

from __future__ import annotations

from oio_slam.app.trial import *  # noqa: F403
from oio_slam.app.trial import __all__  # noqa: F401
