"""The ideal-posterior check with the plume's drift: none, marginalised, oracle."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from oio_slam.app.ideal_posterior import (
    IdealPosteriorConfig,
    TrialReadings,
    drift_hypotheses,
    run_check,
    scenario_wind,
)
from oio_slam.errors import ConfigError
from oio_slam.models.rssi import RssiModel

SOURCE = np.array([0.10, -0.28, 0.15])
ISO = RssiModel(a_db=-13.4, n=1.9, sigma_db=3.0, near_field_m=0.05, detect_ppm=10**-0.5 - 0.01)
# a drift on the marginal grid (|w| = 25 /m along +x): 43 dB between up- and downwind at 10 cm
WIND = dataclasses.replace(ISO, drift_per_m=(25.0, 0.0, 0.0))
# 4 cm cells and 1 + 4 drift hypotheses keep these tests quick
CONFIG = IdealPosteriorConfig(resolution_m=0.04, drift_magnitudes_per_m=(25.0,), drift_directions=4)


def _readings(model: RssiModel, rng: np.random.Generator, n_actions: int = 80) -> TrialReadings:
    """Readings of model at random sensor positions of the workspace, within 25 cm of
    SOURCE, censored ones at the detection level."""
    u = rng.normal(size=(n_actions, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pos = SOURCE + u * rng.uniform(0.03, 0.25, size=(n_actions, 1))
    rssi = model.predict_offsets(pos - SOURCE) + model.sigma_db * rng.standard_normal(n_actions)
    rssi = np.maximum(rssi, model.censor_db)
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


def test_drift_hypotheses():
    none = drift_hypotheses(CONFIG)
    np.testing.assert_array_equal(none.drifts_per_m, np.zeros((1, 3)))
    cfg = dataclasses.replace(CONFIG, drift="marginal")
    h = drift_hypotheses(cfg)
    assert h.drifts_per_m.shape == (1 + 1 * 4, 3)
    assert math.isclose(float(np.exp(h.log_prior).sum()), 1.0)
    assert math.isclose(float(np.exp(h.log_prior[0])), cfg.drift_zero_mass)
    mags = np.linalg.norm(h.drifts_per_m, axis=1)
    np.testing.assert_allclose(sorted(set(np.round(mags, 9))), [0.0, 25.0])
    np.testing.assert_allclose(h.drifts_per_m[1:3], [[25.0, 0, 0], [0, 25.0, 0]], atol=1e-12)
    np.testing.assert_array_equal(h.drifts_per_m[:, 2], 0.0)  # horizontal
    oracle = dataclasses.replace(CONFIG, drift="oracle", drift_diffusivity_m2_s=2e-3)
    w = drift_hypotheses(oracle, (0.07, 0.0, 0.0)).drifts_per_m
    np.testing.assert_allclose(w, [[17.5, 0.0, 0.0]])
    with pytest.raises(ConfigError, match="wind"):
        drift_hypotheses(oracle, None)
    np.testing.assert_allclose(scenario_wind("default"), [0.07, 0.0, 0.0])
    np.testing.assert_allclose(scenario_wind("stillair"), [0.02, 0.0, 0.0])


def test_bad_drift_config():
    with pytest.raises(ConfigError, match="drift must be"):
        IdealPosteriorConfig(drift="wind")
    with pytest.raises(ConfigError, match="drift_magnitudes_per_m"):
        IdealPosteriorConfig(drift_magnitudes_per_m=(0.0, 5.0))
    with pytest.raises(ConfigError, match="drift_zero_mass"):
        IdealPosteriorConfig(drift_zero_mass=1.0)
    with pytest.raises(ConfigError, match="drift_diffusivity"):
        IdealPosteriorConfig(drift_diffusivity_m2_s=0.0)


def test_marginal_drift_finds_the_drift_and_the_source_of_a_drifting_plume():
    readings = _readings(WIND, np.random.default_rng(5), n_actions=50)
    marginal = run_check(readings, ISO, dataclasses.replace(CONFIG, drift="marginal"))
    none = run_check(readings, ISO, CONFIG)
    f, g = marginal.final, none.final
    np.testing.assert_allclose(f.drift_per_m, WIND.drift_per_m, atol=1.0)
    assert f.peak_error_m <= 0.06
    assert f.truth_in_hdr
    assert f.log_evidence > g.log_evidence + 10.0
    # the isotropic posterior is confidently wrong or less concentrated about the truth
    assert (not g.truth_in_hdr) or g.peak_error_m > f.peak_error_m


def test_marginal_drift_keeps_still_air_readings_isotropic():
    readings = _readings(ISO, np.random.default_rng(6), n_actions=50)
    marginal = run_check(readings, ISO, dataclasses.replace(CONFIG, drift="marginal"))
    none = run_check(readings, ISO, CONFIG)
    assert np.linalg.norm(marginal.final.drift_per_m) < 2.0
    assert marginal.final.peak_error_m <= none.final.peak_error_m + 0.03
    assert marginal.final.truth_in_hdr


def test_a_single_zero_drift_is_the_isotropic_check():
    readings = _readings(ISO, np.random.default_rng(7), n_actions=20)
    a = run_check(readings, ISO, CONFIG)
    b = run_check(
        readings,
        ISO,
        dataclasses.replace(CONFIG, drift="marginal"),
        drifts=drift_hypotheses(CONFIG),
    )
    assert [s.peak_error_m for s in a.steps] == [s.peak_error_m for s in b.steps]
    assert [s.log_evidence for s in a.steps] == [s.log_evidence for s in b.steps]


def test_fixed_drift_is_the_given_one():
    cfg = dataclasses.replace(CONFIG, drift="fixed", drift_fixed_per_m=(3.0, -1.0, 0.0))
    np.testing.assert_array_equal(drift_hypotheses(cfg).drifts_per_m, [[3.0, -1.0, 0.0]])
    with pytest.raises(ConfigError, match="drift_fixed_per_m"):
        IdealPosteriorConfig(drift_fixed_per_m=(1.0, 2.0))


def test_fit_drift_script_writes_a_calibration_file(tmp_path, capsys):
    import runpy
    import sys
    from pathlib import Path

    from oio_slam.models.rssi import LogDistanceFit

    root = Path(__file__).resolve().parents[2]
    log = root / "data" / "trial_isam2_mox_default_seed0.mcap"
    out = tmp_path / "fit.toml"
    argv = sys.argv
    sys.argv = ["fit_drift.py", str(log), "--out", str(out)]
    try:
        with pytest.raises(SystemExit) as done:
            runpy.run_path(str(root / "scripts" / "fit_drift.py"), run_name="__main__")
    finally:
        sys.argv = argv
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "implied D" in text and "w = (" in text
    fit = LogDistanceFit.from_toml(out.read_text())
    assert math.isfinite(fit.a_db) and fit.n > 0


def test_a_trial_refuses_a_drift_its_estimators_would_ignore():
    from oio_slam.app.pipeline import build_pipeline
    from oio_slam.config import TrialConfig, TrialSpec
    from oio_slam.kinematics import ArmModel

    cfg = TrialConfig(
        trial=TrialSpec(algo="ekf"), frontend={"rssi": {"drift_per_m": [10.0, 0.0, 0.0]}}
    )
    with pytest.raises(ConfigError, match="drift_per_m"):
        build_pipeline(cfg, ArmModel.default())
