"""The chunk factor with one sigma per reading (a heteroscedastic RSSI model)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, L, X

from oio_slam.errors import MeasurementError
from oio_slam.factors import rssi_batch_factor, rssi_factor
from oio_slam.models.rssi import RssiModel

MODEL = RssiModel(n=1.5, sigma_db=4.0, sigma_near_db=0.5, sigma_length_m=0.2, min_range_m=1e-3)


def _values(lm: np.ndarray, a_db: float, pose: gtsam.Pose3 | None = None) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(L(0), lm)
    v.insert(A(0), np.array([a_db]))
    if pose is not None:
        v.insert(X(0), pose)
    return v


def test_rows_are_whitened_by_their_own_sigma():
    """Gaussian kernel: row r of the chunk equals a single rssi_factor with noise sigma[r]
    (Jacobian rows and error), and a row with a smaller sigma weighs more."""
    rng = np.random.default_rng(3)
    p = rng.normal(0.0, 0.2, (6, 3))
    z = rng.normal(-15.0, 3.0, 6)
    lm = np.array([0.1, -0.05, 0.2])
    sigma = np.array([0.6, 1.0, 2.5, 4.0, 1.7, 3.3])
    f = rssi_batch_factor((L(0), A(0)), p, z, MODEL, "gaussian", 2.0, sigma)
    v = _values(lm, -8.0)
    Ab, b = f.linearize(v).jacobian()
    total = 0.0
    for r in range(len(z)):
        noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma[r])
        g = rssi_factor((X(0), L(0), A(0)), float(z[r]), MODEL, noise, gtsam.Pose3())
        vr = _values(lm, -8.0, gtsam.Pose3(gtsam.Rot3(), p[r]))
        Jr, br = g.linearize(vr).jacobian()
        np.testing.assert_allclose(Ab[r, :4], Jr[0, 6:10], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(b[r], br[0], rtol=1e-9, atol=1e-12)
        total += g.error(vr)
    assert f.error(v) == pytest.approx(total, rel=1e-12)
    # without sigmas every row is whitened by the model's factor sigma
    plain = rssi_batch_factor((L(0), A(0)), p, z, MODEL, "gaussian", 2.0)
    same = rssi_batch_factor(
        (L(0), A(0)), p, z, MODEL, "gaussian", 2.0, np.full(6, MODEL.factor_sigma_db)
    )
    assert plain.error(v) == same.error(v)


def test_bad_sigmas_are_refused():
    p, z = np.zeros((2, 3)), np.array([-10.0, -11.0])
    for bad in (np.array([1.0]), np.array([1.0, 0.0]), np.array([1.0, np.nan])):
        with pytest.raises(MeasurementError, match="sigma"):
            rssi_batch_factor((L(0), A(0)), p, z, MODEL, "huber", 2.0, bad)
