"""Deprecated location of the experiment grid: it moved to :mod:`oio_slam.app.bench`.

Kept for one release so existing imports keep working; import from ``oio_slam.app.bench``.
"""

from __future__ import annotations

from oio_slam.app.bench import *  # noqa: F403 (re-exports the moved module)
from oio_slam.app.bench import __all__  # noqa: F401
