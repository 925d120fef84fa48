"""External plume factories for the closed-loop tests (loaded with --plume / plume=...)."""

from __future__ import annotations

import math

import numpy as np


class _Blob:
    def __init__(
        self, centre, fail_after_s: float | None = None, nan_after_s: float | None = None
    ) -> None:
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


class _Zero:
    """Clean air everywhere; the target sits where the exploration sweep passes."""

    def __init__(self, source) -> None:
        self.sources_m = np.asarray([source], dtype=float)

    def concentration(self, t_s, points_m):
        return np.zeros(np.asarray(points_m).shape[0])


class _Decoy(_Blob):
    """Odour peaks at ``centre`` while the scored target is elsewhere (a vial with no smell)."""

    def __init__(self, centre, target) -> None:
        super().__init__(centre)
        self._centre = self.sources_m.copy()
        self.sources_m = np.asarray([target], dtype=float)

    def concentration(self, t_s, points_m):
        d2 = ((np.asarray(points_m) - self._centre[0]) ** 2).sum(axis=1)
        return 5.0 * np.exp(-0.5 * d2 / 0.10**2)


# on the exploration sweep's first lap (nose radius ~0.30 m, height ~0.14 m about the pan axis)
SWEPT_TARGET = (0.0388 + 0.30 * np.cos(-1.2), 0.30 * np.sin(-1.2), 0.14)
SWEPT_DECOY = (0.0388 + 0.30 * np.cos(0.9), 0.30 * np.sin(0.9), 0.14)


def zero_field(seed: int) -> _Zero:
    return _Zero(SWEPT_TARGET)


def decoy(seed: int) -> _Decoy:
    return _Decoy(SWEPT_DECOY, SWEPT_TARGET)


def swept_blob(seed: int) -> _Blob:
    b = _Blob(SWEPT_TARGET)
    return b


class FlickerPlume:
    """A Gaussian blob whose peak flickers (seeded): a time-varying PlumeModel for tests."""

    def __init__(self, seed, source_m=(0.0, 0.28, 0.1), sigma_m=0.07):
        self.sources_m = np.asarray(source_m, dtype=float).reshape(1, 3)
        self.sigma = sigma_m
        self._rng = np.random.default_rng(seed)
        self._t = -math.inf

    def concentration(self, t_s, points_m):
        if t_s < self._t:
            raise AssertionError("time went backwards")
        self._t = t_s
        peak = 10.0 * self._rng.uniform(0.3, 1.0)
        d2 = np.sum((np.asarray(points_m) - self.sources_m[0]) ** 2, axis=1)
        return peak * np.exp(-0.5 * d2 / self.sigma**2)
