"""Damage in the middle of a log (bytes inserted, overwritten, deleted) costs only the damaged
chunk: the scan resynchronises on the next valid record, counts what it skipped, and recover()
writes a file that mcap's own reader opens."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from oio_slam.io import TrialLogReader, TrialLogWriter, recover
from oio_slam.types import JointState

N = 600
DATA = Path(__file__).resolve().parents[2] / "data"


@pytest.fixture(scope="module")
def intact(tmp_path_factory) -> tuple[bytes, list[tuple[int, int]], int, list[list[int]]]:
    """(file bytes, (start, end) of each chunk, most messages in one chunk, the joint-state
    numbers in each chunk)."""
    p = tmp_path_factory.mktemp("dmg") / "full.mcap"
    with TrialLogWriter(p, metadata={"who": "damage"}, chunk_size=4096) as w:
        w.write_truth(np.array([[0.1, 0.2, 0.3]]))
        for k in range(N):
            w.write_joint_state(JointState(k * 0.01, np.full(5, float(k))))
    buf = p.read_bytes()
    with open(p, "rb") as f:
        idx = make_reader(f).get_summary().chunk_indexes
    spans = [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in idx]
    with open(p, "rb") as f:
        records = [
            breakup_chunk(r)
            for r in StreamReader(f, emit_chunks=True).records
            if isinstance(r, Chunk)
        ]
    per_chunk = [len(r) for r in records]
    seqs = [
        [int(m.sequence) for m in r if isinstance(m, Message) and m.channel_id == 2]
        for r in records
    ]
    assert len(spans) >= 8 and len(seqs) == len(spans)
    return buf, spans, max(per_chunk), seqs


def _damage(buf: bytes, at: int, kind: str, rng: np.random.Generator) -> bytes:
    junk = bytes(rng.integers(0, 256, size=300, dtype=np.uint8))
    if kind == "insert":
        return buf[:at] + junk + buf[at:]
    if kind == "overwrite":
        return buf[:at] + junk + buf[at + 300 :]
    return buf[:at] + buf[at + 300 :]  # delete


def _seq(r: TrialLogReader) -> list[int]:
    return [int(js.q_rad[0]) for js in r.joint_states()]


@pytest.mark.parametrize("kind", ["insert", "overwrite", "delete"])
@pytest.mark.parametrize(
    "where", ["inside chunk 2", "chunk 3/4 boundary", "middle", "inside the last chunk but one"]
)
def test_damage_loses_only_the_damaged_chunks(tmp_path, intact, kind, where):
    buf, spans, per_chunk, _ = intact
    mid = len(spans) // 2
    at = {
        "inside chunk 2": (spans[2][0] + spans[2][1]) // 2,
        "chunk 3/4 boundary": spans[4][0] - 150,
        "middle": (spans[mid][0] + spans[mid][1]) // 2 + 7,
        "inside the last chunk but one": spans[-2][0] + 40,
    }[where]
    p = tmp_path / "bad.mcap"
    p.write_bytes(_damage(buf, at, kind, np.random.default_rng(at)))
    r = TrialLogReader(p)
    got = _seq(r)
    s = r.status
    assert got == sorted(set(got)) and set(got) <= set(range(N)), "nothing invented, in order"
    assert len(got) >= N - 2 * per_chunk, (len(got), s.problems)
    assert got[-1] == N - 1 and got[0] == 0
    assert s.damaged and s.n_corrupt_records >= 1 and s.bytes_skipped > 0
    assert not s.truncated  # the footer after the damage was found again
    assert r.metadata == {"who": "damage"} and r.has_truth
    out = tmp_path / "fixed.mcap"
    rep = recover(p, out)
    assert rep.n_messages == len(got) + 1 and rep.bytes_skipped == s.bytes_skipped
    with open(out, "rb") as f:  # an independent reader: mcap's own, through the index
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None
        msgs = [(c.topic, m) for _s, c, m in reader.iter_messages(log_time_order=False)]
    assert len(msgs) == len(got) + 1
    assert [c for c, _ in msgs].count("/arm/joint_state") == len(got)
    fixed = TrialLogReader(out)
    assert fixed.status.indexed and not fixed.status.damaged and _seq(fixed) == got


def test_damage_without_a_summary_still_resynchronises(tmp_path, intact):
    """An unfinished file (no summary to take offsets from) with damage in its middle."""
    buf, spans, per_chunk, _ = intact
    cut = buf[: spans[-1][1]]  # the data section only: as if the writer died
    at = (spans[3][0] + spans[3][1]) // 2
    p = tmp_path / "bad.mcap"
    p.write_bytes(_damage(cut, at, "insert", np.random.default_rng(1)))
    r = TrialLogReader(p)
    got = _seq(r)
    assert r.status.truncated and r.status.n_corrupt_records == 1
    assert len(got) >= N - 2 * per_chunk and got[-1] == N - 1


def test_sample_log_with_inserted_bytes_keeps_all_but_one_chunk(tmp_path):
    src = DATA / "trial_isam2_mox_default_seed0.mcap"
    buf = src.read_bytes()
    n_intact = TrialLogReader(src).status.n_messages
    mid = len(buf) // 2
    junk = bytes(np.random.default_rng(0).integers(0, 256, size=300, dtype=np.uint8))
    p = tmp_path / "ins.mcap"
    p.write_bytes(buf[:mid] + junk + buf[mid:])
    r = TrialLogReader(p)
    st = r.status
    # the log has 8 KiB chunks: one chunk holds at most a few dozen of its messages
    assert n_intact - 40 <= st.n_messages < n_intact, st.problems
    assert st.n_corrupt_records == 1 and st.bytes_skipped >= 300
    assert r.summary is not None and len(r.joint_states()) >= 15
    rep = recover(p, tmp_path / "fixed.mcap")
    assert rep.n_messages == st.n_messages


def test_garbage_after_the_last_record_is_a_counted_skip(tmp_path, intact):
    buf, spans, _, _ = intact
    p = tmp_path / "tail.mcap"
    data = buf[: spans[-1][1]]
    p.write_bytes(data + b"\x06" + b"\xff" * 8 + b"x" * 50)  # a chunk header with a wild length
    r = TrialLogReader(p)
    assert len(_seq(r)) == N and r.status.truncated and r.status.bytes_unread == 59


def test_the_truncated_sample_log_is_a_cut_not_damage():
    r = TrialLogReader(DATA / "trial_truncated.mcap")
    s = r.status
    assert s.truncated and s.bytes_unread > 0
    assert s.n_corrupt_records == 0 and s.bytes_skipped == 0, s.problems
    assert len(r.joint_states()) > 0


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    frac=st.floats(0.0, 1.0),
    size=st.integers(1, 600),
    kind=st.sampled_from(["insert", "overwrite", "delete"]),
)
def test_damage_anywhere_in_the_data_costs_only_the_chunks_it_touches(
    tmp_path_factory, intact, frac, size, kind
):
    buf, spans, _, seqs = intact
    lo, hi = spans[0][1], spans[-1][1]  # after the first chunk (channel records) .. data end
    at = lo + int(frac * (hi - lo - size))
    junk = bytes(np.random.default_rng(size).integers(0, 256, size=size, dtype=np.uint8))
    bad = {
        "insert": buf[:at] + junk + buf[at:],
        "overwrite": buf[:at] + junk + buf[at + size :],
        "delete": buf[:at] + buf[at + size :],
    }[kind]
    p = tmp_path_factory.mktemp("any") / "bad.mcap"
    p.write_bytes(bad)
    got = _seq(TrialLogReader(p))
    assert got == sorted(set(got)) and set(got) <= set(range(N))
    hit = (at, at + 1) if kind == "insert" else (at, at + size)
    must_keep = {
        q for (a, b), ks in zip(spans, seqs, strict=True) if b <= hit[0] or a >= hit[1] for q in ks
    }
    assert must_keep <= set(got), sorted(must_keep - set(got))[:10]


@pytest.fixture(scope="module")
def uncompressed(tmp_path_factory) -> tuple[bytes, list[tuple[int, int]]]:
    p = tmp_path_factory.mktemp("none") / "full.mcap"
    with TrialLogWriter(p, metadata={}, chunk_size=4096, compression="none") as w:
        for k in range(N):
            w.write_joint_state(JointState(k * 0.01, np.full(5, float(k))))
    with open(p, "rb") as f:
        idx = make_reader(f).get_summary().chunk_indexes
    return p.read_bytes(), [
        (c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in idx
    ]


@pytest.mark.parametrize("frac", [0.1, 0.5, 0.93])
def test_cut_inside_an_uncompressed_chunk_keeps_its_complete_records(tmp_path, uncompressed, frac):
    buf, spans = uncompressed
    a, b = spans[len(spans) // 2]
    cut = a + int(frac * (b - a))
    p = tmp_path / "cut.mcap"
    p.write_bytes(buf[:cut])
    r = TrialLogReader(p)
    got = _seq(r)
    before = TrialLogReader(_write(tmp_path / "pre.mcap", buf[:a]))  # the complete chunks only
    assert got == list(range(len(got))) and len(got) >= len(_seq(before))
    if frac > 0.5:
        assert len(got) > len(_seq(before))
    s = r.status
    assert s.truncated and s.n_corrupt_records == 0 and s.bytes_skipped == 0 and s.bytes_unread > 0


def test_damage_in_an_uncompressed_log_is_skipped_too(tmp_path, uncompressed):
    buf, spans = uncompressed
    at = spans[len(spans) // 2][0] + 3  # inside a chunk's length field
    p = tmp_path / "bad.mcap"
    p.write_bytes(_damage(buf, at, "insert", np.random.default_rng(3)))
    got = _seq(TrialLogReader(p))
    per_chunk = N // len(spans) + 5  # the chunks are all full but the last
    assert got == sorted(set(got)) and got[-1] == N - 1 and len(got) >= N - 2 * per_chunk


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path
