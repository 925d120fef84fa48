"""Sensor-board line protocol: CRC, golden lines, round trips, fuzzing, clocks."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oio_slam.errors import OioSlamError, ProtocolError
from oio_slam.hardware import board as bp


def test_crc_check_value():
    assert bp.crc16(b"123456789") == 0x29B1


GOLDEN = [
    (bp.Hello(0, 4294767296, 1, "0.1.0", "sim"), b"$OIO,H,0,4294767296,1,0.1.0,sim*"),
    (
        bp.MoxRecord(12, 4294827296, 0, 3300, (1650, 1000, 900)),
        b"$OIO,MOX,12,4294827296,0,3300,1650,1000,900*",
    ),
    (bp.EcRecord(13, 5, 1, 3, 250, -1234), b"$OIO,EC,13,5,1,3,250,-1234*"),
    (bp.ThRecord(20, 7, 0, 2512, 4530), b"$OIO,TH,20,7,0,2512,4530*"),
    (bp.ErrRecord(21, 8, 2, "ADC_TIMEOUT"), b"$OIO,ERR,21,8,2,ADC_TIMEOUT*"),
]


@pytest.mark.parametrize(("rec", "prefix"), GOLDEN)
def test_golden_lines(rec, prefix):
    line = bp.encode_record(rec)
    body = prefix[1:-1]
    assert line == prefix + f"{bp.crc16(body):04X}".encode() + b"\r\n"
    assert bp.decode_record(line) == rec


def test_commands():
    assert (
        bp.encode_command("START")
        == b"$OIO,START*" + f"{bp.crc16(b'OIO,START'):04X}".encode() + b"\r\n"
    )
    for c in bp.COMMANDS:
        assert bp.decode_command(bp.encode_command(c)) == c
    with pytest.raises(ProtocolError):
        bp.encode_command("REBOOT")


u32 = st.integers(0, bp.UINT32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
records = st.one_of(
    st.builds(
        bp.MoxRecord,
        u32,
        u32,
        st.integers(0, 7),
        st.integers(0, 5000),
        st.lists(st.integers(0, 5000), min_size=1, max_size=4).map(tuple),
    ),
    st.builds(bp.EcRecord, u32, u32, st.integers(0, 7), u32, u32, i32),
    st.builds(bp.ThRecord, u32, u32, st.integers(0, 7), i32, i32),
    st.builds(
        bp.Hello,
        u32,
        u32,
        st.integers(0, 9),
        st.from_regex(r"[0-9a-z.]{1,8}", fullmatch=True),
        st.from_regex(r"[A-Za-z0-9_-]{1,8}", fullmatch=True),
    ),
)


@given(records)
def test_round_trip(rec):
    assert bp.decode_record(bp.encode_record(rec)) == rec


@given(records, st.integers(0, 200), st.integers(0, 255))
def test_any_single_byte_change_is_caught(rec, pos, value):
    line = bytearray(bp.encode_record(rec))
    k = pos % (len(line) - 2)
    if line[k] == value:
        return
    line[k] = value
    try:
        got = bp.decode_record(bytes(line))
    except ProtocolError:
        return
    # a change the CRC cannot see would have to leave the record identical
    assert got == rec


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120))
def test_decode_fuzz_only_our_errors(data):
    for fn in (bp.decode_record, bp.decode_command):
        with contextlib.suppress(OioSlamError):
            fn(data)


@settings(max_examples=100, deadline=None)
@given(st.lists(records, min_size=1, max_size=8), st.integers(1, 30), st.binary(max_size=20))
def test_splitter_chunking_invariant(recs, chunk, junk):
    junk = junk.replace(b"\n", b"")
    stream = junk + b"\n" + b"".join(bp.encode_record(r) for r in recs)
    sp = bp.LineSplitter()
    lines = []
    for k in range(0, len(stream), chunk):
        lines += sp.feed(stream[k : k + chunk])
    assert [bp.decode_record(x) for x in lines[1:]] == recs


def test_splitter_drops_overlong_lines():
    sp = bp.LineSplitter(max_line=50)
    good = bp.encode_record(bp.ThRecord(1, 2, 0, 1, 2))
    out = sp.feed(b"x" * 60) + sp.feed(b"y" * 60 + b"\n" + good)
    assert out == [good] and sp.n_overlong == 1


def test_unwrapper():
    u = bp.ClockUnwrapper()
    ts = [bp.UINT32 - 2_000_000, bp.UINT32 - 1, 5, 1_000_000]
    got = [u.unwrap(t) for t in ts]
    assert np.allclose(np.diff(got), [1.999999, 6e-6, 0.999995])
    u.unwrap(999_000)
    assert u.n_backwards == 1


@pytest.mark.parametrize("skew_ppm", [0.0, 150.0, -80.0])
def test_lower_envelope_recovers_clock_map(skew_ppm):
    rng = np.random.default_rng(7)
    t_board = np.sort(rng.uniform(0, 600.0, size=3000)) + 1000.0
    offset = -937.25
    delay = 0.002 + rng.exponential(0.004, size=t_board.size)  # >= 2 ms, jittery
    t_host = t_board + offset + skew_ppm * 1e-6 * (t_board - t_board[0]) + delay
    off, skew = bp.fit_lower_envelope(t_board, t_host)
    assert abs(skew - skew_ppm * 1e-6) < 3e-6
    mapped = t_board + off + skew * (t_board - t_board[0])
    err = mapped - (t_host - delay)  # true time plus the minimum delay
    assert np.all(mapped <= t_host + 1e-9)  # below every point
    assert abs(np.median(err) - 0.002) < 5e-4
    # a least-squares fit through the jitter would be biased by the mean delay (6 ms)
    assert abs(np.median(err)) < 0.004


def test_aligner_resets_when_board_time_goes_back():
    a = bp.ClockAligner()
    a.add(10.0, 20.0)
    a.add(11.0, 21.0)
    a.add(1.0, 30.0)
    assert a.n_resets == 1 and a.n_points == 1
    assert a.to_host(1.0) == pytest.approx(30.0)


DOC_LINES = [
    b"$OIO,H,0,4294767296,1,0.1.0,sim*4333\r\n",
    b"$OIO,MOX,12,4294827296,0,3300,1650,1000,900*6CD1\r\n",
    b"$OIO,EC,13,5,1,3,250,-1234*95C0\r\n",
    b"$OIO,TH,20,7,0,2512,4530*783F\r\n",
]


@pytest.mark.parametrize("line", DOC_LINES)
def test_examples_in_docs_decode(line):
    """The literal lines of docs/sensor-board-protocol.md."""
    assert bp.encode_record(bp.decode_record(line)) == line


def test_doc_command_lines():
    assert [bp.encode_command(c) for c in ("START", "STOP", "HELLO")] == [
        b"$OIO,START*05D3\r\n",
        b"$OIO,STOP*EF6E\r\n",
        b"$OIO,HELLO*4112\r\n",
    ]
