"""RSSI belief maps (Experiment 2): trilateration and the policy on a synthetic signal."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from policy_fixtures import cyl as _cyl
from policy_fixtures import radial_nose

from oio_slam.control.beliefmap import (
    BeliefMapConfig,
    BeliefMapPolicy,
    sphere_from_observations,
    trilaterate,
)
from oio_slam.control.policy_base import Command, Policy, PolicyInput, Workspace
from oio_slam.errors import ConfigError
from oio_slam.types import Observation

WS = Workspace()
OFFSET = np.array([0.0, 0.015, 0.0])  # the two fingertip sensors, +-1.5 cm


class RangeWorld:
    """Log-distance world: rssi = A - 20 log10(d), range = d * lognormal noise (no plume flow).

    signal=False: clean air, every range is beyond max_range (no usable sphere).
    """

    def __init__(self, source_m, *, rel_noise=0.05, signal=True):
        self.sources_m = np.asarray(source_m, float).reshape(1, 3)
        self.rel_noise = rel_noise
        self.signal = signal

    def observe(self, t, sensors, rng):
        out = []
        for i, s in enumerate(sensors):
            d = float(np.linalg.norm(s - self.sources_m[0]))
            if self.signal:
                rng_m = d * math.exp(self.rel_noise * rng.standard_normal())
                rssi = -20 * math.log10(max(d, 1e-3))
            else:
                rng_m, rssi = 50.0, -80.0
            out.append(
                Observation(
                    t_s=t,
                    sensor_id=i,
                    rssi=rssi,
                    range_m=rng_m,
                    range_sigma_m=self.rel_noise * rng_m,
                    bout=False,
                    value=0.0,
                )
            )
        return tuple(out)


def fingertip_pair(p):
    return np.array([p - OFFSET, p + OFFSET])


def run_loop(
    policy, world, p0, *, steps, seed, max_move_m=0.05, empty=False, sensors_of=fingertip_pair
):
    """Closed loop on a point arm; returns the nose (mean sensor) path."""
    rng = np.random.default_rng(seed)
    noise = np.random.default_rng(seed + 100)
    policy.reset(p0, rng)
    p = np.asarray(p0, float).copy()
    path = [sensors_of(p).mean(axis=0)]
    for k in range(steps):
        sensors = sensors_of(p)
        obs = () if empty else world.observe(float(k), sensors, noise)
        cmd = policy.act(
            PolicyInput(
                k=k, t_s=float(k), world_t_ee=p.copy(), world_t_sensors=sensors, observations=obs
            )
        )
        assert isinstance(cmd, Command) and np.all(np.isfinite(cmd.world_t_target))
        d = cmd.world_t_target - p
        n = np.linalg.norm(d)
        p = p + (d if n <= max_move_m else d * (max_move_m / n))
        path.append(sensors_of(p).mean(axis=0))
    return np.array(path)


# --- trilateration -----------------------------------------------------------------------


def test_three_spheres_give_the_mirror_pair():
    src = np.array([0.1, 0.25, 0.15])
    centres = np.array([[0.2, 0.0, 0.1], [0.3, 0.1, 0.1], [0.1, 0.1, 0.1]])  # plane z = 0.1
    r = np.linalg.norm(centres - src, axis=1)
    fix = trilaterate(centres, r, np.full(3, 0.01))
    assert fix.kind == "pair"
    mirror = src * np.array([1, 1, -1]) + np.array([0, 0, 0.2])  # reflected through z = 0.1
    got = sorted(fix.points_m.tolist(), key=lambda q: q[2])
    assert np.allclose(got[0], mirror, atol=1e-6)
    assert np.allclose(got[1], src, atol=1e-6)
    assert np.all(fix.rms < 1e-6)


def test_four_consistent_spheres_give_one_point():
    rng = np.random.default_rng(0)
    src = np.array([0.05, 0.3, 0.12])
    centres = np.array(
        [[0.2, 0.0, 0.1], [0.3, 0.1, 0.25], [0.1, 0.1, 0.05], [0.25, 0.2, 0.3], [0.15, 0.05, 0.2]]
    )
    r = np.linalg.norm(centres - src, axis=1) + 0.003 * rng.standard_normal(5)
    fix = trilaterate(centres, r, np.full(5, 0.005))
    assert fix.kind == "single"
    assert np.linalg.norm(fix.points_m[0] - src) < 0.02


def test_degenerate_geometry():
    # Collinear centres: a circle of solutions, no fix.
    centres = np.array([[0.1, 0, 0.1], [0.2, 0, 0.1], [0.3, 0, 0.1]])
    assert trilaterate(centres, np.full(3, 0.2), np.full(3, 0.01)).kind == "none"
    # Fewer than three spheres.
    assert trilaterate(centres[:2], np.full(2, 0.2), np.full(2, 0.01)).kind == "none"
    # Spheres that do not meet: both candidates collapse to the closest point, finite.
    centres = np.array([[0.0, 0, 0.1], [0.3, 0, 0.1], [0.15, 0.3, 0.1]])
    fix = trilaterate(centres, np.full(3, 0.05), np.full(3, 0.01))
    assert fix.kind == "pair" and np.all(np.isfinite(fix.points_m))
    assert np.allclose(fix.points_m[0], fix.points_m[1], atol=1e-6)
    # A zero radius at a centre does not blow up (epsilon at the singularity).
    fix = trilaterate(centres, np.array([0.0, 0.3, 0.33]), np.full(3, 0.01))
    assert np.all(np.isfinite(fix.points_m))
    with pytest.raises(ConfigError):
        trilaterate(centres, np.ones(2), np.ones(3))


@given(
    st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(0.0, 0.4)),
    st.integers(0, 2**31 - 1),
)
@settings(max_examples=60, deadline=None)
def test_exact_ranges_recover_source(src, seed):
    """Noise-free spheres from four-plus non-coplanar centres meet at the source."""
    rng = np.random.default_rng(seed)
    src = np.array(src)
    centres = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.4], size=(5, 3))
    sv = np.linalg.svd(centres - centres.mean(0), compute_uv=False)
    r = np.linalg.norm(centres - src, axis=1)
    if sv[2] < 0.2 * sv[0] or r.min() < 0.02:
        return  # coplanar-ish draws are the pair case, tested above
    fix = trilaterate(centres, r, np.full(5, 0.01))
    assert fix.kind == "single"
    assert np.linalg.norm(fix.points_m[0] - src) < 1e-4


def test_sphere_window_from_two_sensors():
    obs = (
        Observation(
            t_s=1.0, sensor_id=0, rssi=-10, range_m=0.20, range_sigma_m=0.05, bout=False, value=0.0
        ),
        Observation(
            t_s=1.1, sensor_id=1, rssi=-11, range_m=0.26, range_sigma_m=0.05, bout=False, value=0.0
        ),
        Observation(
            t_s=1.1,
            sensor_id=1,
            rssi=-11,
            range_m=math.nan,
            range_sigma_m=0.05,
            bout=False,
            value=0.0,
        ),
    )
    sensors = np.array([[0.2, 0.0, 0.1], [0.2, 0.02, 0.1]])
    sph, dropped = sphere_from_observations(
        obs, sensors, sensors.mean(0), max_range_m=1.0, min_sigma_m=0.01
    )
    assert dropped == 1
    assert sph.lower_m == 0.20 and sph.upper_m == 0.26
    assert sph.radius_m == pytest.approx(0.23) and sph.sigma_m == pytest.approx(0.03)
    assert np.allclose(sph.centre_m, [0.2, 0.01, 0.1])
    # One sensor: its own range_sigma.
    sph, _ = sphere_from_observations(
        obs[:1], sensors, sensors[0], max_range_m=1.0, min_sigma_m=0.01
    )
    assert sph.sigma_m == 0.05
    # Beyond max range: no signal.
    sph, dropped = sphere_from_observations(
        obs[:2], sensors, sensors[0], max_range_m=0.1, min_sigma_m=0.01
    )
    assert sph is None and dropped == 2


# --- policy ----------------------------------------------------------------------------------


def test_policy_protocol():
    assert isinstance(BeliefMapPolicy(), Policy)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("src_cyl", [(0.28, 1.2, 0.10), (0.35, -0.4, 0.30), (0.18, 0.3, 0.05)])
def test_reaches_source(seed, src_cyl):
    src = _cyl(*src_cyl)
    p0 = _cyl(0.28, -1.2, 0.15)
    path = run_loop(BeliefMapPolicy(), RangeWorld(src), p0, steps=60, seed=seed)
    dist = np.linalg.norm(path - src, axis=1)
    assert dist.min() < 0.05, f"closest approach {dist.min():.3f} m"
    assert np.median(dist[-10:]) < 0.10


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reaches_source_with_noisier_ranges(seed):
    src = _cyl(0.28, 1.2, 0.10)
    world = RangeWorld(src, rel_noise=0.15)
    path = run_loop(BeliefMapPolicy(), world, _cyl(0.28, -1.2, 0.15), steps=70, seed=seed)
    dist = np.linalg.norm(path - src, axis=1)
    assert dist.min() < 0.10, f"closest approach {dist.min():.3f} m"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_offset_nose_reaches_source(seed):
    """Spheres are centred on the sensors; the nose, not the fingertip frame, goes to the fix."""
    src = _cyl(0.30, 1.0, 0.10)
    path = run_loop(
        BeliefMapPolicy(),
        RangeWorld(src),
        _cyl(0.25, -1.2, 0.2),
        steps=60,
        seed=seed,
        sensors_of=radial_nose,
    )
    dist = np.linalg.norm(path - src, axis=1)
    assert dist.min() < 0.05, f"closest nose approach {dist.min():.3f} m"


def test_no_signal_searches_within_workspace():
    p0 = _cyl(0.25, 0.0, 0.15)
    policy = BeliefMapPolicy()
    path = run_loop(policy, RangeWorld(_cyl(0.3, 1.0, 0.1), signal=False), p0, steps=100, seed=5)
    az = np.arctan2(path[:, 1], path[:, 0])
    r = np.hypot(path[:, 0], path[:, 1])
    assert az.max() > WS.azimuth_max_rad - 0.1 and az.min() < WS.azimuth_min_rad + 0.1
    tol = 1e-9
    assert np.all((r >= WS.r_min_m - tol) & (r <= WS.r_max_m + tol))
    assert np.all((path[:, 2] >= WS.z_min_m - tol) & (path[:, 2] <= WS.z_max_m + tol))
    assert policy.mode == "search" and policy.n_dropped == 200


def _obs_at(t, sensor_id, range_m, rssi=-5.0):
    return Observation(
        t_s=t,
        sensor_id=sensor_id,
        rssi=rssi,
        range_m=range_m,
        range_sigma_m=0.02,
        bout=False,
        value=0.0,
    )


def test_stale_spheres_are_forgotten():
    policy = BeliefMapPolicy(BeliefMapConfig(sphere_ttl_steps=4))
    p = _cyl(0.25, 0.0, 0.15)
    policy.reset(p, np.random.default_rng(0))
    inp = dict(world_t_ee=p, world_t_sensors=p[None])
    policy.act(PolicyInput(k=0, t_s=0.0, observations=(_obs_at(0.0, 0, 0.3),), **inp))
    assert len(policy.spheres) == 1
    for k in range(1, 6):  # clean air from now on: no new sphere
        cmd = policy.act(PolicyInput(k=k, t_s=float(k), observations=(_obs_at(k, 0, 50.0),), **inp))
    assert len(policy.spheres) == 0 and policy.mode == "search"
    assert np.all(np.isfinite(cmd.world_t_target))


def test_mirror_under_the_table_is_dropped():
    """Spheres from a horizontal arc: the mirror pair straddles the plane z = 0.10; the one
    below the table (z = -0.10) cannot be reached and is never the goal."""
    src = _cyl(0.30, 0.2, 0.30)
    policy = BeliefMapPolicy()
    policy.reset(_cyl(0.25, 0.0, 0.15), np.random.default_rng(1))
    for k in range(6):
        p = _cyl(0.25 + 0.01 * (k % 2), -0.3 + 0.12 * k, 0.10)
        d = float(np.linalg.norm(p - src))
        policy.act(
            PolicyInput(
                k=k,
                t_s=float(k),
                world_t_ee=p,
                world_t_sensors=p[None],
                observations=(_obs_at(float(k), 0, d),),
            )
        )
    assert policy.fix.kind != "none"
    assert np.all(policy.fix.points_m[:, 2] > 0.0)  # the mirror at z = -0.10 was dropped
    assert policy.goal is not None and np.linalg.norm(policy.goal - src) < 0.03


def test_empty_observations_search():
    p0 = _cyl(0.25, 0.0, 0.15)
    path = run_loop(BeliefMapPolicy(), None, p0, steps=20, seed=6, empty=True)
    assert np.linalg.norm(path[-1] - p0) > 0.1


def test_config_validation():
    with pytest.raises(ConfigError):
        BeliefMapConfig(n_spheres=2)
    with pytest.raises(ConfigError):
        BeliefMapConfig(max_range_m=-1.0)
    with pytest.raises(ConfigError):
        BeliefMapConfig.from_mapping({"spheres": 5})
    assert BeliefMapConfig.from_mapping({"n_spheres": 6}).n_spheres == 6


def test_seed_reproduces_path():
    src = _cyl(0.28, 1.0, 0.12)
    a = run_loop(BeliefMapPolicy(), RangeWorld(src), _cyl(0.28, -1.0, 0.15), steps=40, seed=7)
    b = run_loop(BeliefMapPolicy(), RangeWorld(src), _cyl(0.28, -1.0, 0.15), steps=40, seed=7)
    assert np.array_equal(a, b)
