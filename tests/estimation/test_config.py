from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError
from oio_slam.estimation import EstimatorConfig


def test_defaults_are_valid():
    cfg = EstimatorConfig()
    assert len(cfg.ee_T_sensor) == 2
    assert cfg.robust_kernel in ("huber", "tukey", "gaussian")


@pytest.mark.parametrize(
    "kw",
    [
        {"rssi_sigma_db": 0.0},
        {"path_loss_n": -1.0},
        {"robust_kernel": "cauchy"},
        {"window_s": math.nan},
        {"init_min_observations": 2},
        {"ee_T_sensor": ()},
        {"factorization": "LU"},
        {"fk_prior_trans_sigma_m": 1e-3},
        {"fk_prior_trans_sigma_m": 0.0, "fk_prior_rot_sigma_rad": 1e-3},
        {"extra_updates": -1},
        {"near_field_m": -0.1},
        {"near_field_m": math.nan},
        {"near_field_m": math.inf},
    ],
)
def test_bad_values_raise_config_error(kw):
    with pytest.raises(ConfigError):
        EstimatorConfig(**kw)


def test_from_toml_with_translations_and_inf_window():
    text = """
[estimator]
ee_T_sensor = [[0.0, 0.0, 0.1], [0.0, 0.02, 0.1]]
path_loss_n = 2.0
robust_kernel = "tukey"
robust_k = 4.685
window_s = inf
"""
    cfg = EstimatorConfig.from_toml(text)
    assert cfg.path_loss_n == 2.0 and cfg.robust_kernel == "tukey" and math.isinf(cfg.window_s)
    np.testing.assert_allclose(cfg.ee_T_sensor[1].translation(), [0.0, 0.02, 0.1])
    assert isinstance(cfg.ee_T_sensor[0], gtsam.Pose3)


def test_from_dict_rejects_unknown_keys_and_bad_mounts():
    with pytest.raises(ConfigError):
        EstimatorConfig.from_dict({"rssi_sigma": 2.0})
    with pytest.raises(ConfigError):
        EstimatorConfig.from_dict({"ee_T_sensor": [[0.0, 1.0]]})
    with pytest.raises(ConfigError):
        EstimatorConfig.from_toml("not = [valid")


def test_near_field_defaults_off_and_accepts_zero_and_positive():
    assert EstimatorConfig().near_field_m == 0.0
    assert EstimatorConfig(near_field_m=0.0).near_field_m == 0.0
    assert EstimatorConfig.from_dict({"near_field_m": 0.03}).near_field_m == 0.03


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "-17", True])
def test_censor_level_must_be_finite(bad):
    with pytest.raises(ConfigError):
        EstimatorConfig(rssi_censor_db=bad)
    with pytest.raises(ConfigError):
        EstimatorConfig.from_dict({"rssi_censor_db": bad})


def test_censor_level_defaults_off_and_accepts_finite():
    assert EstimatorConfig().rssi_censor_db is None
    assert EstimatorConfig(rssi_censor_db=-17.0).rssi_censor_db == -17.0
    assert EstimatorConfig.from_toml("[estimator]\nrssi_censor_db = -17.5\n").rssi_censor_db == -17.5
