from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError
from oio_slam.estimation import (
    BatchConfig,
    EkfConfig,
    EstimatorConfig,
    Isam2Config,
    LandmarkInitConfig,
    PriorConfig,
    RobustConfig,
)
from oio_slam.kinematics import ArmModel
from oio_slam.kinematics.model import ToolConfig
from oio_slam.models.rssi import RssiModel


def test_defaults_are_valid_and_what_trials_run():
    cfg = EstimatorConfig()
    assert cfg.robust.kernel in ("huber", "tukey", "gaussian")
    # the trial's settings: dogleg, a 0.5 m initialisation gate, FK pose priors 1 cm / 0.02 rad
    assert cfg.isam2.optimizer == "dogleg"
    assert cfg.init.max_sigma_m == 0.5
    assert (cfg.priors.fk_trans_sigma_m, cfg.priors.fk_rot_sigma_rad) == (0.01, 0.02)
    # one source of truth for the sensor mounts: the fingertip tool
    assert len(cfg.mounts) == len(ToolConfig().ee_t_sensor_m) == 2
    for m, t in zip(cfg.mounts, ToolConfig().ee_t_sensor_m, strict=True):
        np.testing.assert_array_equal(m.translation(), t)


def test_trial_config_is_the_calibrated_model_and_the_arm_mounts():
    from oio_slam.trial import estimator_config, load_range_model

    arm = ArmModel.default()
    model = load_range_model("mox")
    cfg = estimator_config(arm, model)
    assert cfg.rssi is model
    assert cfg == EstimatorConfig(rssi=model, mounts=arm.ee_T_sensor)


@pytest.mark.parametrize(
    "build",
    [
        lambda: RssiModel(sigma_db=0.0),
        lambda: RssiModel(n=-1.0),
        lambda: RobustConfig(kernel="cauchy"),
        lambda: Isam2Config(window_s=math.nan),
        lambda: LandmarkInitConfig(min_observations=2),
        lambda: EstimatorConfig(mounts=()),
        lambda: Isam2Config(factorization="LU"),
        lambda: PriorConfig(fk_trans_sigma_m=1e-3, fk_rot_sigma_rad=None),
        lambda: PriorConfig(fk_trans_sigma_m=0.0, fk_rot_sigma_rad=1e-3),
        lambda: Isam2Config(extra_updates=-1),
        lambda: RssiModel(near_field_m=-0.1),
        lambda: RssiModel(near_field_m=math.nan),
        lambda: RssiModel(near_field_m=math.inf),
        lambda: EkfConfig(process_sigma_m=0.0),
        lambda: BatchConfig(max_iterations=0),
        lambda: EstimatorConfig(priors=RobustConfig()),
        lambda: EstimatorConfig(rssi={"n": 2.0}),
    ],
)
def test_bad_values_raise_config_error(build):
    with pytest.raises(ConfigError):
        build()


def test_from_toml_nested_parts_with_translations_and_inf_window():
    text = """
[estimator]
mounts = [[0.0, 0.0, 0.1], [0.0, 0.02, 0.1]]

[estimator.rssi]
n = 2.0
near_field_m = 0.03
detect_ppm = 0.01

[estimator.robust]
kernel = "tukey"
k = 4.685

[estimator.isam2]
window_s = inf
"""
    cfg = EstimatorConfig.from_toml(text)
    assert cfg.rssi.n == 2.0 and cfg.rssi.near_field_m == 0.03
    assert cfg.rssi.censor_db == pytest.approx(10.0 * math.log10(0.02))
    assert cfg.robust.kernel == "tukey" and math.isinf(cfg.isam2.window_s)
    assert cfg.init == LandmarkInitConfig()  # parts not given keep their defaults
    np.testing.assert_allclose(cfg.mounts[1].translation(), [0.0, 0.02, 0.1])
    assert isinstance(cfg.mounts[0], gtsam.Pose3)


def test_from_dict_names_a_bad_key_and_rejects_bad_mounts():
    with pytest.raises(ConfigError, match="rssi_sigma"):
        EstimatorConfig.from_dict({"rssi_sigma": 2.0})
    with pytest.raises(ConfigError, match="init.max_sigma"):
        EstimatorConfig.from_dict({"init": {"max_sigma": 0.2}})
    with pytest.raises(ConfigError, match="rssi.sigma"):
        EstimatorConfig.from_dict({"rssi": {"sigma": 2.0}})
    with pytest.raises(ConfigError):
        EstimatorConfig.from_dict({"priors": 3.0})
    with pytest.raises(ConfigError):
        EstimatorConfig.from_dict({"mounts": [[0.0, 1.0]]})
    with pytest.raises(ConfigError):
        EstimatorConfig.from_toml("not = [valid")


def test_from_dict_round_trips_the_parts():
    cfg = EstimatorConfig.from_dict(
        {
            "priors": {"fk_trans_sigma_m": None, "fk_rot_sigma_rad": None},
            "batch": {"max_iterations": 7},
            "ekf": {"process_sigma_m": 1e-3},
        }
    )
    assert cfg.priors.fk_trans_sigma_m is None and cfg.batch.max_iterations == 7
    assert cfg.ekf.process_sigma_m == 1e-3
    assert dataclasses.replace(cfg, batch=BatchConfig()).batch.max_iterations == 50


def test_robust_width_follows_the_correlation_time():
    cfg = EstimatorConfig(rssi=RssiModel(sigma_db=2.0, correlation_readings=4.0))
    assert cfg.rssi.factor_sigma_db == 4.0
    assert cfg.robust_factor_k == cfg.robust.k / 2.0
