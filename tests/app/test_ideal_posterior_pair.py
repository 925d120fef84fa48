"""The ideal-posterior check with both sensors read at once: the pair likelihood against the
bivariate normal it stands for, the pair noise calibration, and readings drawn from the
pair model itself."""

from __future__ import annotations

import dataclasses
import json
import math
import runpy
from pathlib import Path

import numpy as np
import pytest
from scipy import integrate, stats

from oio_slam.app.ideal_posterior import (
    IdealPosteriorConfig,
    PairPosterior,
    TrialReadings,
    alternate_readings,
    calibrate_pair_noise,
    drift_hypotheses,
    make_belief,
    make_beliefs,
    pair_residual_table,
    pair_residuals,
    run_check,
)
from oio_slam.errors import ConfigError, LogError, MeasurementError
from oio_slam.models.pair import PairNoise
from oio_slam.models.rssi import RssiModel

ROOT = Path(__file__).resolve().parents[2]
SOURCE = np.array([0.10, -0.28, 0.15])
MODEL = RssiModel(
    a_db=-13.4,
    n=1.9,
    sigma_db=6.0,
    correlation_readings=1.0,
    near_field_m=0.05,
    detect_ppm=10**-0.5 - 0.01,
)
NOISE = PairNoise(common_sigma_db=6.0, difference_sigma_db=0.8)
# 4 cm cells and 13 strengths keep these tests quick
CONFIG = IdealPosteriorConfig(
    resolution_m=0.04, strength_offsets_db=tuple(float(v) for v in range(-24, 25, 4))
)
#: the fingertip pair: 3 cm apart
BASELINE_M = np.array([0.0, 0.03, 0.0])


def pair_readings(
    rng: np.random.Generator, noise: PairNoise = NOISE, n_actions: int = 80
) -> TrialReadings:
    """Two simultaneous readings per action from the pair model at random fingertip positions
    around SOURCE: a common residual (common sigma) and a difference (difference sigma), the
    non-detections reported at the detection level."""
    r = rng.uniform(0.14, 0.42, n_actions)
    az = rng.uniform(-1.9, 1.9, n_actions)
    z = rng.uniform(0.04, 0.38, n_actions)
    mid = np.column_stack([r * np.cos(az), r * np.sin(az), z])
    pos = np.stack([mid - 0.5 * BASELINE_M, mid + 0.5 * BASELINE_M], axis=1)  # (K, 2, 3)
    d = np.linalg.norm(pos - SOURCE, axis=2)
    common = noise.common_sigma_db * rng.standard_normal(n_actions)
    diff = noise.difference_sigma_db * rng.standard_normal(n_actions)
    rssi = MODEL.predict(d) + np.column_stack([common + 0.5 * diff, common - 0.5 * diff])
    rssi = np.maximum(rssi, MODEL.censor_db)
    k = np.arange(n_actions)
    return TrialReadings(
        name="pair",
        sensor="mox",
        scenario="synthetic",
        seed=0,
        t_s=k.astype(float),
        sensors_m=pos,
        obs_action=np.repeat(k, 2),
        obs_sensor=np.tile([0, 1], n_actions),
        obs_rssi=rssi.reshape(-1),
        source_m=SOURCE,
        algo="sweep",
    )


@pytest.fixture(scope="module")
def posterior():
    return PairPosterior(make_belief(MODEL, CONFIG), NOISE, "pair")


def _bivariate(noise: PairNoise):
    sc, sd = noise.common_factor_sigma_db, noise.difference_factor_sigma_db
    v, c = sc * sc + 0.25 * sd * sd, sc * sc - 0.25 * sd * sd
    return np.array([[v, c], [c, v]])


