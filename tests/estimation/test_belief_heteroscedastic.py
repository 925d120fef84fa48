"""The grid belief with a residual sigma that grows with the sensor-source distance."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import norm

from oio_slam.app.ideal_posterior import hdr_mask
from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.estimation.belief import GridBelief, GridBeliefConfig, RssiLikelihood
from oio_slam.models.rssi import RssiModel, ar1_phi

HETERO = RssiModel(
    a_db=-13.0,
    n=2.0,
    sigma_db=7.0,
    sigma_near_db=1.2,
    sigma_length_m=0.12,
    near_field_m=0.03,
    detect_ppm=0.01,
    correlation_readings=11.0,
)
CONSTANT = dataclasses.replace(HETERO, sigma_near_db=0.0)
CELLS = np.array([[0.03, 0, 0], [0.08, 0, 0], [0.20, 0, 0], [0.45, 0, 0]])
OFFSETS = np.array([-3.0, 0.0, 3.0])


def _tiny(model, cells=CELLS, **kw):
    kw.setdefault("sigma_profile", "model")
    cfg = GridBeliefConfig(strength_offsets_db=tuple(OFFSETS), strength_prior_sigma_db=3.0, **kw)
    return GridBelief(np.asarray(cells, float), RssiLikelihood.from_model(model), cfg)


def _prior() -> np.ndarray:
    pa = np.exp(-0.5 * (OFFSETS / 3.0) ** 2)
    return np.tile(pa / pa.sum(), (len(CELLS), 1)) / len(CELLS)


def _mu(model, x, p) -> float:
    return float(model.predict(float(np.linalg.norm(np.asarray(x) - np.asarray(p)))))


def test_each_cell_takes_the_sigma_of_its_own_distance_with_its_normalisation():
    # ranges are whole millimetres (the belief's range bins): the brute force is exact
    b = _tiny(HETERO)
    c = HETERO.censor_db
    z = np.array([12.0, c - 1.0, -2.0])  # detection next to the sensor, non-detection, far one
    p = np.array([[0.0, 0, 0], [0.9, 0, 0], [0.12, 0, 0]])
    b.update(z, p)
    lik = np.zeros((len(CELLS), len(OFFSETS)))
    for i, x in enumerate(CELLS):
        for m, off in enumerate(OFFSETS):
            v = 1.0
            for zr, pr in zip(z, p, strict=True):
                d = float(np.linalg.norm(x - pr))
                s = HETERO.factor_sigma_at(d)
                mu = _mu(HETERO, x, pr) + off
                v *= norm.cdf((c - mu) / s) if zr <= c else norm.pdf(zr, mu, s)
            lik[i, m] = v
    joint = _prior() * lik
    np.testing.assert_allclose(b.joint(), joint / joint.sum(), rtol=1e-9, atol=1e-15)
    assert b.log_evidence == pytest.approx(math.log(joint.sum()), rel=1e-10)
    # the sigma really differs between cells (else the test says nothing)
    s_cells = HETERO.factor_sigma_at(np.linalg.norm(CELLS, axis=1))
    assert s_cells.max() > 2.0 * s_cells.min()


def test_ar1_chains_standardised_residuals_the_exact_multivariate_normal():
    """cov_ij = s(d_i) s(d_j) phi^|k_i - k_j|: the prewhitened posterior and evidence match it."""
    from scipy.stats import multivariate_normal

    b = _tiny(HETERO, residuals="ar1", ar1_chain="nose")
    steps = np.array([0, 1, 3, 4])
    z = np.array([14.0, 9.0, 2.0, -6.0])
    assert np.all(z > HETERO.censor_db)
    p = np.array([[0.0, 0, 0], [0.02, 0, 0], [0.13, 0, 0], [0.6, 0, 0]])
    for k, zr, pr in zip(steps, z, p, strict=True):
        b.update([zr], [pr], step=int(k))
    phi = ar1_phi(HETERO.correlation_readings)
    lik = np.zeros((len(CELLS), len(OFFSETS)))
    for i, x in enumerate(CELLS):
        s = HETERO.sigma_at(np.linalg.norm(x - p, axis=1))
        cov = np.outer(s, s) * phi ** np.abs(steps[:, None] - steps[None, :])
        for m, off in enumerate(OFFSETS):
            mu = np.array([_mu(HETERO, x, pr) for pr in p]) + off
            lik[i, m] = multivariate_normal(mean=mu, cov=cov).pdf(z)
    joint = _prior() * lik
    np.testing.assert_allclose(b.joint(), joint / joint.sum(), rtol=1e-9, atol=1e-15)
    assert b.log_evidence == pytest.approx(math.log(joint.sum()), rel=1e-10)


@pytest.mark.parametrize("residuals", ["inflated", "ar1"])
def test_a_flat_sigma_profile_gives_the_constant_models_posterior(residuals):
    """sigma_near_db = sigma_db takes the heteroscedastic path with sigma_db at every distance:
    the same posterior, evidence and sensing value as the constant model."""
    flat = dataclasses.replace(CONSTANT, sigma_near_db=CONSTANT.sigma_db)
    assert flat.heteroscedastic and not CONSTANT.heteroscedastic
    kw = {"residuals": residuals, "ar1_chain": "nose"}
    a, b = _tiny(flat, **kw), _tiny(CONSTANT, **kw)
    assert a.heteroscedastic and not b.heteroscedastic
    rng = np.random.default_rng(2)
    for k in range(12):
        p = rng.uniform(-0.2, 0.5, (1, 3))
        z = rng.normal(-5.0, 8.0, 1)
        a.update(z, p, step=k)
        b.update(z, p, step=k)
    np.testing.assert_allclose(a.joint(), b.joint(), rtol=1e-12, atol=1e-300)
    assert a.log_evidence == pytest.approx(b.log_evidence, rel=1e-12)
    pts = rng.uniform(-0.2, 0.5, (6, 3))
    # the flat profile's level ladder runs on past the constant one's last level: the first
    # bins are the same, so the information can only be larger
    ia = a.expected_information(pts, np.random.default_rng(0))
    ib = b.expected_information(pts, np.random.default_rng(0))
    assert np.all(ia >= ib - 1e-12)


def _box_cells(h: float = 0.02) -> np.ndarray:
    g = np.arange(0.0, 0.16 + 1e-9, h)
    X, Y, Z = np.meshgrid(g, g, np.arange(0.0, 0.08 + 1e-9, h), indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])


def _draw_readings(model, source, sensors, a_db, rng):
    """Readings drawn from the heteroscedastic model itself: independent, sigma_at(true d),
    censored at the detection level."""
    d = np.linalg.norm(sensors - source, axis=1)
    z = model.predict(d, a_db) + model.sigma_at(d) * rng.standard_normal(len(d))
    return np.where(z <= model.censor_db, model.censor_db - 1.0, z)


def test_near_readings_concentrate_the_heteroscedastic_belief_and_not_the_constant_one():
    cells = _box_cells()
    source = np.array([0.08, 0.06, 0.04])
    rng = np.random.default_rng(7)
    # a path that passes the source within a few cm, and readings farther out
    near = source + rng.normal(0.0, 0.015, (12, 3))
    far = source + rng.uniform(-0.12, 0.12, (12, 3))
    sensors = np.vstack([near, far])
    z = _draw_readings(HETERO, source, sensors, HETERO.a_db, rng)
    beliefs = {}
    for name, model in (("hetero", HETERO), ("constant", CONSTANT)):
        b = _tiny(model, cells)
        b.update(z, sensors)
        beliefs[name] = b
    h, c = beliefs["hetero"], beliefs["constant"]
    assert h.mass_within(source, 0.03) > 0.6
    assert h.mass_within(source, 0.03) > 3.0 * c.mass_within(source, 0.03)
    assert np.linalg.norm(h.peak() - source) <= 0.03
    assert np.count_nonzero(hdr_mask(h.weights(), 0.9)) < 0.3 * np.count_nonzero(
        hdr_mask(c.weights(), 0.9)
    )


def test_the_heteroscedastic_posterior_is_calibrated_on_its_own_model():
    """40 small trials drawn from the model (the source a uniform cell, its strength from the
    prior, readings at random points of the box, independent): the truth lies in the 90 %
    highest-density region in about 90 % of them."""
    model = dataclasses.replace(HETERO, correlation_readings=1.0, sigma_length_m=0.06)
    cells = _box_cells()
    rng = np.random.default_rng(11)
    template = _tiny(model, cells)
    pa = np.exp(-0.5 * (OFFSETS / 3.0) ** 2)
    hits, masses = 0, []
    for _ in range(40):
        j = int(rng.integers(len(cells)))
        a = model.a_db + float(rng.choice(OFFSETS, p=pa / pa.sum()))
        sensors = rng.uniform([0.0, 0.0, 0.0], [0.16, 0.16, 0.08], (15, 3))
        b = template.fresh()
        b.update(_draw_readings(model, cells[j], sensors, a, rng), sensors)
        hits += bool(hdr_mask(b.weights(), 0.9)[j])
        masses.append(b.weights()[j])
    assert 31 <= hits <= 39  # binomial(40, 0.9): mean 36, sd 1.9
    # and the posterior is informative: far from the flat prior's 1 / N on the truth
    assert np.median(masses) > 3.0 / len(cells)


def test_outcome_levels_are_finer_near_the_source():
    edges = _tiny(HETERO).outcome_edges_db
    b = _tiny(HETERO)
    steps = np.diff(edges)
    assert edges[0] == HETERO.censor_db
    assert edges[-1] >= b._mu_tab.max()  # the ladder reaches the largest prediction
    assert steps[-1] < 0.5 * steps[0]  # the top steps (near the source) are the fine ones
    # the constant model keeps its few levels in units of its one sigma
    c = _tiny(CONSTANT).outcome_edges_db
    lv = np.concatenate([[0.0], GridBeliefConfig().info_levels_db])
    np.testing.assert_allclose(c, CONSTANT.censor_db + CONSTANT.sigma_db * lv)


def test_the_default_profile_is_constant():
    assert GridBeliefConfig().sigma_profile == "constant"
    b = GridBelief(CELLS, RssiLikelihood.from_model(HETERO), GridBeliefConfig())
    assert not b.heteroscedastic and b.likelihood.heteroscedastic


def test_a_constant_sigma_profile_is_the_far_field_model_bit_for_bit():
    a = _tiny(HETERO, sigma_profile="constant")
    b = _tiny(CONSTANT)
    assert not a.heteroscedastic
    z = np.array([12.0, HETERO.censor_db - 1.0, -2.0])
    p = np.array([[0.0, 0, 0], [0.9, 0, 0], [0.12, 0, 0]])
    a.update(z, p)
    b.update(z, p)
    np.testing.assert_array_equal(a.joint(), b.joint())
    np.testing.assert_array_equal(a.outcome_edges_db, b.outcome_edges_db)
    with pytest.raises(ConfigError, match="sigma_profile"):
        GridBeliefConfig(sigma_profile="near")


@pytest.mark.parametrize("residuals", ["inflated", "ar1"])
def test_readings_not_yet_settled_keep_the_far_sigma(residuals):
    c = HETERO.censor_db
    z = np.array([12.0, c - 1.0, -2.0, 9.0])
    p = np.array([[0.0, 0, 0], [0.9, 0, 0], [0.12, 0, 0], [0.02, 0, 0]])
    kw = {"residuals": residuals, "ar1_chain": "nose"}
    moving = _tiny(HETERO, **kw)
    moving.update(z, p, still_s=np.zeros(4))
    far = _tiny(CONSTANT, **kw)
    far.update(z, p)
    np.testing.assert_allclose(moving.joint(), far.joint(), rtol=1e-12, atol=1e-300)
    settled = _tiny(HETERO, **kw)
    settled.update(z, p, still_s=np.full(4, HETERO.settle_s))
    unsaid = _tiny(HETERO, **kw)
    unsaid.update(z, p)  # no still times: every reading settled
    np.testing.assert_array_equal(settled.joint(), unsaid.joint())
    assert not np.allclose(settled.joint(), far.joint())
    with pytest.raises(MeasurementError, match="still times"):
        _tiny(HETERO, **kw).update(z, p, still_s=np.zeros(3))
