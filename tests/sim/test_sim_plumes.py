"""Plume models: the steady model against advection-diffusion theory, the puff model's
statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.errors import ConfigError, PlumeError
from oio_slam.sim.plume_base import PlumeModel
from oio_slam.sim.plumes import (
    PlumeSource,
    PuffPlume,
    PuffPlumeConfig,
    SteadyPlume,
    SteadyPlumeConfig,
    steady_point_source,
)

Q = 0.01
D = 5.0e-3


def _steady(wind=(0.07, 0.0, 0.0), floor=False, src=(0.0, 0.0, 0.5)):
    cfg = SteadyPlumeConfig(diffusivity_m2_s=D, wind_mps=wind, r_min_m=1e-6, floor_reflection=floor)
    return SteadyPlume((PlumeSource(position_m=src, emission_ppm_m3_s=Q),), cfg)


# --- steady model vs the analytic solution ---------------------------------------------------


@pytest.mark.parametrize("wind", [(0.0, 0.0, 0.0), (0.07, 0.0, 0.0), (0.03, -0.05, 0.0)])
def test_steady_satisfies_advection_diffusion_pde(wind):
    """Finite differences: U . grad c - D lap c = 0 away from the source."""
    pl = _steady(wind)
    u = np.asarray(wind)
    h = 1e-3
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = np.array([0.0, 0.0, 0.5]) + rng.uniform(-0.3, 0.3, 3)
        if np.linalg.norm(x - [0, 0, 0.5]) < 0.05:
            continue
        pts = [x]
        for a in range(3):
            e = np.zeros(3)
            e[a] = h
            pts += [x + e, x - e]
        c = pl.concentration(0.0, np.array(pts))
        grad = np.array([(c[1 + 2 * a] - c[2 + 2 * a]) / (2 * h) for a in range(3)])
        lap = sum((c[1 + 2 * a] - 2 * c[0] + c[2 + 2 * a]) / h**2 for a in range(3))
        adv = float(u @ grad)
        scale = abs(adv) + D * abs(lap) + D * np.linalg.norm(grad) / 0.1
        assert abs(adv - D * lap) < 1e-3 * scale


def test_steady_flux_through_sphere_equals_emission():
    """Advective + diffusive flux of c through a sphere about the source integrates to Q."""
    u = np.array([0.07, 0.0, 0.0])
    pl = _steady(tuple(u))
    src = np.array([0.0, 0.0, 0.5])
    rad, h = 0.05, 1e-5
    n_th, n_ph = 200, 200
    th = (np.arange(n_th) + 0.5) * math.pi / n_th
    ph = (np.arange(n_ph) + 0.5) * 2 * math.pi / n_ph
    T, P = np.meshgrid(th, ph, indexing="ij")
    n = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)
    x = src + rad * n
    c = pl.concentration(0.0, x)
    dcdn = (pl.concentration(0.0, x + h * n) - pl.concentration(0.0, x - h * n)) / (2 * h)
    flux = (
        (c * (n @ u) - D * dcdn)
        * rad**2
        * np.sin(T).ravel()
        * (math.pi / n_th)
        * (2 * math.pi / n_ph)
    )
    assert flux.sum() == pytest.approx(Q, rel=2e-3)


def test_steady_far_field_is_the_gaussian_plume():
    u = 0.07
    pl = _steady((u, 0.0, 0.0))
    x = 2.0
    y = np.linspace(-0.15, 0.15, 7)
    pts = np.stack([np.full_like(y, x), y, np.full_like(y, 0.5)], axis=1)
    gauss = Q / (4 * math.pi * D * x) * np.exp(-u * y**2 / (4 * D * x))
    np.testing.assert_allclose(pl.concentration(0.0, pts), gauss, rtol=0.05)


def test_steady_pure_diffusion_is_one_over_r_and_upwind_is_lower():
    pl = _steady((0.0, 0.0, 0.0))
    r = np.array([0.05, 0.1, 0.2, 0.4])
    c = pl.concentration(0.0, np.stack([r, 0 * r, 0.5 + 0 * r], axis=1))
    np.testing.assert_allclose(c * r, Q / (4 * math.pi * D), rtol=1e-12)
    windy = _steady((0.07, 0.0, 0.0))
    down, up = windy.concentration(0.0, np.array([[0.2, 0, 0.5], [-0.2, 0, 0.5]]))
    assert down > 10 * up


def test_steady_floor_reflection_has_no_flux_through_the_floor():
    pl = _steady((0.07, 0.0, 0.0), floor=True, src=(0.0, 0.0, 0.1))
    h = 1e-4
    for x, y in [(0.1, 0.0), (0.3, 0.05), (-0.05, 0.02)]:
        c_up, c_dn = pl.concentration(0.0, np.array([[x, y, h], [x, y, -h]]))
        assert c_up == pytest.approx(c_dn, rel=1e-9)
    no_floor = _steady((0.07, 0.0, 0.0), floor=False, src=(0.0, 0.0, 0.1))
    p = np.array([[0.2, 0.0, 0.05]])
    assert pl.concentration(0.0, p)[0] > no_floor.concentration(0.0, p)[0]


def test_response_weights_sum_linearly():
    cfg = SteadyPlumeConfig(floor_reflection=False)
    a = PlumeSource(position_m=(0.0, 0.0, 0.1), emission_ppm_m3_s=Q, weight=1.0)
    b = PlumeSource(position_m=(0.3, 0.1, 0.1), emission_ppm_m3_s=2 * Q, weight=0.25)
    both = SteadyPlume((a, b), cfg)
    pts = np.random.default_rng(1).uniform(-0.5, 0.5, (10, 3))
    expect = steady_point_source(
        pts, np.array(a.position_m), Q, cfg.diffusivity_m2_s, np.array(cfg.wind_mps), cfg.r_min_m
    ) + 0.25 * steady_point_source(
        pts,
        np.array(b.position_m),
        2 * Q,
        cfg.diffusivity_m2_s,
        np.array(cfg.wind_mps),
        cfg.r_min_m,
    )
    np.testing.assert_allclose(both.concentration(0.0, pts), expect, rtol=1e-12)
    np.testing.assert_array_equal(both.sources_m[0], a.position_m)


# --- puff model ------------------------------------------------------------------------------


def _puff(seed=0, **kw):
    src = (PlumeSource(position_m=(0.0, 0.0, 0.15), emission_ppm_m3_s=Q),)
    return PuffPlume(src, PuffPlumeConfig(**kw), np.random.default_rng(seed))


def test_puff_mass_is_conserved_without_dispersion_noise():
    """Integral of c over the half-space z >= 0 equals Q t before any puff is vented."""
    pl = _puff(meander_sigma_mps=0.0, meander_sigma_z_mps=0.0, puff_sigma_mps=0.0)
    t = 3.0
    pl.advance_to(t)
    h = 0.004
    xs = np.arange(-0.08, 0.32, h) + h / 2
    ys = np.arange(-0.08, 0.08, h) + h / 2
    zs = np.arange(0.0, 0.30, h) + h / 2
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    c = pl.concentration(t, np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1))
    released = pl.n_puffs * Q / pl.config.release_hz
    assert released == pytest.approx(Q * t, rel=0.05)
    assert c.sum() * h**3 == pytest.approx(released, rel=0.01)


@pytest.fixture(scope="module")
def puff_series():
    """120 s of a developed plume at 10 Hz, sampled on the centreline downwind."""
    pl = _puff(seed=7)
    dist = np.array([0.05, 0.15, 0.3, 0.6])
    pts = np.stack([dist, 0 * dist, 0.15 + 0 * dist], axis=1)
    pl.advance_to(30.0)
    c = np.array([pl.concentration(30.0 + 0.1 * k, pts) for k in range(1, 1201)])
    return dist, c


def test_puff_mean_decays_with_distance(puff_series):
    _, c = puff_series
    mean = c.mean(axis=0)
    assert np.all(np.diff(mean) < 0)
    assert mean[0] > 5 * mean[-1]


def test_puff_hit_rate_falls_with_distance_and_is_intermittent(puff_series):
    _, c = puff_series
    hits = (c > 0.2).mean(axis=0)  # 0.2 ppm: a clear MOX response
    assert np.all(np.diff(hits) < 0)
    assert 0.1 < hits[2] < 0.9 and 0.05 < hits[3] < 0.8
    # intermittent: hits come in bouts separated by blanks, not one long block
    onsets = np.count_nonzero(np.diff((c[:, 2] > 0.2).astype(int)) == 1)
    assert onsets >= 5


def test_puff_single_readings_scatter_widely(puff_series):
    _, c = puff_series
    cv = c.std(axis=0) / c.mean(axis=0)
    assert cv[2] > 1.0 and cv[3] > 1.0
    assert np.all(np.diff(cv) > 0)


def test_puff_same_seed_is_bit_identical_and_seeds_differ():
    pts = np.array([[0.2, 0.0, 0.15], [0.4, 0.05, 0.1]])
    a, b, c = _puff(seed=3), _puff(seed=3), _puff(seed=4)
    ra = [a.concentration(t, pts) for t in np.arange(1, 200) * 0.1]
    rb = [b.concentration(t, pts) for t in np.arange(1, 200) * 0.1]
    rc = [c.concentration(t, pts) for t in np.arange(1, 200) * 0.1]
    np.testing.assert_array_equal(np.array(ra), np.array(rb))
    assert not np.array_equal(np.array(ra), np.array(rc))


def test_puff_purge_and_time_rules():
    pl = _puff()
    assert isinstance(pl, PlumeModel)
    assert pl.concentration(0.0, np.zeros((0, 3))).shape == (0,)
    pl.advance_to(10.0)
    assert pl.n_puffs > 50
    assert pl.concentration(10.0, np.array([[0.1, 0.0, 0.15]]))[0] > 0
    with pytest.raises(PlumeError, match="backwards"):
        pl.concentration(5.0, np.zeros((1, 3)))
    pl.reset()
    assert pl.n_puffs == 0 and pl.t_s == 0.0
    assert pl.concentration(0.0, np.array([[0.1, 0.0, 0.15]]))[0] == 0.0


def test_puffs_are_vented_and_aged_out():
    aged = _puff(max_age_s=5.0)
    aged.advance_to(20.0)
    assert aged.n_puffs <= math.ceil(5.0 * aged.config.release_hz) + 1
    big = _puff()
    big.advance_to(20.0)
    small = _puff(room_min_m=(-0.5, -0.5, 0.0), room_max_m=(0.5, 0.5, 1.0))
    small.advance_to(20.0)
    assert big.n_puffs == pytest.approx(20.0 * big.config.release_hz, abs=2)
    assert small.n_puffs < 0.7 * big.n_puffs  # 0.07 m/s: ~7 s to the wall
    outside = small.concentration(20.0, np.array([[0.9, 0.0, 0.15]]))
    assert outside[0] < 1e-6


@pytest.mark.parametrize("pts", [np.zeros(3), np.zeros((2, 2)), np.array([[0.0, np.nan, 0.0]])])
def test_bad_points_raise_plume_error(pts):
    with pytest.raises(PlumeError):
        _puff().concentration(0.0, pts)
    with pytest.raises(PlumeError):
        _steady().concentration(0.0, pts)


@pytest.mark.parametrize(
    "kw",
    [
        {"release_hz": 0.0},
        {"dt_s": -1.0},
        {"wind_mps": (0.1, 0.0)},
        {"room_min_m": (3.0, -1.0, 0.0)},
        {"dt_s": 0.8},
        {"meander_sigma_mps": float("nan")},
    ],
)
def test_bad_puff_config_raises(kw):
    with pytest.raises(ConfigError):
        PuffPlumeConfig(**kw)


def test_bad_sources_raise():
    with pytest.raises(ConfigError):
        PlumeSource(position_m=(0.0, 0.0), emission_ppm_m3_s=1.0)
    with pytest.raises(ConfigError):
        PlumeSource(position_m=(0.0, 0.0, 0.0), emission_ppm_m3_s=0.0)
    with pytest.raises(ConfigError):
        SteadyPlume(())


def test_puff_small_and_large_queries_agree():
    """The few-point path and the blocked GEMM path give the same field."""
    pl = _puff(seed=2)
    pl.advance_to(20.0)
    pts = np.random.default_rng(0).uniform([-0.1, -0.3, 0.0], [0.8, 0.3, 0.4], (3000, 3))
    big = pl.concentration(20.0, pts)
    small = np.concatenate([pl.concentration(20.0, pts[i : i + 10]) for i in range(0, 3000, 10)])
    np.testing.assert_allclose(big, small, rtol=1e-9, atol=1e-12)
    assert big.max() > 1.0


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra.numpy import arrays  # noqa: E402

_coords = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(
    pts=arrays(np.float64, st.tuples(st.integers(0, 40), st.just(3)), elements=_coords),
    wind=st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.just(0.0)),
    t=st.floats(0.0, 20.0),
)
def test_any_query_is_finite_non_negative_and_shaped(pts, wind, t):
    steady = SteadyPlume(
        (PlumeSource(position_m=(0.1, -0.2, 0.1), emission_ppm_m3_s=Q),),
        SteadyPlumeConfig(wind_mps=wind),
    )
    puff = PuffPlume(
        (PlumeSource(position_m=(0.1, -0.2, 0.1), emission_ppm_m3_s=Q),),
        PuffPlumeConfig(wind_mps=wind),
        np.random.default_rng(0),
    )
    for pl in (steady, puff):
        c = pl.concentration(t, pts)
        assert c.shape == (pts.shape[0],)
        assert np.all(np.isfinite(c)) and np.all(c >= 0)
