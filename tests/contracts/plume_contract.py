"""The world protocol (oio_slam.sim.plume_base.PlumeModel), run against every plume model.

A subclass provides :meth:`PlumeContract.make`, a fresh plume for a seed. Queries follow the
protocol: plume times non-decreasing over a trial, points (N, 3) in the world frame.
"""

from __future__ import annotations

import numpy as np

from oio_slam.sim.plume_base import PlumeModel

#: plume times of the queries [s]: the simulator's 30 s pre-roll, then a few seconds of trial
TIMES_S = tuple(30.0 + 0.5 * i for i in range(20))


def _points(sources_m: np.ndarray) -> np.ndarray:
    """(N, 3) query points: the target source, points around it, and far corners [m]."""
    src = sources_m[0]
    rng = np.random.default_rng(0)
    near = src + rng.normal(0.0, 0.05, (30, 3))
    far = np.array([[0.4, -0.4, 0.05], [-0.3, 0.3, 0.4], [5.0, 5.0, 5.0]])
    return np.vstack([src, near, far])


class PlumeContract:
    """Base class of the plume contract tests; subclasses name themselves ``Test...``."""

    def make(self, seed: int) -> PlumeModel:
        raise NotImplementedError("a contract subclass builds its plume")

    def test_is_a_plume_with_finite_sources(self):
        plume = self.make(0)
        assert isinstance(plume, PlumeModel)
        src = np.asarray(plume.sources_m, dtype=float)
        assert src.ndim == 2 and src.shape[1] == 3 and src.shape[0] >= 1, src.shape
        assert np.all(np.isfinite(src))

    def test_concentration_is_finite_non_negative_one_per_point(self):
        plume = self.make(0)
        pts = _points(np.asarray(plume.sources_m))
        for t in TIMES_S:
            c = np.asarray(plume.concentration(t, pts))
            assert c.shape == (pts.shape[0],), (t, c.shape)
            assert np.all(np.isfinite(c)) and np.all(c >= 0.0), (t, c)

    def test_odour_reaches_the_air_around_the_target(self):
        plume = self.make(0)
        pts = _points(np.asarray(plume.sources_m))
        peak = max(float(np.max(plume.concentration(t, pts))) for t in TIMES_S)
        assert peak > 0.0, "no odour near the target source in 10 s"

    def test_no_points_and_repeated_times_are_fine(self):
        plume = self.make(0)
        assert np.asarray(plume.concentration(TIMES_S[0], np.zeros((0, 3)))).shape == (0,)
        pts = _points(np.asarray(plume.sources_m))
        a = np.asarray(plume.concentration(TIMES_S[1], pts)).copy()
        b = np.asarray(plume.concentration(TIMES_S[1], pts))
        np.testing.assert_array_equal(a, b)

    def test_a_seed_reproduces_the_world(self):
        runs = []
        for _ in range(2):
            plume = self.make(3)
            pts = _points(np.asarray(plume.sources_m))
            runs.append(np.array([plume.concentration(t, pts) for t in TIMES_S]))
        np.testing.assert_array_equal(runs[0], runs[1])

    def test_answers_do_not_alias_the_query(self):
        plume = self.make(0)
        pts = _points(np.asarray(plume.sources_m))
        before = pts.copy()
        c = np.asarray(plume.concentration(TIMES_S[0], pts))
        np.testing.assert_array_equal(pts, before)
        c[...] = -1.0  # scribbling on an answer must not change the world
        again = np.asarray(plume.concentration(TIMES_S[0], pts))
        assert np.all(again >= 0.0)
