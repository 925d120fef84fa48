"""A landmark group keeps every reading it was given, in order and bit for bit, across the
growth of its arrays; pruning a pair of hypotheses reads them from there."""

from __future__ import annotations

import numpy as np

from oio_slam.estimation import EstimatorConfig
from oio_slam.estimation.landmarks import LandmarkManager, _Group


def test_a_group_keeps_every_reading_across_growth():
    rng = np.random.default_rng(4)
    grp = _Group(0, [0])
    p = rng.normal(size=(100, 3))
    z = rng.normal(-30.0, 3.0, size=100)
    s = rng.uniform(1.0, 4.0, size=100)
    for k in range(100):
        grp.add(p[k], float(z[k]), float(s[k]))
        got = grp.readings()
        assert [len(a) for a in got] == [k + 1] * 3  # 16, 32, 64 and 128 slots on the way
    gp, gz, gs = grp.readings()
    assert np.array_equal(gp, p) and np.array_equal(gz, z) and np.array_equal(gs, s)
    assert gp.flags.c_contiguous and gp.shape == (100, 3)


def test_prune_over_many_readings_drops_the_hypothesis_they_rule_out():
    cfg = EstimatorConfig()
    model, n, a = cfg.rssi, 2.0, -10.0
    src, mirror = np.array([0.1, -0.3, 0.15]), np.array([0.1, 0.3, 0.15])
    rng = np.random.default_rng(5)
    m = LandmarkManager(cfg)
    m._groups[0] = _Group(0, [0, 1])
    m._group_of.update({0: 0, 1: 0})
    for _ in range(70):  # past the arrays' first growths
        q = src + rng.uniform(-0.15, 0.15, 3)
        pred = model.predict(float(np.linalg.norm(q - src)), a, n=n)
        m.record(0, q, float(pred))  # exact readings of the source at src
    assert m.n_observations(0) == m.n_observations(1) == 70
    assert m.prune({0: (src, a), 1: (mirror, a)}, n) == [1]
    assert m.live_in_group(0) == [0] and m.leaders() == {0}
