"""Fixtures of the contract tests: simulated devices served over real pyserial."""

from __future__ import annotations

import pytest
from hardware.conftest import TRANSPORTS, Serve


@pytest.fixture(params=TRANSPORTS)
def serve(request):
    """serve(device) -> URL of a simulated serial device (oiosim:// and, on POSIX, a pty)."""
    s = Serve(request.param)
    yield s
    s.close()


@pytest.fixture(scope="session")
def arm_model():
    from oio_slam.kinematics import ArmModel

    return ArmModel.default()