def test_pair_of_detections_is_the_bivariate_normal_of_the_two_readings(posterior):
    p0, p1 = np.array([0.2, -0.1, 0.2]), np.array([0.2, -0.07, 0.2])
    z0, z1 = 2.0, 0.5  # both above the detection level (-5 dB)
    ll = sum(posterior.pair_log_likelihood(z0, z1, p0, p1))  # no offset: (N, 1) broadcast
    mu0, mu1 = posterior._mu(p0), posterior._mu(p1)
    cov = _bivariate(NOISE)
    for i, a in ((0, 0), (517, 3), (2000, 12)):
        want = stats.multivariate_normal(mean=[mu0[i, a], mu1[i, a]], cov=cov).logpdf([z0, z1])
        assert ll[i, a] == pytest.approx(want, rel=1e-9, abs=1e-9)
    # the difference alone does not depend on the source strength
    diff = PairPosterior(make_belief(MODEL, CONFIG), NOISE, "difference")
    strength_terms, d = diff.pair_log_likelihood(z0, z1, p0, p1)
    assert not strength_terms.any() and d.shape == (mu0.shape[0], 1)


def test_one_non_detection_is_the_bivariate_normal_integrated_below_the_level(posterior):
    p0, p1 = np.array([0.25, -0.1, 0.2]), np.array([0.25, -0.07, 0.2])
    c = MODEL.censor_db
    z0 = -1.0
    ll = sum(posterior.pair_log_likelihood(z0, c, p0, p1))  # sensor 1 did not detect
    mu0, mu1 = posterior._mu(p0), posterior._mu(p1)
    rv = stats.multivariate_normal(mean=[0.0, 0.0], cov=_bivariate(NOISE))
    for i, a in ((10, 5), (3000, 12)):
        m0, m1 = mu0[i, a], mu1[i, a]
        want, _ = integrate.quad(lambda z1, m0=m0, m1=m1: rv.pdf([z0 - m0, z1 - m1]), -np.inf, c)
        assert ll[i, a] == pytest.approx(math.log(want), rel=1e-6)
    # the same with the roles swapped
    swapped = sum(posterior.pair_log_likelihood(c, z0, p1, p0))
    np.testing.assert_allclose(swapped, ll, rtol=1e-12)


def test_pair_update_takes_single_readings_by_the_model_and_counts_them(posterior):
    b = posterior.fresh()
    p = np.array([[0.2, -0.1, 0.2], [0.2, -0.07, 0.2]])
    b.update(np.array([1.0]), p[:1], sensor_ids=[0])
    grid = make_belief(MODEL, CONFIG)
    grid.update(np.array([1.0]), p[:1])
    np.testing.assert_allclose(b.weights(), grid.weights(), rtol=1e-9, atol=1e-15)
    assert b.log_evidence == pytest.approx(grid.log_evidence, rel=1e-9)
    b.update(np.array([1.0, 0.0]), p, sensor_ids=[0, 1])
    assert b.n_readings == 3 and b.n_pairs == 1
    assert posterior.fresh().n_readings == 0  # fresh starts at the prior
    diff = PairPosterior(make_belief(MODEL, CONFIG), NOISE, "difference")
    diff.update(np.array([1.0]), p[:1], sensor_ids=[0])
    assert diff.log_evidence == pytest.approx(0.0, abs=1e-9)  # one reading: no difference
    with pytest.raises(MeasurementError, match="sensor id"):
        b.update(np.array([1.0]), p[:1])


def test_pair_posterior_finds_the_source_of_pair_model_readings():
    readings = pair_readings(np.random.default_rng(3))
    cfg = dataclasses.replace(CONFIG, pair="pair")
    res = run_check(readings, MODEL, cfg, pair_noise=NOISE)
    assert res.final.peak_error_m <= 0.06 and res.final.truth_in_hdr
    # the same readings taken as independent under the model: less concentrated here, the
    # difference's small noise is what the pair adds
    indep = run_check(readings, MODEL, CONFIG)
    assert res.final.mass_near_peak > indep.final.mass_near_peak
    # and a difference noise ten times too large loses most of that
    loose = dataclasses.replace(NOISE, difference_sigma_db=8.0)
    worse = run_check(readings, MODEL, cfg, pair_noise=loose)
    assert worse.final.mass_near_peak < res.final.mass_near_peak


