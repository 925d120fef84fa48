"""`oio-slam run --arm URL --nose URL`: the same loop on serial devices (here the simulated
devices behind pyserial's in-process oiosim:// URLs), in real time, logging the raw bytes."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from oio_slam.cli import main
from oio_slam.testing.harness import simulated_hardware
from oio_slam.types import SensorSample

pytestmark = pytest.mark.timeout(60)


def test_run_on_serial_devices_logs_raw_bytes(tmp_path):
    t0 = time.monotonic()
    state = {"last": 0.0, "k": 0}

    def samples():  # a board streaming MOX at 10 Hz in clean air
        now = time.monotonic() - t0
        out = []
        while state["last"] + 0.1 <= now:
            state["last"] += 0.1
            out.append(
                SensorSample(
                    state["last"],
                    state["k"] % 2,
                    "mox",
                    2.40 + 0.001 * np.sin(state["k"]),
                    24.0,
                    45.0,
                )
            )
            state["k"] += 1
        return out

    with simulated_hardware(sample_source=samples, transport="oiosim") as hw:
        log = tmp_path / "hw.mcap"
        out = tmp_path / "hw.json"
        rc = main(
            [
                "run",
                "--arm",
                hw.arm_url,
                "--nose",
                hw.nose_url,
                "--time-limit",
                "3",
                "--algo",
                "gradient",
                "--log",
                str(log),
                "--json",
                str(out),
            ]
        )
    assert rc == 0
    s = json.loads(out.read_text())
    assert s["n_steps"] >= 2 and s["success"] is False  # no ground truth on hardware
    assert s["oracle_time_s"] is None and s["final_distance_m"] is None
    from oio_slam.io import TrialLogReader

    r = TrialLogReader(log)
    raw = r.raw("board")
    lines = b"".join(x.data for x in raw).split(b"\r\n")
    # every board line received is in the log, byte for byte: hello, then MOX/TH records
    assert any(ln.startswith(b"$OIO,H,") for ln in lines)
    assert sum(ln.startswith(b"$OIO,MOX,") for ln in lines) >= len(list(r.sensor_samples()))
    assert len(list(r.joint_states())) == s["n_steps"]
    assert len(list(r.sensor_samples())) > 10


def test_a_board_streaming_both_sensors_gives_one_observation_per_sensor_per_action(tmp_path):
    # the line format carries each record's sensor index, so a board that reads both sensors
    # at every tick (as the reference firmware streams its channels) needs nothing new
    t0 = time.monotonic()
    state = {"last": 0.0}

    def samples():
        now = time.monotonic() - t0
        out = []
        while state["last"] + 0.1 <= now:
            state["last"] += 0.1
            for i in (0, 1):
                out.append(SensorSample(state["last"], i, "mox", 2.40 + 0.01 * i, 24.0, 45.0))
        return out

    with simulated_hardware(sample_source=samples, transport="oiosim") as hw:
        log = tmp_path / "hw.mcap"
        args = ["run", "--arm", hw.arm_url, "--nose", hw.nose_url, "--time-limit", "4"]
        assert main([*args, "--algo", "gradient", "--log", str(log)]) == 0
        config = tmp_path / "nose.toml"
        config.write_text('[nose]\nread_mode = "all"\n')
        assert main([*args, "--config", str(config)]) == 1  # the sim nose's table: refused
    from oio_slam.io import TrialLogReader

    obs = list(TrialLogReader(log).observations())
    assert {o.sensor_id for o in obs} == {0, 1}
    per_sensor = [sum(o.sensor_id == i for o in obs) for i in (0, 1)]
    assert min(per_sensor) >= 2 and abs(per_sensor[0] - per_sensor[1]) <= 1
