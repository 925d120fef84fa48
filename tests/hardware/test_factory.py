from __future__ import annotations

import pytest

from oio_slam.errors import ConfigError
from oio_slam.hardware.arm import SerialArmConfig
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.factory import (
    config_from_dict,
    lerobot_calibration_path,
    open_arm,
    open_nose,
)
from oio_slam.hardware.sim_board import SimBoard
from oio_slam.hardware.sim_servo import SimServoBus

from .conftest import DATA

pytestmark = pytest.mark.timeout(30)


def test_config_from_dict():
    cfg = config_from_dict(SerialArmConfig, {"timeout_s": 0.1, "fault_action": "hold"})
    assert cfg.timeout_s == 0.1 and cfg.fault_action == "hold"
    with pytest.raises(ConfigError, match="unknown"):
        config_from_dict(SerialArmConfig, {"timeout": 0.1})
    with pytest.raises(ConfigError):
        config_from_dict(SerialArmConfig, {"fault_action": "explode"})


def test_lerobot_calibration_path(monkeypatch, tmp_path):
    monkeypatch.setenv("HF_LEROBOT_CALIBRATION", str(tmp_path))
    assert lerobot_calibration_path("arm1") == tmp_path / "robots/so101_follower/arm1.json"


def test_open_arm_and_nose(serve_sim):
    cal = ArmCalibration.from_lerobot_json(DATA / "so101_follower.json")
    url = serve_sim(SimServoBus.from_calibration(cal))
    with open_arm(url, calibration=DATA / "so101_follower.json", config={"timeout_s": 0.02}) as arm:
        assert arm.read().q_rad.shape == (5,)
    with open_nose(serve_sim(SimBoard(lambda: [])), config={"hello_timeout_s": 1.0}) as nose:
        assert nose.hello is not None