def test_difference_alone_locates_the_source_of_pair_model_readings():
    readings = pair_readings(np.random.default_rng(5), n_actions=120)
    cfg = dataclasses.replace(CONFIG, pair="difference")
    res = run_check(readings, MODEL, cfg, pair_noise=NOISE)
    assert res.final.truth_in_hdr
    assert res.final.n_readings == readings.obs_rssi.size
    # the strength is not seen by the difference: its posterior stays the prior
    (b,) = make_beliefs(MODEL, cfg, drift_hypotheses(cfg), pair_noise=NOISE)
    b.update(readings.obs_rssi[:2], readings.sensors_m[0], sensor_ids=[0, 1])
    w = b._joint()[0].sum(axis=0)
    prior = np.exp(b._log_prior[0])
    if readings.obs_rssi[:2].min() > MODEL.censor_db:
        np.testing.assert_allclose(w, prior / prior.sum(), rtol=1e-9)


def test_a_difference_offset_is_marginalised_and_calibrated():
    rng = np.random.default_rng(11)
    noise = PairNoise(common_sigma_db=6.0, difference_sigma_db=0.8)
    offsets = rng.normal(0.0, 2.0, 8)
    rs = []
    for b in offsets:
        r = pair_readings(rng, noise, n_actions=100)
        z = r.obs_rssi.reshape(-1, 2).copy()
        det = z > MODEL.censor_db
        z[:, 0] = np.where(det[:, 0], z[:, 0] + 0.5 * b, z[:, 0])
        z[:, 1] = np.where(det[:, 1], z[:, 1] - 0.5 * b, z[:, 1])
        rs.append(dataclasses.replace(r, obs_rssi=z.reshape(-1)))
    res = pair_residuals(rs, MODEL)
    cal = calibrate_pair_noise(res, offset=True)
    assert 1.0 < cal.difference_offset_sigma_db < 3.5
    assert cal.difference_sigma_db == pytest.approx(0.8, rel=0.25)
    plain = calibrate_pair_noise(res)
    assert plain.difference_offset_sigma_db == 0.0 and plain.difference_sigma_db > 1.2
    # the largest offset: without it marginalised the difference points elsewhere
    j = int(np.argmax(np.abs(offsets)))
    cfg = dataclasses.replace(CONFIG, pair="difference")
    with_offset = run_check(rs[j], MODEL, cfg, pair_noise=cal)
    ignored = run_check(
        rs[j], MODEL, cfg, pair_noise=dataclasses.replace(cal, difference_offset_sigma_db=0.0)
    )
    assert with_offset.final.peak_error_m <= 0.06  # a 4 cm grid
    assert with_offset.final.log_evidence > ignored.final.log_evidence


def test_pair_noise_calibration_recovers_the_noise_it_was_drawn_with():
    rng = np.random.default_rng(7)
    truth = PairNoise(common_sigma_db=4.0, difference_sigma_db=1.0)
    rs = [pair_readings(rng, truth, n_actions=200) for _ in range(3)]
    res = pair_residuals(rs, MODEL)
    assert res.run.size == 600 and set(res.run.tolist()) == {0, 1, 2}
    cal = calibrate_pair_noise(res)
    # detections only: the common mode is truncated near the detection level (biased low)
    assert cal.difference_sigma_db == pytest.approx(1.0, rel=0.15)
    assert 2.5 < cal.common_sigma_db < 4.5
    assert cal.difference_correlation_readings < 1.5  # drawn independent
    assert cal.n_pairs == int(res.both.sum())
    rows = pair_residual_table(res, [0.0, 0.2, 0.4, 2.0])
    assert sum(r["n"] for r in rows) == cal.n_pairs
    assert all(r["correlation"] > 0.7 for r in rows if "correlation" in r)
    assert PairNoise.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal


