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
    ar1_coefficient,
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


# -- the AR(1) residual model ---------------------------------------------------------------
CELLS = [[0.05, 0, 0], [0.12, 0, 0], [0.25, 0, 0], [0.40, 0, 0]]
OFFSETS = np.array([-3.0, 0.0, 3.0])


def _prior_weights() -> np.ndarray:
    """(4, 3) the tiny belief's prior over (cell, strength), summing to 1."""
    pa = np.exp(-0.5 * (OFFSETS / 3.0) ** 2)
    return np.tile(pa / pa.sum(), (len(CELLS), 1)) / len(CELLS)


def _mu(x, p) -> float:
    return float(MODEL.predict_rssi(float(np.linalg.norm(np.asarray(x) - np.asarray(p)))))


def test_ar1_coefficient_has_the_models_correlation_time():
    phi = ar1_coefficient(MODEL.correlation_readings)
    # tau = 1 + 2 sum_k phi^k, the integrated autocorrelation time the calibration measures
    assert 1.0 + 2.0 * sum(phi**k for k in range(1, 400)) == pytest.approx(4.0)
    assert ar1_coefficient(1.0) == 0.0
    with pytest.raises(ConfigError):
        ar1_coefficient(0.5)


def test_ar1_prewhitened_likelihood_is_the_exact_multivariate_normal():
    """Detections of one chain at steps with gaps: the prewhitened posterior and evidence
    equal those of the AR(1) multivariate normal, cov_ij = s^2 phi^|k_i - k_j|."""
    from scipy.stats import multivariate_normal

    b = _tiny(CELLS, residuals="ar1", ar1_chain="nose")
    steps = np.array([0, 1, 3, 4, 5])
    z = np.array([-8.0, -6.5, 2.0, -1.0, -12.0])  # all above the detection level
    assert np.all(z > MODEL.censor_db)
    p = np.array([[0.0, 0, 0], [0.02, 0, 0], [0.10, 0, 0], [0.13, 0, 0], [0.6, 0, 0]])
    for k, zr, pr in zip(steps, z, p, strict=True):
        b.update([zr], [pr], step=int(k))

    s = MODEL.sigma_db
    phi = ar1_coefficient(MODEL.correlation_readings)
    cov = s**2 * phi ** np.abs(steps[:, None] - steps[None, :])
    lik = np.zeros((len(CELLS), 3))
    for i, x in enumerate(CELLS):
        for m, off in enumerate(OFFSETS):
            mu = np.array([_mu(x, pr) for pr in p]) + off
            lik[i, m] = multivariate_normal(mean=mu, cov=cov).pdf(z)
    joint = _prior_weights() * lik
    np.testing.assert_allclose(b.joint(), joint / joint.sum(), rtol=1e-9, atol=1e-15)
    assert b.log_evidence == pytest.approx(math.log(joint.sum()), rel=1e-10)
    # and it is not the inflated model's posterior on the same readings
    inflated = _tiny(CELLS)
    for zr, pr in zip(z, p, strict=True):
        inflated.update([zr], [pr])
    assert np.max(np.abs(inflated.joint() - b.joint())) > 1e-3


def test_a_non_detection_breaks_the_ar1_chain():
    """det, non-detection, det: three independent terms, the detections at the marginal
    sigma and the non-detection one-sided at the effective sigma; without the non-detection
    the two detections would be correlated."""
    b = _tiny(CELLS, residuals="ar1", ar1_chain="nose")
    z = np.array([-8.0, MODEL.censor_db - 1.0, -7.0])
    p = np.array([[0.0, 0, 0], [0.6, 0, 0], [0.02, 0, 0]])
    for k in range(3):
        b.update(z[k : k + 1], p[k : k + 1], step=k)
    s, se, c = MODEL.sigma_db, MODEL.effective_sigma_db, MODEL.censor_db
    lik = np.zeros((len(CELLS), 3))
    for i, x in enumerate(CELLS):
        for m, off in enumerate(OFFSETS):
            lik[i, m] = (
                norm.pdf(z[0], _mu(x, p[0]) + off, s)
                * norm.cdf((c - _mu(x, p[1]) - off) / se)
                * norm.pdf(z[2], _mu(x, p[2]) + off, s)
            )
    joint = _prior_weights() * lik
    np.testing.assert_allclose(b.joint(), joint / joint.sum(), rtol=1e-9, atol=1e-15)
    assert b.n_censored == 1
    chained = _tiny(CELLS, residuals="ar1", ar1_chain="nose")
    chained.update(z[:1], p[:1], step=0)
    chained.update(z[2:], p[2:], step=2)
    # the same two detections two steps apart, chained: a different posterior
    two = _tiny(CELLS, residuals="ar1", ar1_chain="nose")
    two.update(z[:1], p[:1], step=0)
    two.update(z[2:], p[2:], step=20)  # phi^20: as good as independent
    assert np.max(np.abs(chained.joint() - two.joint())) > 1e-3


