"""The ideal-posterior check with the sensor's forward response: on a tiny synthetic log whose
readings went through the lag, and the grid's per-cell predictions."""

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
    make_belief,
    residual_statistics,
    response_predictions,
    run_check,
    sensor_response,
    truth_residuals,
)
from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.models.rssi import RssiModel

ROOT = Path(__file__).resolve().parents[2]
LOG = ROOT / "data" / "trial_isam2_mox_default_seed0.mcap"
SOURCE = np.array([0.12, -0.24, 0.14])
MODEL = RssiModel(a_db=-13.4, n=1.9, sigma_db=1.5, near_field_m=0.03, detect_ppm=1.0 - 0.01)
CONFIG = IdealPosteriorConfig(resolution_m=0.04)


def moving_readings(
    rng: np.random.Generator, n_actions: int = 60, sigma_db: float = 1.5, model=MODEL
) -> TrialReadings:
    """A nose of two sensors 3 cm apart sweeping arcs past SOURCE at about 6 cm/s, the
    sensors alternating, each reading the forward model's (MOX response) plus noise, the
    non-detections at the detection level."""
    k = np.arange(n_actions, dtype=float)
    az = -1.1 + 1.6 * np.sin(k / 10.0)
    r = 0.26 + 0.05 * np.cos(k / 9.0)
    ee = np.column_stack([r * np.cos(az), r * np.sin(az), 0.12 + 0.04 * np.sin(k / 5.0)])
    sensors = np.stack([ee, ee + [0.0, 0.0, 0.03]], axis=1)
    base = TrialReadings(
        name="moving",
        sensor="mox",
        scenario="synthetic",
        seed=0,
        t_s=k,
        sensors_m=sensors,
        obs_action=np.arange(n_actions, dtype=np.intp),
        obs_sensor=(np.arange(n_actions) % 2).astype(np.intp),
        obs_rssi=np.zeros(n_actions),
        source_m=SOURCE,
    )
    pred = response_predictions(base, model, sensor_response("mox"), 10, SOURCE[None, :])
    z = pred[base.obs_action, base.obs_sensor, 0] + model.a_db
    z = z + sigma_db * rng.standard_normal(z.size)
    if model.censor_db is not None:
        z = np.maximum(z, model.censor_db)
    return dataclasses.replace(base, obs_rssi=z)


def test_forward_response_explains_lagged_readings_better_than_the_static_model():
    readings = moving_readings(np.random.default_rng(0))
    assert np.count_nonzero(readings.obs_rssi <= MODEL.censor_db) >= 5  # censoring present
    fwd = run_check(readings, MODEL, dataclasses.replace(CONFIG, response="forward"))
    static = run_check(readings, MODEL, CONFIG)
    assert fwd.final.log_evidence > static.final.log_evidence + 10.0
    assert fwd.final.peak_error_m <= 0.04
    assert fwd.final.truth_in_hdr
    # the AR(1) nose chain takes the same predictions
    cfg = dataclasses.replace(CONFIG, response="forward", model="ar1", ar1_chain="nose")
    ar1 = run_check(readings, MODEL, cfg)
    assert ar1.final.peak_error_m <= 0.04 and ar1.final.n_readings == readings.obs_rssi.size


@pytest.mark.parametrize("residuals", ["inflated", "ar1"])
def test_given_predictions_reproduce_the_grids_own(residuals):
    """GridBelief.update with per-cell predictions equal to the grid's own (its tabulated
    model at each cell's range bin) gives its posterior, non-detections included."""
    readings = moving_readings(np.random.default_rng(1), n_actions=30)
    assert np.count_nonzero(readings.obs_rssi <= MODEL.censor_db) >= 1
    cfg = dataclasses.replace(CONFIG, model=residuals, ar1_chain="nose")
    tab = make_belief(MODEL, cfg)
    given = tab.fresh()
    for k in range(readings.t_s.size):
        sel = readings.obs_action == k
        z, ids = readings.obs_rssi[sel], readings.obs_sensor[sel]
        p = readings.sensors_m[k, ids]
        own = np.array([tab._mu_tab[tab._cell_bins(q), 0] - tab.strengths_db[0] for q in p])
        tab.update(z, p, sensor_ids=ids, step=k)
        given.update(z, p, sensor_ids=ids, step=k, predicted_db=own.reshape(z.size, -1))
    np.testing.assert_allclose(given.weights(), tab.weights(), rtol=1e-8, atol=1e-300)
    assert given.log_evidence == pytest.approx(tab.log_evidence, rel=1e-10)
    with pytest.raises(MeasurementError, match="predicted_db"):
        given.update(z, p, sensor_ids=ids, step=k, predicted_db=np.zeros((1, 3)))


def test_truth_residuals_vanish_about_the_forward_prediction_of_noiseless_readings():
    model = dataclasses.replace(MODEL, detect_ppm=0.0)
    readings = moving_readings(np.random.default_rng(2), sigma_db=0.0, model=model)
    fwd = truth_residuals([readings], model, response="forward")
    assert np.all(fwd.detected)
    np.testing.assert_allclose(fwd.residual, 0.0, atol=1e-9)
    static = residual_statistics(truth_residuals([readings], model, lag_steps=0))
    assert static["rms_db"] > 0.5  # the lag is visible about the static prediction
    assert residual_statistics(fwd)["rms_db"] < 1e-9


def test_forward_response_config_errors():
    with pytest.raises(ConfigError, match="forward"):
        IdealPosteriorConfig(response="forward", lag_steps=2)
    with pytest.raises(ConfigError, match="forward"):
        IdealPosteriorConfig(response="forward", fit_lag=True)
    with pytest.raises(ConfigError, match="response"):
        IdealPosteriorConfig(response="inverse")
    with pytest.raises(ConfigError, match="response_substeps"):
        IdealPosteriorConfig(response="forward", response_substeps=0)
    with pytest.raises(ConfigError, match="pid"):
        sensor_response("pid")


def test_scripts_run_the_forward_response_on_a_log(tmp_path, capsys):
    script = runpy.run_path(str(ROOT / "scripts" / "ideal_posterior.py"))
    out = tmp_path / "fwd.json"
    argv = [str(LOG), "--resolution", "0.05", "--response", "forward", "--json", str(out)]
    assert script["main"](argv) == 0
    assert "inflated, response forward" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["config"]["response"] == "forward" and data["logs"][0]["n_readings"] > 0
    table = runpy.run_path(str(ROOT / "scripts" / "ideal_posterior_table.py"))
    assert table["main"]([str(out)]) == 0
    assert "| inflated, response forward | trial default mox | 1 |" in capsys.readouterr().out
    res = runpy.run_path(str(ROOT / "scripts" / "ideal_posterior_residuals.py"))
    assert res["main"]([str(LOG)]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| default | mox")]
    assert [r.split(" | ")[2] for r in rows] == ["lag 0", "lag 2", "forward response"]