def test_alternate_readings_keep_the_alternating_noses_share():
    readings = pair_readings(np.random.default_rng(1), n_actions=10)
    assert readings.simultaneous
    alt = alternate_readings(readings)
    assert alt.obs_rssi.size == 10 and not alt.simultaneous
    np.testing.assert_array_equal(alt.obs_sensor, np.arange(10) % 2)
    res = run_check(readings, MODEL, dataclasses.replace(CONFIG, readings="alternate"))
    assert res.final.n_readings == 10
    with pytest.raises(LogError, match="read_mode"):
        pair_residuals([alt], MODEL)


def test_pair_config_errors():
    with pytest.raises(ConfigError, match="pair"):
        IdealPosteriorConfig(pair="sum")
    with pytest.raises(ConfigError, match="readings"):
        IdealPosteriorConfig(readings="odd")
    with pytest.raises(ConfigError, match="inflated"):
        IdealPosteriorConfig(pair="pair", model="ar1")
    with pytest.raises(ConfigError, match="pair noise"):
        make_beliefs(MODEL, IdealPosteriorConfig(pair="pair"), drift_hypotheses(CONFIG))
    with pytest.raises(ConfigError, match="difference_sigma_db"):
        PairNoise(common_sigma_db=1.0, difference_sigma_db=0.0)
    assert IdealPosteriorConfig(pair="difference", readings="alternate").label == (
        "inflated, difference, lag 0, alternate readings"
    )


def test_script_checks_a_recorded_trial_with_both_sensors(tmp_path, capsys):
    from oio_slam.app.pipeline import load_trial_config
    from oio_slam.app.run import Outputs, run_simulated

    toml = tmp_path / "nose.toml"
    toml.write_text('[nose]\nread_mode = "all"\n')
    log = tmp_path / "all.mcap"
    config = load_trial_config(toml, algo="sweep", seed=1, time_limit_s=8.0)
    run_simulated(config, Outputs(log=log), None, None)
    noise = tmp_path / "noise.json"
    noise.write_text(
        json.dumps(
            {
                "noise": [
                    {"scenario": "default", "sensor": "mox", **NOISE.to_dict()},
                ]
            }
        )
    )
    capsys.readouterr()
    script = runpy.run_path(str(ROOT / "scripts" / "two_sensor.py"))
    out = tmp_path / "check.json"
    argv = ["check", str(log), "--noise", str(noise), "--resolution", "0.05", "--times", "6"]
    assert script["main"]([*argv, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    rows = [r for r in text.splitlines() if r.startswith("| default | mox | sweep |")]
    assert [r.split(" | ")[3] for r in rows] == [
        "alternate readings",
        "(a) independent",
        "(b) pair",
        "(c) difference",
    ]
    data = json.loads(out.read_text())
    assert {r["variant"] for r in data["rows"]} == {r.split(" | ")[3] for r in rows}
    assert all("declared_s" in r and "declared_right" in r for r in data["rows"])
    # --variants scores only those
    one = tmp_path / "one.json"
    assert script["main"]([*argv, "--variants", "(b) pair", "--json", str(one)]) == 0
    assert {r["variant"] for r in json.loads(one.read_text())["rows"]} == {"(b) pair"}
    capsys.readouterr()
    assert script["main"](["table", str(out), str(out)]) == 0  # the same rows twice
    again = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| default")]
    assert [r.split(" | ")[4] for r in again] == ["2"] * len(rows)
    # a log without a pair of readings in any action cannot calibrate the pair noise
    assert (
        script["main"](
            [
                "calibrate",
                str(ROOT / "data" / "trial_isam2_mox_default_seed0.mcap"),
                "--out",
                str(tmp_path / "n.json"),
            ]
        )
        == 1
    )
