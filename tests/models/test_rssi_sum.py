"""RssiModel.predict_sum / residual_sum: several sources summed in concentration."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.errors import MeasurementError
from oio_slam.models.rssi import RssiModel

MODEL = RssiModel(a_db=-10.0, n=1.6, sigma_db=2.0, near_field_m=0.015, min_range_m=0.005)


def _case(seed: int, m: int = 7, j: int = 4):
    rng = np.random.default_rng(seed)
    return (
        rng.uniform([0.0, -0.3, 0.05], [0.4, 0.3, 0.3], (m, 3)),
        rng.uniform([0.0, -0.3, 0.05], [0.4, 0.3, 0.3], (j, 3)),
        rng.uniform(-16.0, -6.0, j),
    )


def _numeric(f, x0: np.ndarray, h: float) -> np.ndarray:
    """Central differences of f (-> (M,)) in every element of x0: (M, *x0.shape)."""
    out = []
    for idx in np.ndindex(x0.shape):
        e = np.zeros_like(x0)
        e[idx] = h
        out.append((f(x0 + e) - f(x0 - e)) / (2.0 * h))
    return np.stack(out, axis=-1).reshape(-1, *x0.shape)


def test_one_source_is_the_single_source_model():
    x, src, a = _case(0, j=1)
    pred, d_src, d_a, d_x = MODEL.predict_sum(x, src, a)
    diff = src - x
    np.testing.assert_allclose(pred, MODEL.predict(np.linalg.norm(diff, axis=1), a[0]))
    np.testing.assert_allclose(d_src[:, 0], MODEL.gradient(diff), rtol=1e-12)
    np.testing.assert_allclose(d_a, 1.0)
    np.testing.assert_allclose(d_x, -MODEL.gradient(diff), rtol=1e-12)


def test_the_sum_is_in_concentration_converted_to_db_once():
    x, src, a = _case(1)
    pred = MODEL.predict_sum(x, src, a)[0]
    each = MODEL.predict(np.linalg.norm(src[None] - x[:, None], axis=2), a[None, :])
    np.testing.assert_allclose(pred, 10.0 * np.log10(np.sum(10.0 ** (each / 10.0), axis=1)))
    # a source far weaker than the others changes nothing, and does not underflow
    far = MODEL.predict_sum(x, np.vstack([src, [[5.0, 5.0, 5.0]]]), np.append(a, -400.0))
    np.testing.assert_allclose(far[0], pred, rtol=1e-12)
    assert np.all(np.isfinite(far[1])) and np.all(far[2][:, -1] < 1e-30)


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_jacobians_match_numerical_derivatives(seed):
    x, src, a = _case(seed)
    pred, d_src, d_a, d_x = MODEL.predict_sum(x, src, a)
    np.testing.assert_allclose(
        d_src, _numeric(lambda s: MODEL.predict_sum(x, s, a)[0], src, 1e-6), atol=1e-5
    )
    np.testing.assert_allclose(
        d_a, _numeric(lambda v: MODEL.predict_sum(x, src, v)[0], a, 1e-5), atol=1e-7
    )
    num_x = _numeric(lambda p: MODEL.predict_sum(p, src, a)[0], x, 1e-6)  # (M, M, 3)
    np.testing.assert_allclose(d_x, np.einsum("mmk->mk", num_x), atol=1e-5)
    np.testing.assert_allclose(d_a.sum(axis=1), 1.0)


def test_a_coincident_source_gives_no_position_derivative_but_keeps_its_share():
    tiny = RssiModel(a_db=-10.0, n=2.0, min_range_m=0.01)  # no near field: the clamp decides
    x = np.array([[0.2, 0.0, 0.1]])
    src = np.array([[0.2, 0.0, 0.1], [0.3, 0.1, 0.1]])
    pred, d_src, d_a, d_x = tiny.predict_sum(x, src, np.array([-10.0, -10.0]))
    assert np.isfinite(pred).all() and np.all(d_src[0, 0] == 0.0)
    assert d_a[0, 0] > 0.99 and np.all(np.isfinite(d_x))


def test_censored_readings_are_one_sided():
    model = MODEL.with_censor_db(-25.0)
    x, src, a = _case(5)
    pred = model.predict_sum(x, src, a)[0]
    z = np.full(pred.shape, -40.0)  # every reading a non-detection
    r, d_src, d_a, d_x = model.residual_sum(x, src, a, z)
    above = pred > model.censor_db
    np.testing.assert_allclose(r[above], pred[above] - model.censor_db)
    assert np.all(r[~above] == 0.0) and np.all(d_a[~above] == 0.0)
    # a detection is the plain residual, with the prediction's Jacobians
    zd = pred + 1.0
    assert np.all(zd > model.censor_db)
    r, d_src, d_a, d_x = model.residual_sum(x, src, a, zd)
    np.testing.assert_allclose(r, -1.0)
    np.testing.assert_allclose(d_a, model.predict_sum(x, src, a)[2])
    # both kinds in one call
    r, *_ = model.residual_sum(x, src, a, np.where(np.arange(len(z)) % 2 == 0, z, zd))
    np.testing.assert_allclose(r[1::2], -1.0)
    assert np.all(r[0::2] >= 0.0)


def test_bad_shapes_are_measurement_errors():
    x, src, a = _case(6)
    with pytest.raises(MeasurementError, match="one strength per source"):
        MODEL.predict_sum(x, src, a[:-1])
    with pytest.raises(MeasurementError, match="readings"):
        MODEL.residual_sum(x, src, a, np.zeros(len(x) + 1))
