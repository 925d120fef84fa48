"""Trial log round trip: every record comes back equal, in order, with metadata and truth."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest

from oio_slam.errors import LogError
from oio_slam.io import SCHEMA_VERSION, TrialLogReader, TrialLogWriter
from oio_slam.io import log as logmod
from oio_slam.io.schemas import SCHEMAS, check


def _eq(a, b) -> bool:
    """Structural equality for the frozen dataclasses (NaN == NaN, arrays exact)."""
    if hasattr(a, "__slots__") and type(a) is type(b) and not isinstance(a, np.ndarray):
        if hasattr(a, "matrix"):  # gtsam.Pose3
            return np.array_equal(a.matrix(), b.matrix())
        return all(_eq(getattr(a, s), getattr(b, s)) for s in a.__slots__)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if a is None or b is None:
            return False
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_eq(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if hasattr(a, "matrix") and hasattr(b, "matrix"):
        return np.array_equal(a.matrix(), b.matrix())
    return a == b


def test_round_trip_is_exact(tmp_path, trial, trial_writer):
    p = tmp_path / "t.mcap"
    trial_writer(p, trial)
    r = TrialLogReader(p)
    assert r.status.indexed and not r.status.damaged
    assert r.schema_version == SCHEMA_VERSION
    for got, want in [
        (r.joint_states(), trial["js"]),
        (r.sensor_samples(), trial["ss"]),
        (r.observations(), trial["obs"]),
        (r.steps(), trial["step"]),
        (r.banks(), trial["bank"]),
    ]:
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert _eq(g, w), (g, w)
    assert r.joint_states()[0].ticks is None and r.joint_states()[1].ticks.dtype == np.int64
    assert r.joint_states()[1].q_rad.dtype == np.float64
    cmds = r.commands()
    assert [c.note for c in cmds] == [c[3] for c in trial["cmd"]]
    assert np.array_equal(cmds[4].world_t_target, trial["cmd"][4][1])
    assert np.array_equal(cmds[4].joint_target_rad, trial["cmd"][4][2])
    raws = r.raw("arm")
    assert [x.data for x in raws] == [x[1] for x in trial["raw"]]
    assert raws[3].host_time_ns == 1_700_000_000_000_000_003
    assert raws[3].t_s == pytest.approx(trial["raw"][3][0], abs=1e-9)
    assert r.metadata == {"algo": "isam2", "seed": 7, "gains": [1.0, 2.5]}
    assert r.config == {"algo": "isam2", "sensor": "mox", "estimator": {"lag_s": 10.0}}
    assert json.loads(r.attachments["calibration.json"]) == {"shoulder_pan": {"homing_offset": 12}}
    assert r.robot == {"urdf_name": "so101", "urdf_path": ""}
    assert np.array_equal(r.truth.sources_m, [[0.3, 0.1, 0.05], [0.2, -0.1, 0.1]])
    assert r.truth.plume == {"model": "gaussian", "q_ppm": 40.0}
    assert [p.t_s for p in r.true_poses()] == [s.t_s for s in trial["step"]]
    assert _eq(r.true_poses()[7].world_T_ee, trial["step"][7].world_T_ee)
    assert r.summary == {
        "algo": "isam2",
        "success": True,
        "time_to_localize_s": None,
        "n_steps": 50,
    }


def test_records_are_in_write_order_and_log_time_is_anchored(tmp_path, trial, trial_writer):
    p = tmp_path / "t.mcap"
    w = trial_writer(p, trial)
    r = TrialLogReader(p)
    topics = [e.topic for e in r.records() if e.topic not in ("/sim/truth", "/trial/summary")]
    per_step = [
        "/raw/arm",
        "/arm/joint_state",
        "/nose/sample",
        "/frontend/observation",
        "/estimator/step",
        "/estimator/bank",
        "/control/command",
        "/sim/true_pose",
    ]
    assert topics == per_step * len(trial["js"])
    js = list(r.records(["/arm/joint_state"]))
    for e in js:
        assert e.log_time_ns == w.t0_wall_ns + round(e.value.t_s * 1e9)
    assert r.t0_wall_ns == w.t0_wall_ns


def test_every_payload_matches_its_published_schema(tmp_path, trial, trial_writer):
    from mcap.reader import make_reader

    p = tmp_path / "t.mcap"
    trial_writer(p, trial)
    n = 0
    with open(p, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic.startswith("/raw/"):
                assert schema is None and channel.message_encoding == logmod.RAW_ENCODING
                continue
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert json.loads(schema.data) == SCHEMAS[schema.name]
            problems = check(json.loads(message.data), SCHEMAS[schema.name])
            assert problems == [], (channel.topic, problems)
            n += 1
    assert n > 300


def test_schema_checker_catches_a_bad_record():
    bad = {
        "t_s": 1.0,
        "sensor_id": 0,
        "kind": "nose",
        "value": "x",
        "temperature_c": None,
        "humidity_pct": None,
        "t_step_s": None,
    }
    problems = check(bad, SCHEMAS["oio_slam.SensorSample"])
    assert any("kind" in p for p in problems)
    assert any("value" in p for p in problems)
    assert any("step_id" in p for p in problems)


def test_no_truth_raises_a_clear_error(tmp_path):
    p = tmp_path / "hw.mcap"
    with TrialLogWriter(p, metadata={}) as w:
        w.write_raw("nose", b"hello\n", t_s=0.0)
    r = TrialLogReader(p)
    assert not r.has_truth and r.summary is None and r.config is None
    with pytest.raises(LogError, match="no ground truth"):
        _ = r.truth
    assert r.raw()[0].data == b"hello\n"


def test_missing_and_non_mcap_files(tmp_path):
    with pytest.raises(LogError, match="does not exist"):
        TrialLogReader(tmp_path / "nope.mcap")
    (tmp_path / "x.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(LogError, match="not an MCAP"):
        TrialLogReader(tmp_path / "x.mcap")
    (tmp_path / "e.mcap").write_bytes(b"")
    with pytest.raises(LogError, match="empty or truncated"):
        TrialLogReader(tmp_path / "e.mcap")


def test_foreign_mcap_without_trial_metadata(tmp_path):
    from mcap.writer import Writer

    p = tmp_path / "foreign.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(LogError, match="not an oio_slam trial log"):
        TrialLogReader(p)


def test_newer_schema_version_is_refused(tmp_path, monkeypatch):
    p = tmp_path / "new.mcap"
    monkeypatch.setattr(logmod.writer, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    with logmod.TrialLogWriter(p, metadata={}) as w:
        w.write_raw("nose", b"x", t_s=0.0)
    monkeypatch.undo()
    with pytest.raises(LogError, match=f"version {SCHEMA_VERSION + 1}, newer"):
        TrialLogReader(p)


def test_writer_validates_its_input(tmp_path):
    with pytest.raises(LogError, match="chunk_size"):
        TrialLogWriter(tmp_path / "a.mcap", metadata={}, chunk_size=10)
    with pytest.raises(LogError, match="compression"):
        TrialLogWriter(tmp_path / "a.mcap", metadata={}, compression="gzip")
    with pytest.raises(LogError, match="does not exist"):
        TrialLogWriter(tmp_path / "no" / "a.mcap", metadata={})
    with pytest.raises(LogError, match="JSON"):
        TrialLogWriter(tmp_path / "b.mcap", metadata={"x": object()})
    with TrialLogWriter(tmp_path / "c.mcap", metadata={}, compression="lz4") as w:
        with pytest.raises(LogError, match="source name"):
            w.write_raw("bad/name", b"x")
        with pytest.raises(LogError, match="shape"):
            w.write_command(0.0, world_t_target=np.zeros(2))
        with pytest.raises(LogError, match=r"\(K, 3\)"):
            w.write_truth(np.zeros(3))
        with pytest.raises(LogError, match="non-finite"):
            w.write_raw("nose", b"x", t_s=math.nan)
        w.write_command(1.0, world_t_target=np.ones(3), frame=1, done=True)
    with pytest.raises(LogError, match="closed"):
        w.write_raw("nose", b"x", t_s=0.0)
    c = TrialLogReader(tmp_path / "c.mcap").commands()[0]
    assert c.frame == 1 and c.done and c.joint_target_rad is None


def test_config_that_toml_cannot_hold_falls_back_to_json(tmp_path):
    p = tmp_path / "c.mcap"
    with TrialLogWriter(p, metadata={}) as w:
        w.write_config({"a": None, "b": np.float64(2.0)})
    r = TrialLogReader(p)
    assert "config.json" in r.attachments and r.config == {"a": None, "b": 2.0}


def test_writer_finishes_the_file_when_the_trial_raises(tmp_path):
    p = tmp_path / "err.mcap"
    with pytest.raises(RuntimeError), TrialLogWriter(p, metadata={}) as w:
        w.write_raw("nose", b"abc", t_s=0.0)
        raise RuntimeError("boom")
    r = TrialLogReader(p)
    assert r.status.indexed and r.raw()[0].data == b"abc"


def test_a_bad_payload_is_dropped_and_counted(tmp_path):
    p = tmp_path / "bad.mcap"
    with TrialLogWriter(p, metadata={}) as w:
        w._write("/arm/joint_state", 0.0, b"{not json")
        w.write_raw("nose", b"ok", t_s=0.1)
    r = TrialLogReader(p)
    assert r.raw()[0].data == b"ok" and r.joint_states() == []
    assert r.status.n_bad_messages == 1 and r.status.damaged
    assert any("undecodable" in s for s in r.status.problems)


def test_unknown_record_opcodes_are_skipped_by_the_scanner(tmp_path):
    # A record of an opcode this reader does not know (a future MCAP extension) is skipped.
    p = tmp_path / "t.mcap"
    with TrialLogWriter(p, metadata={}) as w:
        w.write_raw("nose", b"x", t_s=0.0)
    buf = p.read_bytes()
    cut = len(logmod.MAGIC)
    op, length = struct.unpack_from("<BQ", buf, cut)
    extra = struct.pack("<BQ", 0x7F, 3) + b"abc"
    q = tmp_path / "u.mcap"
    q.write_bytes(buf[: cut + 9 + length] + extra + buf[cut + 9 + length :])
    r = TrialLogReader(q)
    assert r.raw()[0].data == b"x"


def test_nan_inside_arrays_round_trips_and_inf_is_refused(tmp_path):
    from oio_slam.types import JointState

    p = tmp_path / "n.mcap"
    q = np.array([0.1, math.nan, 0.3, 0.4, 0.5])
    with TrialLogWriter(p, metadata={}) as w:
        w.write_joint_state(JointState(0.0, q))
        with pytest.raises(LogError, match="infinite"):
            w.write_joint_state(JointState(0.1, np.array([0.0, math.inf, 0, 0, 0])))
    got = TrialLogReader(p).joint_states()
    assert len(got) == 1 and np.array_equal(got[0].q_rad, q, equal_nan=True)


def test_concurrent_writers_lose_nothing(tmp_path):
    import threading

    from oio_slam.types import JointState

    p = tmp_path / "thr.mcap"
    with TrialLogWriter(p, metadata={}, chunk_size=4096, flush_interval_s=0.001) as w:

        def reader_thread(src: str) -> None:
            for i in range(500):
                w.write_raw(src, f"{src} {i}\n".encode(), t_s=i * 1e-3)

        threads = [threading.Thread(target=reader_thread, args=(s,)) for s in ("arm", "nose")]
        for t in threads:
            t.start()
        for k in range(500):
            w.write_joint_state(JointState(k * 1e-3, np.full(5, float(k))))
        for t in threads:
            t.join()
    r = TrialLogReader(p)
    assert r.status.indexed
    for src in ("arm", "nose"):
        assert [x.data for x in r.raw(src)] == [f"{src} {i}\n".encode() for i in range(500)]
    assert len(r.joint_states()) == 500


def test_command_phase_and_expected_gain_round_trip(tmp_path):
    from oio_slam.io.records import decode_command

    p = tmp_path / "phase.mcap"
    with TrialLogWriter(p, metadata={}) as w:
        w.write_command(0.0, world_t_target=np.zeros(3), phase="localise", expected_gain=0.25)
        w.write_command(1.0, world_t_target=np.zeros(3), phase="sweep", expected_gain=None)
        w.write_command(2.0, world_t_target=np.zeros(3), phase="refine", expected_gain=-math.inf)
        w.write_command(3.0, world_t_target=np.zeros(3))
    got = [(c.phase, c.expected_gain) for c in TrialLogReader(p).commands()]
    assert got == [("localise", 0.25), ("sweep", None), ("refine", None), ("", None)]
    # a command written before the fields existed reads as "not given"
    old = decode_command(
        {"t_s": 0.0, "world_t_target": None, "joint_target_rad": None, "note": "", "frame": "ee"}
    )
    assert (old.phase, old.expected_gain) == ("", None)
