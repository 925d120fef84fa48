"""The PlumeModel protocol (the world protocol of docs/contracts.md)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class PlumeModel(Protocol):
    """Any odour world. ``sources_m[0]`` is the target source.

    sources_m: (K, 3) true source positions, world frame (robot base, z up) [m], for scoring.
    concentration(t_s, points_m): points_m (N, 3) world frame [m] -> (N,) concentration
    [ppm] >= 0. t_s is non-decreasing over a trial; a model may keep state and advance to t_s.
    """

    sources_m: np.ndarray

    def concentration(self, t_s: float, points_m: np.ndarray) -> np.ndarray: ...
