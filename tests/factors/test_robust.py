"""The shared robust kernels against GTSAM's mEstimators, and their use by the chunk factor."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError
from oio_slam.factors import rssi_batch_factor
from oio_slam.factors.keys import A, L
from oio_slam.factors.robust import kernel_loss, kernel_weight
from oio_slam.models.rssi import RssiModel


@pytest.mark.parametrize("kernel", ["huber", "tukey"])
def test_kernels_match_gtsam_mestimators(kernel):
    k = 1.3
    m = (
        gtsam.noiseModel.mEstimator.Huber
        if kernel == "huber"
        else gtsam.noiseModel.mEstimator.Tukey
    ).Create(k)
    e = np.linspace(-4.0, 4.0, 81)
    np.testing.assert_allclose(kernel_weight(e, kernel, k), [m.weight(x) for x in e], atol=1e-14)
    np.testing.assert_allclose(kernel_loss(e, kernel, k), [m.loss(x) for x in e], atol=1e-14)


def test_gaussian_kernel_is_plain_least_squares_and_unknown_kernels_are_refused():
    e = np.array([-3.0, 0.5, 10.0])
    np.testing.assert_array_equal(kernel_weight(e, "gaussian", 1.0), np.ones(3))
    np.testing.assert_array_equal(kernel_loss(e, "gaussian", 1.0), 0.5 * e * e)
    with pytest.raises(ConfigError, match="huber"):
        kernel_weight(e, "cauchy", 1.0)


def test_chunk_factor_rows_carry_the_shared_weights():
    """rssi_batch_factor's whitened rows are sqrt(w(e)) * e with w from kernel_weight."""
    model = RssiModel(n=1.5, sigma_db=2.0, min_range_m=1e-3)
    rng = np.random.default_rng(3)
    p = rng.normal(0.0, 0.3, (20, 3))
    lm, a = np.array([0.3, 0.1, 0.1]), -10.0
    z = model.predict(np.linalg.norm(p - lm, axis=1), a) + rng.normal(0.0, 6.0, 20)
    k = 1.2
    f = rssi_batch_factor((L(0), A(0)), p, z, model, "huber", k)
    v = gtsam.Values()
    v.insert(L(0), lm)
    v.insert(A(0), np.array([a]))
    e = (model.predict(np.linalg.norm(p - lm, axis=1), a) - z) / model.factor_sigma_db
    assert np.any(np.abs(e) > k)  # some rows are down-weighted
    want = 0.5 * np.sum(np.sqrt(kernel_weight(e, "huber", k)) ** 2 * e**2)
    assert f.error(v) == pytest.approx(want, rel=1e-9)
