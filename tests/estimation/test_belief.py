from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from oio_slam.control.policy_base import Workspace
from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.estimation.belief import (
    GridBelief,
    GridBeliefConfig,
    RssiLikelihood,
    workspace_cells,
)
from oio_slam.frontend.rssi import LogDistanceModel

MODEL = LogDistanceModel(
    a_db=-20.0, n=2.0, sigma_db=4.0, correlation_readings=4.0, near_field_m=0.05, detect_ppm=0.01
)


def _tiny(cells, **kw):
    cfg = GridBeliefConfig(strength_offsets_db=(-3.0, 0.0, 3.0), strength_prior_sigma_db=3.0, **kw)
    return GridBelief(np.asarray(cells, float), RssiLikelihood.from_model(MODEL), cfg)


def test_grid_posterior_matches_a_brute_force_likelihood_on_a_tiny_grid():
    # cells on the x axis, sensors at the origin and on the axis: ranges are whole millimetres
    cells = [[0.05, 0, 0], [0.12, 0, 0], [0.25, 0, 0], [0.40, 0, 0]]
    b = _tiny(cells)
    z = np.array([-8.0, MODEL.censor_db - 1.0, 3.0])  # detection, non-detection, detection
    p = np.array([[0.0, 0, 0], [0.6, 0, 0], [0.10, 0, 0]])
    b.update(z, p)

    s = MODEL.effective_sigma_db
    c = MODEL.censor_db
    offsets = np.array([-3.0, 0.0, 3.0])
    brute = np.zeros((4, 3))
    for i, x in enumerate(np.asarray(cells)):
        for m, off in enumerate(offsets):
            a = MODEL.a_db + off
            lik = math.exp(-0.5 * (off / 3.0) ** 2)
            for zr, pr in zip(z, p, strict=True):
                mu = MODEL.predict_rssi(float(np.linalg.norm(x - pr)), a)
                lik *= norm.cdf((c - mu) / s) if zr <= c else norm.pdf(zr, mu, s)
            brute[i, m] = lik
    brute /= brute.sum()
    np.testing.assert_allclose(b.joint(), brute, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b.weights(), brute.sum(axis=1), rtol=1e-9)
    assert b.n_readings == 3 and b.n_censored == 1


def test_non_detections_move_mass_away_from_where_the_sensor_was():
    b = GridBelief.for_workspace(Workspace(), MODEL, GridBeliefConfig(resolution_m=0.04))
    here = np.array([0.0, 0.3, 0.2])
    before = b.mass_within(here, 0.1)
    b.update(np.full(5, MODEL.censor_db - 2.0), np.tile(here, (5, 1)))
    assert b.mass_within(here, 0.1) < 0.6 * before
    assert b.density_ratio(here) < 0.5
    assert np.linalg.norm(b.peak() - here) > 0.1


def test_a_strong_reading_concentrates_the_belief_near_the_sensor():
    b = GridBelief.for_workspace(Workspace(), MODEL, GridBeliefConfig(resolution_m=0.04))
    here = np.array([0.3, 0.0, 0.2])
    strong = MODEL.predict_rssi(0.02)  # what a sensor 2 cm from the source reads
    before = b.mass_within(here, 0.1)
    b.update(np.full(4, strong), np.tile(here, (4, 1)))
    assert b.mass_within(here, 0.1) > 1.5 * before
    assert np.linalg.norm(b.mean() - here) < np.linalg.norm(b.fresh().mean() - here)
    cov = b.covariance()
    assert cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_information_is_zero_on_the_mirror_plane_and_positive_off_it():
    # two hypotheses mirrored in the plane y = 0: a reading on the plane cannot tell them apart
    b = _tiny([[0.3, 0.1, 0.2], [0.3, -0.1, 0.2]])
    rng = np.random.default_rng(0)
    pts = np.array([[0.3, 0.0, 0.2], [0.3, 0.08, 0.2], [0.0, 0.0, 0.2]])
    info = b.expected_information(pts, rng)
    assert info[0] == pytest.approx(0.0, abs=1e-12)
    assert info[2] == pytest.approx(0.0, abs=1e-12)
    assert info[1] > 0.05
    assert info[1] <= math.log(2.0) + 1e-9  # at most the entropy of two hypotheses
    info2, here = b.sensing_value(pts, 0.05, rng)
    np.testing.assert_allclose(info2, info)
    assert here[1] == pytest.approx(0.5, abs=0.1) and here[0] == 0.0


def test_sampling_is_reproducible_from_the_generator():
    b = GridBelief.for_workspace(Workspace(), MODEL, GridBeliefConfig(resolution_m=0.05))
    s1 = b.sample(np.random.default_rng(3))
    s2 = b.sample(np.random.default_rng(3))
    np.testing.assert_array_equal(s1[0], s2[0])
    np.testing.assert_array_equal(s1[1], s2[1])


def test_workspace_cells_stay_in_the_shell():
    ws = Workspace()
    c = workspace_cells(ws, 0.03)
    r = np.hypot(c[:, 0], c[:, 1])
    assert np.all((r >= ws.r_min_m) & (r <= ws.r_max_m))
    assert np.all((c[:, 2] >= ws.z_min_m - 1e-12) & (c[:, 2] <= ws.z_max_m + 1e-12))


def test_bad_input_is_a_clear_error():
    b = _tiny([[0.1, 0, 0]])
    with pytest.raises(MeasurementError, match="finite"):
        b.update([math.nan], [[0.0, 0, 0]])
    with pytest.raises(MeasurementError, match="positions"):
        b.log_likelihood([1.0, 2.0], [[0.0, 0, 0]])
    with pytest.raises(ConfigError):
        GridBeliefConfig(resolution_m=0.0)
    with pytest.raises(ConfigError):
        GridBeliefConfig(info_sigma="other")
    with pytest.raises(ConfigError):
        GridBelief(np.zeros((0, 3)), RssiLikelihood.from_model(MODEL))
