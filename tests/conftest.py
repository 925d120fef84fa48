"""Shared test set-up: the test worlds of tests/control/loop_plumes.py are importable from
every test folder (they are also loaded by name through the --plume protocol)."""

from __future__ import annotations

import sys
from pathlib import Path

_WORLDS = str(Path(__file__).resolve().parent / "control")
if _WORLDS not in sys.path:
    sys.path.insert(0, _WORLDS)
