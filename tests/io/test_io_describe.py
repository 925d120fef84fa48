"""describe_log: a trial log described as text for people (what `oio-slam log info` prints)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from oio_slam.io import TrialLogReader, TrialLogWriter, describe_log
from oio_slam.types import JointState

DATA = Path(__file__).resolve().parents[2] / "data"


def test_describes_topics_counts_span_metadata_and_summary(tmp_path):
    p = tmp_path / "t.mcap"
    with TrialLogWriter(p, metadata={"algo": "isam2", "seed": 3}) as w:
        w.write_truth(np.array([[0.1, 0.2, 0.3]]))
        for k in range(21):
            w.write_joint_state(JointState(0.5 * k, np.zeros(5)))
        w.write_summary({"success": True, "time_to_localize_s": 4.25}, t_s=10.0)
    text = describe_log(p)
    lines = text.splitlines()
    assert lines[0] == str(p) and "intact (indexed)" in lines[1]
    assert "time span: 0.000 .. 10.000 s" in text
    assert "messages: 23 on 3 topics" in text
    assert any(line.split() == ["/arm/joint_state", "21"] for line in lines)
    assert "    algo: isam2" in lines and "    seed: 3" in lines
    assert "    success: true" in lines and "    time_to_localize_s: 4.25" in lines
    assert "ground truth: 1 source(s) at [[0.1, 0.2, 0.3]] m" in text
    assert "dropped: 0 damaged regions (0 B skipped), 0 undecodable messages" in text
    assert "LogEntry(" not in text and "ReadStatus(" not in text


def test_describes_what_a_damaged_log_lost(tmp_path):
    buf = (DATA / "trial_isam2_mox_default_seed0.mcap").read_bytes()
    p = tmp_path / "ins.mcap"
    p.write_bytes(buf[: len(buf) // 2] + b"\xa5" * 300 + buf[len(buf) // 2 :])
    text = describe_log(TrialLogReader(p))
    assert "damaged (read by scanning)" in text
    assert "dropped: 1 damaged regions (" in text and "resynchronised at byte" in text


def test_log_info_command_prints_it(tmp_path, capsys):
    from oio_slam.cli import main

    assert main(["log", "info", str(DATA / "trial_truncated.mcap")]) == 0
    out = capsys.readouterr().out
    assert "truncated (no footer" in out and "summary: none" in out
    assert "B of a cut record unread" in out
