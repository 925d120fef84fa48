"""Feetech STS codec: golden frames for every instruction, sign-magnitude, parser fuzzing."""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oio_slam.errors import OioSlamError, ProtocolError
from oio_slam.hardware import feetech as ft


def h(s: str) -> bytes:
    return bytes.fromhex(s)


# (frame built by our encoder, expected bytes). Checked against the vendor protocol doc examples
# and captures of the Feetech SDK (see /work/shared/notes/hardware-and-ecosystem.md A1).
GOLDEN = [
    (ft.ping(1), "FF FF 01 02 01 FB"),
    (ft.status(1), "FF FF 01 02 00 FC"),
    (ft.ping(ft.BROADCAST_ID), "FF FF FE 02 01 FE"),
    (ft.read(1, 56, 2), "FF FF 01 04 02 38 02 BE"),
    (ft.status(1, 0, (1304).to_bytes(2, "little")), "FF FF 01 04 00 18 05 DD"),
    (ft.status(1, 0, (2048).to_bytes(2, "little")), "FF FF 01 04 00 00 08 F2"),
    (ft.write(1, 40, b"\x01"), "FF FF 01 04 03 28 01 CE"),
    (ft.write(1, 42, (2048).to_bytes(2, "little")), "FF FF 01 05 03 2A 00 08 C4"),
    (ft.write(1, 42, h("00 08 00 00 E8 03")), "FF FF 01 09 03 2A 00 08 00 00 E8 03 D5"),
    (ft.reg_write(1, 42, (1000).to_bytes(2, "little")), "FF FF 01 05 04 2A E8 03 E0"),
    (ft.action(), "FF FF FE 02 05 FA"),
    (ft.reset(1), "FF FF 01 02 0A F2"),
    (ft.sync_read(56, 2, [1, 2, 3, 4, 5, 6]), "FF FF FE 0A 82 38 02 01 02 03 04 05 06 26"),
    (ft.sync_read(56, 8, [1, 2, 3, 4, 5, 6]), "FF FF FE 0A 82 38 08 01 02 03 04 05 06 20"),
    (
        ft.sync_write(42, 2, {i: (2048).to_bytes(2, "little") for i in range(1, 7)}),
        "FF FF FE 16 83 2A 02 01 00 08 02 00 08 03 00 08 04 00 08 05 00 08 06 00 08 F7",
    ),
    (
        ft.sync_write(42, 6, {i: h("00 08 00 00 E8 03") for i in range(1, 5)}),
        "FF FF FE 20 83 2A 06 01 00 08 00 00 E8 03 02 00 08 00 00 E8 03 "
        "03 00 08 00 00 E8 03 04 00 08 00 00 E8 03 58",
    ),
]


@pytest.mark.parametrize(("frame", "expected"), GOLDEN)
def test_golden_frames(frame, expected):
    assert frame == h(expected)
    pkt = ft.decode_frame(frame)
    assert ft.encode(pkt) == frame


def test_sign_magnitude_known_values():
    assert ft.encode_sign_magnitude(-709, 11) == 0x0AC5
    assert ft.encode_sign_magnitude(-100, 15) == 0x8064
    assert ft.encode_register(ft.STS3215_TABLE["Goal_Position"], -100) == h("64 80")
    assert ft.decode_register(ft.STS3215_TABLE["Homing_Offset"], h("C5 0A")) == -709
    assert ft.decode_sign_magnitude(0x8000, 15) == 0  # "negative zero"
    with pytest.raises(ProtocolError):
        ft.encode_sign_magnitude(2048, 11)
    with pytest.raises(ProtocolError):
        ft.encode_sign_magnitude(-32768, 15)


@given(st.sampled_from([10, 11, 15]), st.data())
def test_sign_magnitude_round_trip(sign_bit, data):
    limit = (1 << sign_bit) - 1
    v = data.draw(st.integers(-limit, limit))
    raw = ft.encode_sign_magnitude(v, sign_bit)
    assert 0 <= raw < (1 << (sign_bit + 1))
    assert ft.decode_sign_magnitude(raw, sign_bit) == v
    # sign-magnitude, not two's complement
    assert raw == (abs(v) | ((1 << sign_bit) if v < 0 else 0))


