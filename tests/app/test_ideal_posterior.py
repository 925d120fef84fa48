"""The ideal-posterior check: on a logged trial, and on readings drawn from the model itself."""

from __future__ import annotations

import dataclasses
import json
import runpy
from pathlib import Path

import numpy as np
import pytest

from oio_slam.app.ideal_posterior import (
    IdealPosteriorConfig,
    TrialReadings,
    check_logs,
    fit_lag,
    hdr_mask,
    lag_evidence,
    make_belief,
    read_trial,
    results_json,
    run_check,
    summarise,
)
from oio_slam.errors import ConfigError
from oio_slam.frontend.rssi import LogDistanceModel
from oio_slam.trial import load_range_model

ROOT = Path(__file__).resolve().parents[2]
LOG = ROOT / "data" / "trial_isam2_mox_default_seed0.mcap"


@pytest.fixture(scope="module")
def logged():
    return read_trial(LOG)


def test_log_readings_rebuilt_per_action(logged):
    assert logged.sensor == "mox" and logged.scenario == "default" and logged.seed == 0
    k = logged.t_s.size
    assert logged.sensors_m.shape == (k, 2, 3)
    assert logged.obs_rssi.size == logged.obs_action.size == logged.obs_sensor.size > 0
    assert np.all((logged.obs_action >= 0) & (logged.obs_action < k))
    assert np.all(np.diff(logged.t_s) > 0)
    # today's frontend on the logged raw samples gives the logged observations back
    again = read_trial(LOG, observations="frontend")
    np.testing.assert_array_equal(again.obs_action, logged.obs_action)
    np.testing.assert_allclose(again.obs_rssi, logged.obs_rssi, atol=1e-9)


def test_log_check_outputs_consistent(logged):
    cfg = IdealPosteriorConfig()
    model = load_range_model(logged.sensor, logged.scenario)
    belief = make_belief(model, cfg)
    res = run_check(logged, model, cfg, belief=belief)
    assert len(res.steps) == logged.t_s.size
    assert res.final.n_readings == logged.obs_rssi.size
    for s in res.steps:
        assert 0.0 <= s.mass_near_peak <= 1.0 + 1e-12
        assert 0.0 < s.hdr_volume_m3 <= belief.cells_m.shape[0] * cfg.resolution_m**3 + 1e-12
        # the peak is a grid cell
        assert np.min(np.linalg.norm(belief.cells_m - s.peak_m, axis=1)) < 1e-12
    assert res.truth_to_grid_m <= 0.5 * np.sqrt(3) * cfg.resolution_m + 1e-9
    # the same posterior rebuilt by hand: its 90 % region holds >= 90 % of the mass and is
    # the smallest such set (without its weakest cell it holds less)
    b = belief.fresh()
    for k in range(logged.t_s.size):
        sel = logged.obs_action == k
        if sel.any():
            b.update(logged.obs_rssi[sel], logged.sensors_m[k, logged.obs_sensor[sel]])
    w = b.weights()
    region = hdr_mask(w, cfg.hdr_mass)
    assert w[region].sum() >= cfg.hdr_mass - 1e-12
    assert w[region].sum() - w[region].min() < cfg.hdr_mass
    assert np.count_nonzero(region) * cfg.resolution_m**3 == pytest.approx(res.final.hdr_volume_m3)
    np.testing.assert_array_equal(b.peak(), res.final.peak_m)
    assert b.mass_within(b.peak(), cfg.radius_m) == pytest.approx(res.final.mass_near_peak)


def test_independent_sigma_is_sharper_than_inflated(logged):
    model = load_range_model(logged.sensor, logged.scenario)
    inflated = run_check(logged, model, IdealPosteriorConfig(resolution_m=0.04))
    indep = run_check(logged, model, IdealPosteriorConfig(resolution_m=0.04, model="independent"))
    assert indep.final.hdr_volume_m3 < inflated.final.hdr_volume_m3