def test_ar1_chains_per_sensor_are_independent_of_each_other():
    """Two sensors read in turn: one chain each, so the evidence is the sum of each sensor's
    own chain's evidence (no cross term), unlike one nose chain over both."""
    z = np.array([-8.0, -6.0, -7.5, -5.0])
    p = np.array([[0.0, 0, 0], [0.03, 0, 0], [0.01, 0, 0], [0.04, 0, 0]])
    ids = np.array([0, 1, 0, 1])
    both = _tiny(CELLS, residuals="ar1")
    for k in range(4):
        both.update(z[k : k + 1], p[k : k + 1], sensor_ids=ids[k : k + 1], step=k)
    log_post = np.log(_prior_weights())
    for sid in (0, 1):
        one = _tiny(CELLS, residuals="ar1", ar1_chain="nose")
        for k in np.flatnonzero(ids == sid):
            one.update(z[k : k + 1], p[k : k + 1], step=int(k))
        log_post = log_post + np.log(one.joint() / _prior_weights())
    w = np.exp(log_post - log_post.max())
    np.testing.assert_allclose(both.joint(), w / w.sum(), rtol=1e-9)
    nose = _tiny(CELLS, residuals="ar1", ar1_chain="nose")
    for k in range(4):
        nose.update(z[k : k + 1], p[k : k + 1], step=k)
    assert np.max(np.abs(nose.joint() - both.joint())) > 1e-3
    # a fresh copy forgets the chains
    again = both.fresh()
    again.update(z[:1], p[:1], sensor_ids=ids[:1], step=0)
    first = _tiny(CELLS, residuals="ar1")
    first.update(z[:1], p[:1], sensor_ids=ids[:1], step=0)
    np.testing.assert_allclose(again.joint(), first.joint(), rtol=1e-12)


def test_ar1_bad_use_is_a_clear_error():
    b = _tiny(CELLS, residuals="ar1")
    with pytest.raises(MeasurementError, match="sensor_ids"):
        b.update([-8.0], [[0.0, 0, 0]])
    with pytest.raises(MeasurementError, match="sensor ids"):
        b.update([-8.0], [[0.0, 0, 0]], sensor_ids=[0, 1])
    b.update([-8.0], [[0.0, 0, 0]], sensor_ids=[0], step=5)
    with pytest.raises(MeasurementError, match="steps"):
        b.update([-8.0], [[0.0, 0, 0]], sensor_ids=[0], step=4)
    with pytest.raises(ConfigError, match="residuals"):
        GridBeliefConfig(residuals="ar2")
    with pytest.raises(ConfigError, match="ar1_chain"):
        GridBeliefConfig(ar1_chain="pair")
    with pytest.raises(ConfigError, match="ar1_phi"):
        GridBeliefConfig(ar1_phi=1.0)
    # an explicit phi replaces the model's
    assert _tiny(CELLS, residuals="ar1", ar1_phi=0.5).ar1_phi == 0.5
    assert _tiny(CELLS, residuals="ar1").ar1_phi == ar1_coefficient(MODEL.correlation_readings)


def test_log_evidence_of_the_inflated_model_is_the_brute_force_marginal():
    b = _tiny(CELLS)
    assert b.log_evidence == pytest.approx(0.0, abs=1e-12)
    z = np.array([-8.0, MODEL.censor_db - 1.0])
    p = np.array([[0.0, 0, 0], [0.6, 0, 0]])
    b.update(z, p)
    se, c = MODEL.effective_sigma_db, MODEL.censor_db
    lik = np.zeros((len(CELLS), 3))
    for i, x in enumerate(CELLS):
        for m, off in enumerate(OFFSETS):
            lik[i, m] = norm.pdf(z[0], _mu(x, p[0]) + off, se) * norm.cdf(
                (c - _mu(x, p[1]) - off) / se
            )
    assert b.log_evidence == pytest.approx(math.log((_prior_weights() * lik).sum()), rel=1e-10)
