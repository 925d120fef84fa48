"""The --plume loader: an external model drives the sensors; bad models fail with PlumeError."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.errors import PlumeError
from oio_slam.sim.loader import CheckedPlume, load_plume_factory, validate_plume
from oio_slam.sim.scenario import default_scenario
from oio_slam.sim.world import SimWorld


def test_loader_returns_a_checked_plume_seeded_by_the_trial_seed():
    a = load_plume_factory("sim_ext_plume:factory", 3)
    b = load_plume_factory("sim_ext_plume:factory", 3)
    c = load_plume_factory("sim_ext_plume:factory", 4)
    assert isinstance(a, CheckedPlume)
    assert a.sources_m.shape == (1, 3)
    np.testing.assert_array_equal(a.sources_m, b.sources_m)
    assert not np.array_equal(a.sources_m, c.sources_m)


@pytest.mark.parametrize("kind", ["mox", "ec"])
def test_external_plume_drives_the_sensors(kind):
    """The blob pulses 5 s on / 5 s off at the start pose; the readings must follow it."""
    world = SimWorld(default_scenario(kind), seed=1, plume="sim_ext_plume:factory")
    np.testing.assert_array_equal(world.truth.target_m, world.plume.sources_m[0])
    vals = {}
    for k in range(1, 401):  # 40 s, arm at rest at the start pose
        world.clock.sleep_until(0.1 * k)
        for s in world.nose.read():
            if kind == "ec" and s.t_step_s < 0.99:
                continue  # compare the end-of-step current
            vals.setdefault(round(s.t_s, 1), s.value)
    t = np.array(sorted(vals))
    v = np.array([vals[x] for x in t])
    plume_t = (t + world.preroll_s) % 10.0
    # sensor lag: compare the last second of each on-phase with the last second of each off-phase
    on = v[(plume_t >= 4.0) & (plume_t < 5.0)]
    off = v[(plume_t >= 9.0)]
    assert on.mean() > off.mean() + 5 * max(off.std(), 1e-12)


@pytest.mark.parametrize(
    "spec, match",
    [
        ("no_colon", "pkg.module:factory"),
        ("a:b:c", "pkg.module:factory"),
        ("not_a_module_xyz:factory", "cannot import"),
        ("sim_ext_plume:missing", "no callable"),
        ("sim_ext_plume:not_callable", "no callable"),
        ("sim_ext_plume:raises", "RuntimeError"),
        ("sim_ext_plume:bad_shape", "shape"),
        ("sim_ext_plume:bad_nan", "NaN"),
        ("sim_ext_plume:bad_negative", "negative"),
        ("sim_ext_plume:bad_sources", r"\(K, 3\)"),
    ],
)
def test_bad_external_plumes_fail_clearly(spec, match):
    with pytest.raises(PlumeError, match=match):
        load_plume_factory(spec, 0)


def test_a_plume_that_goes_bad_mid_trial_is_caught():
    world = SimWorld(default_scenario(), seed=0, plume="sim_ext_plume:goes_bad_later")
    world.clock.sleep_until(0.5)
    with pytest.raises(PlumeError, match="NaN"):
        world.clock.sleep_until(2.0)


def test_validate_rejects_objects_without_the_protocol_and_time_reversal():
    with pytest.raises(PlumeError, match="sources_m"):
        validate_plume(object())
    plume = load_plume_factory("sim_ext_plume:factory", 0)
    plume.concentration(5.0, np.zeros((1, 3)))
    with pytest.raises(PlumeError, match="backwards"):
        plume.concentration(4.0, np.zeros((1, 3)))
