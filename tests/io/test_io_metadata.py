"""Trial metadata stored as plain strings, channel schema versions, the robot's URDF name."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from oio_slam.errors import LogError
from oio_slam.io import TrialLogReader, TrialLogWriter, recover
from oio_slam.io.log.urdf import resolve_urdf, urdf_identifier
from oio_slam.kinematics.model import so101_urdf_path

DATA = Path(__file__).resolve().parents[2] / "data"
SAMPLES = sorted(DATA.glob("trial_isam2_*.mcap"))


def _raw_metadata(path: Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def test_user_metadata_is_plain_strings_and_types_survive(tmp_path):
    p = tmp_path / "m.mcap"
    meta = {
        "algo": "isam2",
        "seed": 0,
        "digits": "7",
        "scenario": None,
        "ok": True,
        "gains": [1.0, 2.5],
        "nested": {"a": 1},
    }
    with TrialLogWriter(p, metadata=meta) as w:
        w.write_raw("nose", b"x", t_s=0.0)
    raw = _raw_metadata(p)["user"]
    assert raw == {
        "algo": "isam2",
        "seed": "0",
        "digits": "7",
        "scenario": "null",
        "ok": "true",
        "gains": "[1.0, 2.5]",
        "nested": '{"a": 1}',
    }
    assert TrialLogReader(p).metadata == meta  # "7" stays a string, 0 a number


def test_sample_logs_written_before_plain_strings_still_read():
    assert SAMPLES
    for path in SAMPLES:
        r = TrialLogReader(path)
        assert r.metadata["algo"] == "isam2", path
        assert isinstance(r.metadata["seed"], str) and r.metadata["seed"].isdigit()
        assert len(r.joint_states()) > 10 and r.summary is not None


def _log_with_channel_version(path: Path, version: str) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("trial", {"schema_version": "1", "t0_wall_ns": "0"})
        sid = w.register_schema("oio_slam.JointState", "jsonschema", b"{}")
        cid = w.register_channel("/arm/joint_state", "json", sid, {"oio_schema_version": version})
        w.add_message(
            cid,
            log_time=0,
            data=json.dumps({"t_s": 0.0, "q_rad": [0.0] * 5, "ticks": None}).encode(),
            publish_time=0,
        )
        w.finish()


def test_a_newer_channel_schema_version_is_refused(tmp_path):
    ok = tmp_path / "v1.mcap"
    _log_with_channel_version(ok, "1")
    assert len(TrialLogReader(ok).joint_states()) == 1
    p = tmp_path / "v2.mcap"
    _log_with_channel_version(p, "2")
    with pytest.raises(
        LogError, match=r"channel /arm/joint_state uses log schema version 2, newer.*upgrade"
    ):
        TrialLogReader(p)
    with pytest.raises(LogError, match="upgrade"):
        recover(p, tmp_path / "out.mcap")
    bad = tmp_path / "vx.mcap"
    _log_with_channel_version(bad, "two")
    with pytest.raises(LogError, match="unreadable schema version"):
        TrialLogReader(bad)


def test_writer_records_a_package_relative_urdf(tmp_path):
    p = tmp_path / "r.mcap"
    with TrialLogWriter(p, metadata={}) as w:
        w.write_robot("so101", so101_urdf_path())
    r = TrialLogReader(p)
    assert r.robot["urdf_path"] == "example-robot-data:so_arm_description/urdf/so101.urdf"
    assert r.urdf_path == so101_urdf_path()
    assert "so101.urdf" in r.attachments


def test_reader_resolves_both_forms():
    local = so101_urdf_path()
    other_machine = (
        "/home/someone/venv/lib/python3.11/site-packages/cmeel.prefix/share/"
        "example-robot-data/robots/so_arm_description/urdf/so101.urdf"
    )
    assert resolve_urdf(other_machine) == local
    assert resolve_urdf(str(local)) == local
    assert resolve_urdf("example-robot-data:so_arm_description/urdf/so101.urdf") == local
    assert resolve_urdf("example-robot-data:no/such.urdf") is None
    assert resolve_urdf("/no/such/robot.urdf") is None and resolve_urdf("") is None
    for path in SAMPLES:  # absolute paths of the machine that recorded them
        assert TrialLogReader(path).urdf_path == local


def test_a_urdf_outside_any_package_is_recorded_by_path(tmp_path):
    u = tmp_path / "mine.urdf"
    u.write_text("<robot name='mine'/>")
    assert urdf_identifier(u) == str(u) and resolve_urdf(urdf_identifier(u)) == u
