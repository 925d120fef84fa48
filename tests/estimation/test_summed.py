"""Batch fit of several sources: the summed model against one landmark per reading."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.errors import MeasurementError
from oio_slam.estimation.summed import fit_sources
from oio_slam.models.rssi import RssiModel

MODEL = RssiModel(a_db=-10.0, n=1.5, sigma_db=1.0, min_range_m=1e-3, max_range_m=1e3)
SOURCES = np.array([[0.30, -0.06, 0.12], [0.30, 0.08, 0.14]])
STRENGTHS = np.array([-10.0, -11.0])


def _readings(seed: int):
    """Sensors on a grid around both sources, readings summed in concentration, 1 dB noise."""
    rng = np.random.default_rng(seed)
    g = np.stack(
        np.meshgrid(
            np.linspace(0.15, 0.45, 6), np.linspace(-0.2, 0.2, 7), np.linspace(0.05, 0.3, 4)
        ),
        axis=-1,
    ).reshape(-1, 3)
    z = MODEL.predict_sum(g, SOURCES, STRENGTHS)[0] + rng.normal(0.0, MODEL.sigma_db, len(g))
    p0 = SOURCES + rng.normal(0.0, 0.03, SOURCES.shape)
    a0 = STRENGTHS + rng.normal(0.0, 2.0, 2)
    return g, z, p0, a0


def test_the_summed_model_recovers_overlapping_sources_and_one_per_reading_is_biased():
    sensors, z, p0, a0 = _readings(0)
    fit = fit_sources(MODEL, sensors, z, p0, a0, association="sum")
    one = fit_sources(MODEL, sensors, z, p0, a0, association="one")
    # within 3 sigma of the Cramer-Rao bound of this layout (about 9 mm and 0.4 dB per source)
    err = np.linalg.norm(fit.positions_m - SOURCES, axis=1)
    assert np.all(err < 0.027), err
    np.testing.assert_allclose(fit.strengths_db, STRENGTHS, atol=1.2)
    # whitened cost per reading near 1: the model explains the readings to their noise
    assert 2.0 * fit.cost / len(z) == pytest.approx(1.0, abs=0.25)
    # one source per reading cannot explain the overlap: a higher cost, the strengths pulled
    # up (each source takes the other's odour for its own)
    assert one.cost > 1.1 * fit.cost and one.rounds >= 2
    assert np.mean(one.strengths_db - STRENGTHS) > np.mean(fit.strengths_db - STRENGTHS) + 1.0
    assert np.max(np.linalg.norm(one.positions_m - SOURCES, axis=1)) > np.max(err)


def test_bad_input_is_a_measurement_error():
    sensors, z, p0, a0 = _readings(1)
    with pytest.raises(MeasurementError, match="readings"):
        fit_sources(MODEL, sensors, z[:-1], p0, a0)
    with pytest.raises(MeasurementError, match="association"):
        fit_sources(MODEL, sensors, z, p0, a0, association="all")  # type: ignore[arg-type]
    with pytest.raises(MeasurementError, match="finite"):
        fit_sources(MODEL, sensors, np.full_like(z, np.nan), p0, a0)
