"""External plume factories for the closed-loop tests (loaded with --plume / plume=...)."""

from __future__ import annotations

import numpy as np


class _Blob:
    def __init__(self, centre, fail_after_s: float | None = None, nan_after_s: float | None = None) -> None:
        self.sources_m = np.asarray([centre], dtype=float)
        self.fail_after_s = fail_after_s
        self.nan_after_s = nan_after_s

    def concentration(self, t_s, points_m):
        if self.fail_after_s is not None and t_s > self.fail_after_s:
            raise RuntimeError("recorded plume data ran out")
        d2 = ((np.asarray(points_m) - self.sources_m[0]) ** 2).sum(axis=1)
        c = 5.0 * np.exp(-0.5 * d2 / 0.15**2)
        if self.nan_after_s is not None and t_s > self.nan_after_s:
            c[:] = np.nan
        return c


def far_blob(seed: int) -> _Blob:
    return _Blob([0.10, -0.30, 0.15])


def failing(seed: int) -> _Blob:
    # the world's plume clock runs 30 s ahead of trial time (the pre-roll)
    return _Blob([0.10, -0.30, 0.15], fail_after_s=35.0)


def nan_after(seed: int) -> _Blob:
    return _Blob([0.10, -0.30, 0.15], nan_after_s=35.0)


def outside(seed: int) -> _Blob:
    return _Blob([2.0, 2.0, 1.5])
