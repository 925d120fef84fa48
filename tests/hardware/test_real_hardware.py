"""Read-only checks on a real SO-101 / sensor board. Skipped unless OIO_ARM_PORT /
OIO_BOARD_PORT are set (e.g. OIO_ARM_PORT=/dev/serial/by-id/usb-1a86_...). No torque, no
EEPROM writes; OIO_ARM_CALIBRATION may point to the LeRobot calibration JSON."""

from __future__ import annotations

import os

import pytest

from oio_slam.hardware.arm import SerialArm, SerialArmConfig
from oio_slam.hardware.bus import scan
from oio_slam.hardware.calibration import ArmCalibration
from oio_slam.hardware.nose import SerialNose

pytestmark = [pytest.mark.hardware, pytest.mark.timeout(60)]
ARM = os.environ.get("OIO_ARM_PORT")
BOARD = os.environ.get("OIO_BOARD_PORT")


@pytest.mark.skipif(not ARM, reason="set OIO_ARM_PORT to run on a real arm")
def test_real_arm_read_only():
    found = scan(ARM, ids=range(1, 7))
    assert [s.servo_id for s in found][:5] == [1, 2, 3, 4, 5]
    path = os.environ.get("OIO_ARM_CALIBRATION")
    cal = ArmCalibration.from_lerobot_json(path) if path else ArmCalibration()
    cfg = SerialArmConfig(torque_on_start=False, check_calibration=bool(path))
    with SerialArm(ARM, cal, cfg) as arm:
        s = arm.read()
        assert s.q_rad.shape == (5,)


@pytest.mark.skipif(not BOARD, reason="set OIO_BOARD_PORT to run on a real sensor board")
def test_real_board_streams():
    import time

    with SerialNose(BOARD) as nose:
        time.sleep(1.0)
        assert nose.read()


@pytest.mark.skipif(not ARM, reason="set OIO_ARM_PORT to run on a real arm")
def test_real_servo_health_read_only():
    from oio_slam.hardware.bus import FeetechBus
    from oio_slam.hardware.health import read_health
    from oio_slam.hardware.transport import open_port

    port = open_port(ARM, baudrate=1_000_000, timeout_s=0.05)
    try:
        bus = FeetechBus(port, timeout_s=0.05)
        for i in (1, 2, 3, 4, 5):
            h = read_health(bus, i)
            assert 0 < h.min_voltage_v < h.max_voltage_v and h.max_temperature_c > 0
            assert h.voltage_v > 0 and 0 <= h.position < 4096
    finally:
        port.close()
