"""The grid belief under a mean model that carries the plume's drift (RssiModel.drift_per_m)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import norm

from oio_slam.estimation.belief import GridBelief, GridBeliefConfig, RssiLikelihood
from oio_slam.models.rssi import RssiModel

ISO = RssiModel(
    a_db=-13.0, n=2.0, sigma_db=4.0, near_field_m=0.02, detect_ppm=0.01, correlation_readings=2.0
)
DRIFT = dataclasses.replace(ISO, drift_per_m=(15.0, 0.0, 0.0))
OFFSETS = np.array([-3.0, 0.0, 3.0])


def _cells() -> np.ndarray:
    """A 2-D sheet of cells, 2 cm apart, z = 0.1 m (whole millimetre coordinates)."""
    xs = np.arange(-0.2, 0.2001, 0.02)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, 0.1)])


def _belief(model, cells, residuals="inflated") -> GridBelief:
    cfg = GridBeliefConfig(
        strength_offsets_db=tuple(OFFSETS),
        strength_prior_sigma_db=3.0,
        residuals=residuals,
        ar1_chain="nose",
    )
    return GridBelief(cells, RssiLikelihood.from_model(model), cfg)


def test_each_cell_takes_the_drift_of_its_offset_to_the_sensor():
    """Brute force: every (cell, strength) log-likelihood is that of predict_offsets at the
    cell, a detection a Gaussian, a non-detection its Gaussian CDF."""
    cells = np.array([[0.0, 0, 0.1], [0.05, 0, 0.1], [-0.05, 0, 0.1], [0.0, 0.08, 0.1]])
    b = _belief(DRIFT, cells)
    c = DRIFT.censor_db
    z = np.array([4.0, c - 1.0, -6.0])
    p = np.array([[0.1, 0.0, 0.1], [-0.15, 0.0, 0.1], [0.02, 0.12, 0.1]])
    ll = b.log_likelihood(z, p)
    s = DRIFT.effective_sigma_db
    want = np.zeros((len(cells), len(OFFSETS)))
    for zr, pr in zip(z, p, strict=True):
        mu = DRIFT.predict_offsets(pr - cells, DRIFT.a_db + OFFSETS[None, :].T).T  # (N, nA)
        want += norm.logcdf((c - mu) / s) if zr <= c else norm.logpdf(zr, mu, s)
    np.testing.assert_allclose(ll, want, atol=0.15)  # the prediction's 1 mm range bins
    # the drift is what differs from the isotropic belief
    assert np.max(np.abs(ll - _belief(ISO, cells).log_likelihood(z, p))) > 5.0


@pytest.mark.parametrize("residuals", ["inflated", "ar1"])
def test_readings_of_a_drifting_plume_are_located_by_the_drift_model(residuals):
    """Noise-free readings of a plume with drift along +x: the drift model's peak is the
    source; the isotropic one puts it off the source."""
    cells = _cells()
    src = np.array([0.0, 0.0, 0.1])
    ring = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    sensors = src + 0.12 * np.column_stack([np.cos(ring), np.sin(ring), np.zeros(12)])
    z = DRIFT.predict_offsets(sensors - src)
    z = np.where(z <= DRIFT.censor_db, DRIFT.censor_db - 1.0, z)
    drift, iso = _belief(DRIFT, cells, residuals), _belief(ISO, cells, residuals)
    for k, (zr, pr) in enumerate(zip(z, sensors, strict=True)):
        drift.update([zr], pr[None, :], sensor_ids=[0], step=k)
        iso.update([zr], pr[None, :], sensor_ids=[0], step=k)
    assert np.linalg.norm(drift.peak() - src) < 0.011
    assert np.linalg.norm(iso.peak() - src) > 0.03
    assert drift.mass_within(src, 0.03) > iso.mass_within(src, 0.03)


def test_zero_drift_belief_is_the_isotropic_one_bit_for_bit():
    cells = _cells()
    rng = np.random.default_rng(4)
    a = _belief(ISO, cells, "ar1")
    b = _belief(dataclasses.replace(ISO, drift_per_m=(0.0, 0.0, 0.0)), cells, "ar1")
    assert not b.drift
    for k in range(6):
        p = rng.uniform(-0.2, 0.2, size=(1, 3))
        z = [float(rng.uniform(-20, 5))]
        a.update(z, p, step=k, sensor_ids=[0])
        b.update(z, p, step=k, sensor_ids=[0])
    np.testing.assert_array_equal(a.weights(), b.weights())