def test_script_writes_table_and_json(tmp_path, capsys):
    script = runpy.run_path(str(ROOT / "scripts" / "ideal_posterior.py"))
    out = tmp_path / "ideal.json"
    assert (
        script["main"]([str(LOG), "--resolution", "0.04", "--lag-steps", "2", "--json", str(out)])
        == 0
    )
    text = capsys.readouterr().out
    assert "trial_isam2_mox_default_seed0" in text and "summary" in text
    data = json.loads(out.read_text())
    assert data["config"]["lag_steps"] == 2
    (log,) = data["logs"]
    assert log["seed"] == 0 and len(log["steps"]) == read_trial(LOG).t_s.size
    (row,) = data["summary"]
    assert row["n"] == 1 and row["peak_error_m"]["median"] == pytest.approx(log["peak_error_m"])
    # the AR(1) nose chain with the lag fitted online
    out2 = tmp_path / "ar1.json"
    argv = [str(LOG), "--resolution", "0.04", "--model", "ar1", "--ar1-chain", "nose"]
    assert script["main"]([*argv, "--fit-lag", "--max-lag", "3", "--json", str(out2)]) == 0
    assert "ar1/nose, lag fit<=3" in capsys.readouterr().out
    data = json.loads(out2.read_text())
    assert data["config"]["model"] == "ar1" and data["config"]["fit_lag"] is True
    assert all(0 <= s["lag_steps"] <= 3 for s in data["logs"][0]["steps"])
    # the markdown table of both runs: a row per model and log group, then all logs
    table = runpy.run_path(str(ROOT / "scripts" / "ideal_posterior_table.py"))
    assert table["main"]([str(out), str(out2)]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| ar1/nose")]
    assert len(rows) == 2
    assert rows[0].startswith("| ar1/nose, lag fit <= 3 | trial default mox | 1 |")


def test_bad_config_and_log_errors(tmp_path):
    with pytest.raises(ConfigError, match="model"):
        IdealPosteriorConfig(model="loose")
    with pytest.raises(ConfigError, match="ar1_chain"):
        IdealPosteriorConfig(model="ar1", ar1_chain="pair")
    with pytest.raises(ConfigError, match="max_lag_steps"):
        IdealPosteriorConfig(fit_lag=True, max_lag_steps=-2)
    with pytest.raises(ConfigError, match="lag_steps"):
        IdealPosteriorConfig(lag_steps=-1)
    with pytest.raises(ConfigError, match="observations"):
        read_trial(LOG, observations="raw")


# -- readings drawn from the model --------------------------------------------------------
SOURCE = np.array([0.10, -0.28, 0.15])
# non-detections below -5 dB: beyond about 0.35 m from the source most readings are censored,
# so where the source is NOT is told mostly by them
MODEL = LogDistanceModel(
    a_db=-13.4,
    n=1.9,
    sigma_db=3.0,
    correlation_readings=1.0,
    near_field_m=0.05,
    detect_ppm=10**-0.5 - 0.01,
)


# 3 cm cells keep these tests quick; the source sits inside a cell, not on a centre
SYNTH_CONFIG = IdealPosteriorConfig(resolution_m=0.03)


def synthetic_readings(
    rng: np.random.Generator, n_actions: int = 80, lag_steps: int = 0
) -> TrialReadings:
    """Readings generated from MODEL at random sensor positions of the workspace around
    SOURCE: one per action, the censored ones reported at the detection level. lag_steps:
    the reading of action k is of the air at the position of action k - lag_steps."""
    r = rng.uniform(0.14, 0.42, n_actions)
    az = rng.uniform(-1.9, 1.9, n_actions)
    z = rng.uniform(0.04, 0.38, n_actions)
    pos = np.column_stack([r * np.cos(az), r * np.sin(az), z])
    d = np.linalg.norm(pos[np.maximum(np.arange(n_actions) - lag_steps, 0)] - SOURCE, axis=1)
    rssi = MODEL.predict_rssi(d) + MODEL.sigma_db * rng.standard_normal(n_actions)
    rssi = np.maximum(rssi, MODEL.censor_db)
    k = np.arange(n_actions)
    return TrialReadings(
        name="synthetic",
        sensor="mox",
        scenario="synthetic",
        seed=0,
        t_s=k.astype(float),
        sensors_m=pos[:, None, :],
        obs_action=k,
        obs_sensor=np.zeros(n_actions, dtype=np.intp),
        obs_rssi=rssi,
        source_m=SOURCE,
    )


def test_posterior_concentrates_at_the_source_of_model_readings():
    readings = synthetic_readings(np.random.default_rng(3))
    n_cens = int(np.count_nonzero(readings.obs_rssi <= MODEL.censor_db))
    assert n_cens >= readings.obs_rssi.size // 3  # censoring matters in this case
    cfg = SYNTH_CONFIG
    res = run_check(readings, MODEL, cfg)
    f = res.final
    # within the grid's quantisation of the source (it sits between cells) and concentrated
    assert f.peak_error_m <= 0.05
    assert f.mass_near_peak >= 0.8
    assert res.held_peak_near_s is not None
    # the posterior narrowed as readings came in
    assert f.hdr_volume_m3 < 0.1 * res.steps[0].hdr_volume_m3


def test_flipped_censored_term_loses_the_source():
    """The check is only as good as its likelihood: the same readings under a belief whose
    non-detection term is flipped (log Phi((mu - c) / s)) must not find the source, so the
    test above would catch such an error."""
    readings = synthetic_readings(np.random.default_rng(3))
    cfg = SYNTH_CONFIG
    belief = make_belief(MODEL, cfg)
    from scipy.special import log_ndtr

    lk = belief.likelihood
    flipped = belief.fresh()
    flipped._cens_tab = log_ndtr((flipped._mu_tab - lk.censor_db) / lk.sigma_db)
    bad = run_check(readings, MODEL, cfg, belief=flipped)
    good = run_check(readings, MODEL, cfg, belief=belief)
    assert good.final.peak_error_m <= 0.05
    assert bad.final.peak_error_m > 0.15


def test_non_detections_carry_the_information():
    """Leaving the censored readings out loses the source: the case above depends on them."""
    readings = synthetic_readings(np.random.default_rng(3))
    det = readings.obs_rssi > MODEL.censor_db
    only_detected = dataclasses.replace(
        readings,
        obs_action=readings.obs_action[det],
        obs_sensor=readings.obs_sensor[det],
        obs_rssi=readings.obs_rssi[det],
    )
    res = run_check(only_detected, MODEL, SYNTH_CONFIG)
    assert res.final.peak_error_m > 0.15 or res.final.mass_near_peak < 0.5


def test_summary_groups_by_scenario_and_sensor():
    readings = synthetic_readings(np.random.default_rng(4), n_actions=30)
    cfg = IdealPosteriorConfig(resolution_m=0.04)
    a = run_check(readings, MODEL, cfg)
    b = run_check(dataclasses.replace(readings, sensor="ec", name="other"), MODEL, cfg)
    rows = summarise([a, b, a])
    assert [(r["scenario"], r["sensor"], r["n"]) for r in rows] == [
        ("synthetic", "ec", 1),
        ("synthetic", "mox", 2),
    ]
    assert rows[1]["peak_error_m"]["median"] == pytest.approx(a.final.peak_error_m)
    json.dumps(results_json([a, b], cfg))


def test_check_logs_loads_each_trials_model():
    (res,) = check_logs([LOG], IdealPosteriorConfig(resolution_m=0.04))
    assert res.name == LOG.stem and res.final.n_readings > 0


def test_fitted_lag_recovers_the_lag_of_the_readings():
    readings = synthetic_readings(np.random.default_rng(5), n_actions=60, lag_steps=3)
    belief = make_belief(MODEL, SYNTH_CONFIG)
    assert fit_lag(readings, belief, max_lag_steps=6) == 3
    ev = lag_evidence(readings, belief, [0, 3])
    assert ev.shape == (2, 60) and ev[1, -1] > ev[0, -1] + 10.0  # by a wide margin
    # online: the scored posterior ends on lag 3, with more evidence than lag 0's
    cfg = dataclasses.replace(SYNTH_CONFIG, fit_lag=True, max_lag_steps=4)
    res = run_check(readings, MODEL, cfg, belief=belief)
    assert res.final.lag_steps == 3
    assert res.final.log_evidence == pytest.approx(ev[1, -1])
    at0 = run_check(readings, MODEL, SYNTH_CONFIG, belief=belief)
    assert at0.final.log_evidence < res.final.log_evidence


def test_declaration_rule_fires_where_the_mass_first_reaches_it():
    readings = synthetic_readings(np.random.default_rng(3))
    res = run_check(readings, MODEL, SYNTH_CONFIG)
    fired = [s for s in res.steps if s.mass_near_peak >= SYNTH_CONFIG.declare_mass]
    assert fired, "the model's own readings concentrate the posterior"
    assert res.declared_s == fired[0].t_s
    assert res.declared_error_m == fired[0].peak_error_m
    assert res.declared_right is (fired[0].peak_error_m <= SYNTH_CONFIG.radius_m)
    # never with a rule no posterior can meet
    strict = dataclasses.replace(SYNTH_CONFIG, declare_mass=1.0 - 1e-15)
    never = run_check(readings, MODEL, strict)
    assert never.declared_s is None and never.declared_right is None
    (row,) = summarise([res, never])
    assert row["declared_n"] == 1 and row["declared_right_n"] == int(bool(res.declared_right))


def test_a_range_calibration_file_replaces_the_packaged_model(tmp_path):
    from oio_slam.models.rssi import LogDistanceFit

    packaged = load_range_model("mox", "default")
    fit = LogDistanceFit(
        a_db=packaged.a_db,
        n=packaged.n,
        sigma_db=packaged.sigma_db,
        cov=np.eye(2),
        n_samples=100,
        correlation_readings=packaged.correlation_readings,
        near_field_m=packaged.near_field_m,
        detect_ppm=packaged.detect_ppm,
        sigma_near_db=1.5,
        sigma_length_m=0.1,
        settle_s=0.0,  # every reading settled: the near sigma applies from the first one
    )
    path = tmp_path / "hetero_mox.toml"
    path.write_text(fit.to_toml())
    cfg = IdealPosteriorConfig(resolution_m=0.04)
    (same,) = check_logs([LOG], cfg)
    (hetero,) = check_logs([LOG], cfg, range_calibration=path)
    assert hetero.final.log_evidence != pytest.approx(same.final.log_evidence)
    model = load_range_model("mox", "default")
    again = run_check(
        read_trial(LOG), dataclasses.replace(model, sigma_near_db=1.5, settle_s=0.0), cfg
    )
    assert hetero.final.log_evidence == pytest.approx(again.final.log_evidence, rel=1e-9)
    with pytest.raises(ConfigError):
        check_logs([LOG], cfg, range_calibration=tmp_path / "missing.toml")
