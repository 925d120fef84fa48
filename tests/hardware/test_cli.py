from __future__ import annotations

import argparse
import io

import pytest

from oio_slam.errors import ConfigError
from oio_slam.hardware import cli
from oio_slam.hardware.sim_servo import SimServoBus
from oio_slam.testing import protocol_oiosim

pytestmark = pytest.mark.timeout(30)


def parse(argv):
    p = argparse.ArgumentParser(prog="oio-slam")
    cli.add_parser(p.add_subparsers(dest="command"))
    return p.parse_args(argv)


def test_hw_scan_prints_servos():
    url = protocol_oiosim.register("clitest", SimServoBus((1, 2, 3)))
    try:
        out, err = io.StringIO(), io.StringIO()
        rc = cli.run(parse(["hw", "scan", "--port", url, "--ids", "0-8"]), out, err)
    finally:
        protocol_oiosim.unregister("clitest")
    assert rc == 0, err.getvalue()
    rows = out.getvalue().splitlines()
    assert len(rows) == 4 and "777" in rows[1] and rows[3].split()[0] == "3"


def test_hw_scan_errors():
    out, err = io.StringIO(), io.StringIO()
    assert cli.run(parse(["hw", "scan", "--port", "/nonexistent/tty"]), out, err) == 1
    assert len(err.getvalue().strip().splitlines()) == 1
    url = protocol_oiosim.register("empty", SimServoBus((9,)))
    try:
        assert cli.run(parse(["hw", "scan", "--port", url, "--ids", "1-3"]), out, err) == 1
    finally:
        protocol_oiosim.unregister("empty")
    assert cli.run(parse(["hw", "scan", "--port", url, "--ids", "1-999"]), out, err) == 2


def test_parse_ids():
    assert cli.parse_ids("1-3,7") == (1, 2, 3, 7)
    with pytest.raises(ConfigError):
        cli.parse_ids("a")
