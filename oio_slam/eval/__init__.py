"""Scoring of estimates against ground truth: set distances for maps of several sources."""

from __future__ import annotations

from oio_slam.eval.ospa import OSPA_CUTOFF_M, OSPA_ORDER, OspaResult, ospa

__all__ = ["OSPA_CUTOFF_M", "OSPA_ORDER", "OspaResult", "ospa"]