@given(st.sampled_from(sorted(ft.STS3215_TABLE)), st.data())
def test_register_round_trip(name, data):
    reg = ft.STS3215_TABLE[name]
    if reg.sign_bit is None:
        v = data.draw(st.integers(0, (1 << (8 * reg.size)) - 1))
    else:
        lim = (1 << reg.sign_bit) - 1
        v = data.draw(st.integers(-lim, lim))
    assert ft.decode_register(reg, ft.encode_register(reg, v)) == v


def test_control_table_addresses():
    t = ft.STS3215_TABLE
    assert (t["Torque_Enable"].address, t["Goal_Position"].address) == (40, 42)
    assert (t["Present_Position"].address, t["Present_Velocity"].address) == (56, 58)
    assert (t["Homing_Offset"].address, t["Homing_Offset"].sign_bit) == (31, 11)
    assert (t["Min_Position_Limit"].address, t["Max_Position_Limit"].address) == (9, 11)
    assert (t["Lock"].address, t["Model_Number"].address) == (55, 3)
    assert ft.TICKS_PER_REV == 4096 and ft.DEFAULT_BAUDRATE == 1_000_000


@pytest.mark.parametrize(
    "bad",
    [
        h("FF FF 01 02 01"),  # short
        h("FF FE 01 02 01 FB"),  # header
        h("FF FF 01 03 01 FB"),  # length
        h("FF FF 01 02 01 FA"),  # checksum
        h("FF FF FF 02 01 FB"),  # id
    ],
)
def test_decode_frame_rejects(bad):
    with pytest.raises(ProtocolError):
        ft.decode_frame(bad)


def test_builders_reject_bad_arguments():
    with pytest.raises(ProtocolError):
        ft.read(253, 56, 2)
    with pytest.raises(ProtocolError):
        ft.read(1, 255, 2)
    with pytest.raises(ProtocolError):
        ft.sync_read(56, 2, [1, 1])
    with pytest.raises(ProtocolError):
        ft.sync_write(42, 2, {1: b"\x00"})


def test_parser_resyncs_through_garbage_and_bad_checksum():
    good = [ft.status(1, 0, b"\x18\x05"), ft.status(2, 0x20, b"\x00\x08"), ft.ping(3)]
    bad = bytearray(ft.status(9, 0, b"\x01\x02"))
    bad[-1] ^= 0xFF
    stream = b"\x00\xff\x13" + good[0] + bytes(bad) + b"\xff\xff\xff" + good[1] + b"\xff" + good[2]
    p = ft.PacketParser()
    pkts = p.feed(stream)
    assert [ft.encode(x) for x in pkts] == good
    assert p.n_checksum_errors == 1
    assert p.n_garbage_bytes > 0
    assert p.pending == 0


def test_parser_keeps_partial_frames():
    frame = ft.status(1, 0, b"\xff\xff")  # data that looks like a header
    p = ft.PacketParser()
    assert p.feed(frame[:4]) == []
    assert p.feed(frame[4:]) == [ft.Packet(1, 0, b"\xff\xff")]


frames = st.builds(
    lambda i, c, d: ft.encode_packet(i, c, d),
    st.integers(0, 0xFE),
    st.integers(0, 255),
    st.binary(max_size=20),
)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.lists(st.integers(1, 40), max_size=20))
def test_parser_fuzz_never_raises(data, cuts):
    p = ft.PacketParser()
    pos = 0
    for c in cuts:
        p.feed(data[pos : pos + c])
        pos += c
    for pkt in p.feed(data[pos:]):
        assert 0 <= pkt.servo_id <= 0xFE
    with contextlib.suppress(OioSlamError):
        ft.decode_frame(data)


@settings(max_examples=150, deadline=None)
@given(
    st.lists(frames, min_size=1, max_size=6),
    st.lists(st.binary(max_size=8), min_size=7, max_size=7),
    st.integers(1, 17),
)
def test_parser_finds_every_frame_between_garbage(fs, junk, chunk):
    # junk without 0xFF cannot create or swallow a header
    junk = [j.replace(b"\xff", b"") for j in junk]
    stream = junk[0] + b"".join(f + j for f, j in zip(fs, junk[1:], strict=False))
    p = ft.PacketParser()
    out = []
    for k in range(0, len(stream), chunk):
        out += p.feed(stream[k : k + chunk])
    assert [ft.encode(x) for x in out] == fs
