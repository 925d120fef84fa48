"""`oio-slam hw scan | health | sim` through the real CLI (main) against simulated servos."""

from __future__ import annotations

import io
import itertools
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from oio_slam.app import hw
from oio_slam.cli import main
from oio_slam.errors import ConfigError
from oio_slam.hardware.cli import parse_ids
from oio_slam.hardware.sim_servo import SimServoBus
from oio_slam.testing import protocol_oiosim

pytestmark = pytest.mark.timeout(90)
_names = itertools.count()
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def served():
    names = []

    def serve(sim: SimServoBus) -> str:
        names.append(f"cli{next(_names)}")
        return protocol_oiosim.register(names[-1], sim)

    yield serve
    for n in names:
        protocol_oiosim.unregister(n)


def test_parse_ids():
    assert parse_ids("1-3,7") == (1, 2, 3, 7)
    assert parse_ids("5, 2,5") == (5, 2)
    with pytest.raises(ConfigError, match="use e.g."):
        parse_ids("a")
    with pytest.raises(ConfigError, match="range 7-3 is reversed; write 3-7"):
        parse_ids("7-3")
    with pytest.raises(ConfigError, match="within 0-252"):
        parse_ids("250-260")


def test_scan_table_and_summary_without_warnings(served, capsys, caplog):
    url = served(SimServoBus((1, 2, 3)))
    with caplog.at_level(logging.WARNING):
        rc = main(["hw", "scan", "--port", url, "--ids", "0-40"])
    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    assert out[0].split() == ["id", "model", "position", "status"]
    assert [r.split()[0] for r in out[1:4]] == ["1", "2", "3"] and "777 (STS3215)" in out[1]
    assert out[4] == f"3 servo(s) answered on {url} at 1000000 baud (ids 1,2,3; 41 ids pinged)"
    assert len(out) == 5
    assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []


def test_scan_errors(served, capsys):
    assert main(["hw", "scan", "--port", "/nonexistent/tty"]) == 1
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    url = served(SimServoBus((9,)))
    assert main(["hw", "scan", "--port", url, "--ids", "1-3"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "0 servo(s) answered" in err[0] and "check power" in err[0]
    with pytest.raises(SystemExit) as e:
        main(["hw", "scan", "--port", url, "--ids", "7-3"])
    assert e.value.code == 2
    assert "the range 7-3 is reversed; write 3-7" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["hw", "scan", "--port", url, "--ids", "1-999"])
    assert e.value.code == 2


def test_health_in_range_and_out_of_range(served, capsys):
    sim = SimServoBus((1, 2, 3))
    url = served(sim)
    assert main(["hw", "health", "--port", url]) == 0  # ids found by a scan
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{url}: 3 servo(s), all in range"
    assert [r.split()[0] for r in out[2:]] == ["1", "2", "3"]
    assert all(r.endswith("ok") and "12.0 V 4-14" in r for r in out[2:])
    sim.servos[2].set("Max_Voltage_Limit", 80)
    sim.faults.error_bits[3] = 0x20
    assert main(["hw", "health", "--port", url, "--ids", "1-4"]) == 1
    out = capsys.readouterr().out.splitlines()
    assert "OUT OF RANGE" in out[0]
    assert out[3].endswith("supply 12.0 V outside its limits 4.0-8.0 V")
    assert "OVERLOAD" in out[4] and out[4].endswith("status OVERLOAD")
    assert out[5].split()[0] == "4" and out[5].endswith("no reply")


def test_health_model_check_and_watch(served):
    sim = SimServoBus((1,), model=2825)
    url = served(sim)
    out, err = io.StringIO(), io.StringIO()
    assert hw.health(url, ids=(1,), out=out, err=err) == 1
    assert "model 2825 (STS3250), expected 777 (STS3215)" in out.getvalue()
    out = io.StringIO()
    assert (
        hw.health(url, ids=(1,), expected_model=2825, watch_s=0.01, count=3, out=out, err=err) == 0
    )
    assert out.getvalue().count("1 servo(s), all in range") == 3


# --- hw sim end to end, in a subprocess -----------------------------------------------------------


@pytest.mark.skipif(not sys.platform.startswith(("linux", "darwin")), reason="needs ptys")
def test_hw_sim_serves_scan_health_and_a_run(tmp_path, capsys):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-m", "oio_slam.cli", "hw", "sim"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ports = {}
        for _ in range(2):
            line = proc.stdout.readline()
            assert line, f"hw sim ended early: {proc.stderr.read()}"
            name, path = line.strip().split(": ")
            ports[name] = path
        assert set(ports) == {"arm", "nose"} and ports["arm"].startswith("/dev/")
        scan = subprocess.run(
            # a few ids with a generous wait: the simulated bus is another process, which a
            # loaded runner may not schedule within the 10 ms default
            [
                sys.executable,
                "-m",
                "oio_slam.cli",
                "hw",
                "scan",
                "--port",
                ports["arm"],
                "--ids",
                "1-8",
                "--timeout-s",
                "0.25",
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert scan.returncode == 0, scan.stderr
        rows = scan.stdout.splitlines()
        assert [r.split()[0] for r in rows[1:6]] == ["1", "2", "3", "4", "5"]
        assert rows[6].startswith("5 servo(s) answered") and scan.stderr == ""
        health = ["hw", "health", "--port", ports["arm"], "--ids", "1-5", "--timeout-s", "0.25"]
        assert main(health) == 0
        assert "5 servo(s), all in range" in capsys.readouterr().out
        summary = tmp_path / "run.json"
        rc = main(
            [
                "run",
                "--arm",
                f"serial://{ports['arm']}",
                "--nose",
                f"serial://{ports['nose']}",
                "--time-limit",
                "2",
                "--algo",
                "gradient",
                "--json",
                str(summary),
            ]
        )
        assert rc == 0 and '"n_steps"' in summary.read_text()
    finally:
        proc.terminate()
        try:
            rc = proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert rc == 0, proc.stderr.read()  # SIGTERM is a clean stop, like Ctrl-C
