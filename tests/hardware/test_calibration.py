from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from oio_slam.errors import ConfigError
from oio_slam.hardware.calibration import RAD_PER_TICK, ArmCalibration, JointCalibration

from .conftest import DATA


def test_load_lerobot_json():
    cal = ArmCalibration.from_lerobot_json(DATA / "so101_follower.json")
    assert cal.ids == (1, 2, 3, 4, 5)  # gripper (id 6) not an arm joint
    assert cal.joints[3].homing_offset == -709
    assert cal.joints[0].mid_ticks == (758 + 3292) / 2
    assert ArmCalibration.from_lerobot_dict(cal.to_lerobot_dict()) == cal


def test_zero_at_middle_of_range_and_4096_per_rev():
    cal = ArmCalibration.from_lerobot_json(DATA / "so101_follower.json")
    assert np.allclose(cal.ticks_to_rad(cal.mid_ticks), 0.0)
    q = cal.ticks_to_rad(cal.mid_ticks + 1024)
    assert np.allclose(q, math.pi / 2)
    assert 2 * math.pi / 4096 == RAD_PER_TICK


@given(
    st.lists(st.floats(-3.0, 3.0), min_size=5, max_size=5),
    st.lists(st.booleans(), min_size=5, max_size=5),
)
def test_ticks_rad_round_trip(q, modes):
    cal = ArmCalibration(
        joints=tuple(
            JointCalibration(servo_id=i + 1, drive_mode=int(m)) for i, m in enumerate(modes)
        )
    )
    assert np.allclose(cal.ticks_to_rad(cal.rad_to_ticks(np.array(q))), q)


@pytest.mark.parametrize(
    "bad",
    [
        {"shoulder_pan": {"id": 1}},
        {
            "shoulder_pan": {
                "id": 1,
                "drive_mode": 0,
                "homing_offset": 5000,
                "range_min": 0,
                "range_max": 10,
            }
        },
        [],
    ],
)
def test_bad_calibration(bad):
    with pytest.raises(ConfigError):
        ArmCalibration.from_lerobot_dict(bad)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError):
        ArmCalibration.from_lerobot_json(tmp_path / "nope.json")
