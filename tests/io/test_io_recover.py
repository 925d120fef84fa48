"""Damaged logs: truncation at every kind of place, a corrupt chunk, kill -9 mid-write,
recover()."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from oio_slam.errors import LogError
from oio_slam.io import TrialLogReader, TrialLogWriter, recover
from oio_slam.types import JointState


def _unfinished(path, n: int, flush_every: int | None = None) -> TrialLogWriter:
    """n joint states written without finish() (as if the process died)."""
    w = TrialLogWriter(path, metadata={"who": "crash"}, flush_interval_s=1e9)
    w.write_truth(np.array([[0.1, 0.2, 0.3]]))
    for k in range(n):
        w.write_joint_state(JointState(k * 0.01, np.full(5, float(k))))
        if flush_every and (k + 1) % flush_every == 0:
            w.flush()
    w._file.flush()  # what the OS has; no footer
    return w


def _seq(reader: TrialLogReader) -> list[int]:
    return [int(js.q_rad[0]) for js in reader.joint_states()]


def test_unfinished_file_is_read_by_the_fallback_scanner(tmp_path):
    p = tmp_path / "cut.mcap"
    _unfinished(p, 1000, flush_every=100)
    # whatever the third-party indexed reader raises on a file without its summary
    with open(p, "rb") as f, pytest.raises(Exception):  # noqa: B017
        list(make_reader(f).iter_messages())  # the indexed reader cannot
    r = TrialLogReader(p)
    st_ = r.status
    assert st_.truncated and not st_.indexed and st_.damaged
    assert _seq(r) == list(range(1000))  # every flushed chunk is there
    assert r.metadata == {"who": "crash"} and r.has_truth


@settings(max_examples=25, deadline=None)
@given(frac=st.floats(0.0, 1.0))
def test_truncation_anywhere_keeps_a_prefix(tmp_path_factory, frac):
    d = tmp_path_factory.mktemp("trunc")
    full = d / "full.mcap"
    with TrialLogWriter(full, metadata={}, chunk_size=4096) as w:
        for k in range(400):
            w.write_joint_state(JointState(k * 0.01, np.full(5, float(k))))
    buf = full.read_bytes()
    cut = d / "cut.mcap"
    n = max(0, int(frac * len(buf)))
    cut.write_bytes(buf[:n])
    try:
        r = TrialLogReader(cut)
    except LogError as e:
        # only acceptable when the cut removed the header/metadata itself
        assert n < 400, (n, str(e))
        return
    got = _seq(r)
    assert got == list(range(len(got)))  # a prefix, in order, nothing invented
    assert r.status.n_corrupt_records == 0 and r.status.bytes_skipped == 0  # a cut, not damage
    if n == len(buf):
        assert len(got) == 400 and r.status.indexed


def test_corrupt_chunk_is_skipped_the_rest_is_read(tmp_path):
    p = tmp_path / "c.mcap"
    with TrialLogWriter(p, metadata={}, chunk_size=4096) as w:
        for k in range(600):
            w.write_joint_state(JointState(k * 0.01, np.full(5, float(k))))
    buf = bytearray(p.read_bytes())
    with open(p, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 4
    victim = chunks[1]  # not the first: that one also holds the channel record
    mid = victim.chunk_start_offset + victim.chunk_length // 2
    buf[mid : mid + 8] = b"\xff" * 8
    q = tmp_path / "c2.mcap"
    q.write_bytes(bytes(buf))
    r = TrialLogReader(q)
    got = _seq(r)
    assert r.status.n_corrupt_records == 1 and not r.status.indexed
    assert 0 < len(got) < 600 and got == sorted(got)
    assert got[-1] == 599  # chunks after the corrupt one are kept


def test_corrupt_first_chunk_keeps_later_topics_via_channel_metadata(tmp_path):
    p = tmp_path / "c.mcap"
    with TrialLogWriter(p, metadata={}, chunk_size=4096) as w:
        for k in range(600):
            w.write_joint_state(JointState(k * 0.01, np.full(5, float(k))))
    buf = bytearray(p.read_bytes())
    with open(p, "rb") as f:
        first = make_reader(f).get_summary().chunk_indexes[0]
    mid = first.chunk_start_offset + first.chunk_length // 2
    buf[mid : mid + 8] = b"\x00" * 8
    q = tmp_path / "c3.mcap"
    q.write_bytes(bytes(buf))
    r = TrialLogReader(q)
    got = _seq(r)
    assert len(got) > 400 and got[-1] == 599
    out = tmp_path / "fixed.mcap"
    rep = recover(q, out)
    assert rep.n_corrupt_records == 1 and rep.n_messages == len(got)
    assert _seq(TrialLogReader(out)) == got


def test_recover_rewrites_an_indexed_file(tmp_path):
    p = tmp_path / "cut.mcap"
    _unfinished(p, 500, flush_every=50)
    out = tmp_path / "fixed.mcap"
    rep = recover(p, out)
    assert rep.truncated and not rep.was_intact
    assert rep.topics["/arm/joint_state"] == 500 and rep.topics["/sim/truth"] == 1
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        assert sum(1 for _ in reader.iter_messages()) == 501
    r = TrialLogReader(out)
    assert r.status.indexed and not r.status.damaged
    assert _seq(r) == list(range(500)) and r.metadata == {"who": "crash"}
    assert "500" in rep.describe()
    with pytest.raises(LogError, match="different"):
        recover(out, out)


def test_recover_cli_function(tmp_path, capsys):
    from oio_slam.app.logs import recover_log as cmd_recover

    p = tmp_path / "cut.mcap"
    _unfinished(p, 20, flush_every=10)
    assert cmd_recover(p, tmp_path / "ok.mcap") == 0
    assert "20" in capsys.readouterr().out


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from oio_slam.io import TrialLogWriter
    from oio_slam.types import JointState
    w = TrialLogWriter(sys.argv[1], metadata={"child": True}, flush_interval_s=0.25)
    k = 0
    t0 = time.monotonic()
    while True:
        w.write_joint_state(JointState(k * 0.005, np.full(5, float(k))))
        k += 1
        if k % 20 == 0:
            sys.stdout.write(f"{k} {time.monotonic() - t0:.3f}\\n"); sys.stdout.flush()
        time.sleep(0.0025)
    """
)


def test_kill_minus_9_mid_write_loses_at_most_about_a_second(tmp_path):
    p = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(p)], stdout=subprocess.PIPE, text=True
    )
    reports: list[tuple[int, float]] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            k, t = line.split()
            reports.append((int(k), float(t)))
            if float(t) > 2.0 and int(k) >= 200:
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert reports, "child never wrote"
    k_last, t_last = reports[-1]
    rate = k_last / t_last  # messages per second actually achieved
    r = TrialLogReader(p)
    got = _seq(r)
    assert r.status.truncated
    assert got == list(range(len(got)))
    lost = k_last - len(got)
    # flush every 0.25 s: anything older than ~1 s must be on disk
    assert lost <= rate * 1.0, (lost, rate, k_last, len(got))
