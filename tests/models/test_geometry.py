"""Sphere geometry: multilateration, mirror points, the shared Gauss-Newton refinement."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from oio_slam.models.geometry import mirror_points, multilaterate, refine_spheres


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_exact_spheres_in_3d_give_the_point(seed):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.5, 0.5, (8, 3))
    x = rng.uniform(-0.5, 0.5, 3)
    r = np.linalg.norm(c - x, axis=1)
    cands = multilaterate(c, r)
    assert len(cands) == 1
    np.testing.assert_allclose(cands[0].position_m, x, atol=1e-6)


def test_coplanar_centres_give_both_mirrors():
    rng = np.random.default_rng(1)
    c = np.column_stack([rng.uniform(-0.3, 0.3, (10, 2)), np.full(10, 0.2)])
    x = np.array([0.1, -0.05, 0.45])
    r = np.linalg.norm(c - x, axis=1)
    cands = multilaterate(c, r)
    assert len(cands) == 2
    zs = sorted(cd.position_m[2] for cd in cands)
    np.testing.assert_allclose(zs, [-0.05, 0.45], atol=1e-6)
    for cd in cands:
        np.testing.assert_allclose(cd.position_m[:2], x[:2], atol=1e-6)


def test_collinear_centres_are_degenerate():
    c = np.column_stack([np.linspace(0, 1, 6), np.zeros(6), np.zeros(6)])
    assert multilaterate(c, np.ones(6)) == []


def test_sphere_inversion_scales_every_distance_equally():
    """For sensors on a circle, the inverted point's distances are a constant multiple."""
    phi = np.linspace(-1.0, 1.0, 12)
    c = np.column_stack([0.3 * np.cos(phi), 0.3 * np.sin(phi), np.zeros_like(phi)])
    c = np.vstack([c, c + [0, 0, 1e-3]])  # a thin band so the sphere fit is defined
    x = np.array([0.4, 0.05, 0.0])
    inv = mirror_points(c, x)[1]
    ratio = np.linalg.norm(c - inv, axis=1) / np.linalg.norm(c - x, axis=1)
    assert np.ptp(ratio) < 1e-2 * ratio.mean()
    assert np.linalg.norm(inv - x) > 0.1


def test_refine_spheres_converges_from_a_nearby_start_and_stops_at_the_point():
    rng = np.random.default_rng(5)
    c = rng.uniform(-0.5, 0.5, (8, 3))
    x = np.array([0.1, -0.2, 0.3])
    r = np.linalg.norm(c - x, axis=1)
    out = refine_spheres(x + [0.02, -0.01, 0.015], c, r, np.ones(8))
    np.testing.assert_allclose(out, x, atol=1e-9)
    # the trilateration settings (more damping, looser stop) reach it too
    out = refine_spheres(
        x + [0.02, -0.01, 0.015], c, r, np.full(8, 100.0), damping=1e-6, tol_m=1e-7
    )
    np.testing.assert_allclose(out, x, atol=1e-7)


def test_multilateration_is_re_exported_for_one_release():
    from oio_slam.estimation import multilateration

    assert (
        multilateration.multilaterate is multilaterate
        and multilateration.mirror_points is mirror_points
    )
