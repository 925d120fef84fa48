"""A stand-in for an external plume (recorded data, GADEN, another simulator) for --plume tests.

Deliberately written without oio_slam: it only follows the world protocol of docs/contracts.md.
"""

from __future__ import annotations

import numpy as np


class PulsingBlob:
    """A Gaussian odour blob at a fixed place that is on for 5 s and off for 5 s."""

    def __init__(self, centre, sigma_m: float = 0.15, peak_ppm: float = 3.0) -> None:
        self.sources_m = np.asarray([centre], dtype=float)
        self.sigma_m = sigma_m
        self.peak_ppm = peak_ppm

    def concentration(self, t_s, points_m):
        d2 = ((np.asarray(points_m) - self.sources_m[0]) ** 2).sum(axis=1)
        on = (t_s % 10.0) < 5.0
        return self.peak_ppm * np.exp(-0.5 * d2 / self.sigma_m**2) * float(on)


def factory(seed: int) -> PulsingBlob:
    rng = np.random.default_rng(seed)
    # near the start pose's sensors (shoulder_pan -1.92: sensors about (-0.12, 0.43, 0.23))
    return PulsingBlob(np.array([-0.12, 0.43, 0.23]) + rng.normal(0.0, 0.01, 3))


def bad_shape(seed: int):
    class Bad:
        sources_m = np.zeros((1, 3))

        def concentration(self, t_s, points_m):
            return np.zeros(len(points_m) + 1)

    return Bad()


def bad_nan(seed: int):
    class Bad:
        sources_m = np.zeros((1, 3))

        def concentration(self, t_s, points_m):
            return np.full(len(points_m), np.nan)

    return Bad()


def bad_negative(seed: int):
    class Bad:
        sources_m = np.zeros((1, 3))

        def concentration(self, t_s, points_m):
            return -np.ones(len(points_m))

    return Bad()


def bad_sources(seed: int):
    class Bad:
        sources_m = np.zeros((3,))

        def concentration(self, t_s, points_m):
            return np.zeros(len(points_m))

    return Bad()


def goes_bad_later(seed: int):
    class Later:
        sources_m = np.zeros((1, 3))

        def concentration(self, t_s, points_m):
            return np.full(len(points_m), np.nan if t_s > 31.0 else 0.0)

    return Later()


def raises(seed: int):
    raise RuntimeError("no data file")


not_callable = 42
