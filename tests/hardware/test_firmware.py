"""The sensor-board firmware's protocol code (firmware/oio_board/*.cpp, plain C++), compiled
with the system g++ into firmware/host/oio_host and checked byte for byte with our parser."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from oio_slam.hardware import board as bp

pytestmark = pytest.mark.timeout(120)

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
START = bp.encode_command("START").decode().strip()
STOP = bp.encode_command("STOP").decode().strip()
HELLO = bp.encode_command("HELLO").decode().strip()


@pytest.fixture(scope="module")
def host_program(tmp_path_factory) -> Path:
    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        pytest.skip("no C++ compiler (g++) on PATH: the firmware host test needs one")
    exe = tmp_path_factory.mktemp("firmware") / "oio_host"
    src = FIRMWARE / "oio_board"
    cmd = [
        cxx,
        "-std=c++17",
        "-Wall",
        "-Wextra",
        "-Werror",
        "-O1",
        f"-I{src}",
        str(FIRMWARE / "host" / "oio_host.cpp"),
        str(src / "oio_protocol.cpp"),
        str(src / "oio_sensors.cpp"),
        "-o",
        str(exe),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=100)
    assert done.returncode == 0, done.stderr
    return exe


def run(exe: Path, *script: str) -> list[bytes]:
    """Run a script; return the lines the board sent (CRLF kept), checked to be all of stdout."""
    stdin = ("\n".join(script) + "\n").encode("ascii")
    done = subprocess.run([str(exe)], input=stdin, capture_output=True, timeout=10)
    assert done.returncode == 0, done.stderr
    splitter = bp.LineSplitter()
    lines = splitter.feed(done.stdout)
    assert splitter.pending == b"" and b"".join(lines) == done.stdout
    assert all(ln.endswith(b"\r\n") for ln in lines)
    return lines


def test_lines_equal_our_encoder_byte_for_byte(host_program):
    lines = run(
        host_program,
        "T 4294767296",
        f"IN {START}",
        "T 4294827296",
        "SEQ 12",
        "MOX 0 3300 1650 1000 900",
        "EC 1 3 250 -1234",
        "TH 0 -4500 0",
        "ERR 7 ADC_TIMEOUT",
    )
    expected = [
        bp.Hello(0, 4294767296, 1, "0.1.0", "host"),
        bp.MoxRecord(12, 4294827296, 0, 3300, (1650, 1000, 900)),
        bp.EcRecord(13, 4294827296, 1, 3, 250, -1234),
        bp.ThRecord(14, 4294827296, 0, -4500, 0),
        bp.ErrRecord(15, 4294827296, 7, "ADC_TIMEOUT"),
    ]
    assert lines == [bp.encode_record(r) for r in expected]
    assert [bp.decode_record(ln) for ln in lines] == expected
    assert lines[1] == b"$OIO,MOX,12,4294827296,0,3300,1650,1000,900*6CD1\r\n"  # protocol doc


def test_nothing_streams_before_start_and_after_stop(host_program):
    lines = run(
        host_program,
        "MOX 0 3300 1 2",
        "EC 1 0 0 5",
        "TH 0 2500 4000",
        f"IN {HELLO}",
        "MOX 0 3300 1 2",  # HELLO answers but does not start
        f"IN {START}",
        "MOX 0 3300 3 4",
        f"IN {STOP}",
        "MOX 0 3300 5 6",
        "EC 1 0 0 5",
    )
    recs = [bp.decode_record(ln) for ln in lines]
    assert [type(r).__name__ for r in recs] == ["Hello", "Hello", "MoxRecord"]
    assert recs[2].vrl_mv == (3, 4)
    assert [r.seq for r in recs] == [0, 1, 2]  # suppressed records take no sequence number


def test_bad_commands_get_err_and_do_not_start(host_program):
    good = START
    bad_crc = good[:-4] + ("0000" if good[-4:] != "0000" else "1111")
    lines = run(
        host_program,
        f"IN {bad_crc}",
        "IN $OIO,FLY*1234",
        f"IN {'X' * 200}",
        "IN hello",
        "IN ",
        "MOX 0 1 2",
        f"IN {good.lower()}",
    )
    recs = [bp.decode_record(ln) for ln in lines]
    assert [(r.code, r.text) for r in recs] == [(1, "BAD_COMMAND")] * 5
    # the empty line is ignored; a lower-case command has a different CRC and body


def test_sequence_number_wraps(host_program):
    lines = run(
        host_program, "SEQ 4294967294", f"IN {START}", "MOX 0 1 2", "MOX 0 1 3", "EC 1 0 0 0"
    )
    seqs = [bp.decode_record(ln).seq for ln in lines]
    assert seqs == [4294967294, 4294967295, 0, 1]
    gaps = [(b - a - 1) % bp.UINT32 for a, b in zip(seqs, seqs[1:], strict=False)]
    assert gaps == [0, 0, 0]  # the host sees no lost line across the wrap


def test_clock_wraps_and_unwraps_on_the_host(host_program):
    ts = [4294967000, 4294967295, 0, 704, 1_000_000]
    script = [f"IN {START}"]
    for t in ts:
        script += [f"T {t}", "MOX 0 3300 1000"]
    lines = run(host_program, *script)
    recs = [bp.decode_record(ln) for ln in lines[1:]]
    assert [r.t_mcu_us for r in recs] == ts
    unwrap = bp.ClockUnwrapper()
    t_s = [unwrap.unwrap(r.t_mcu_us) for r in recs]
    steps_us = [round((b - a) * 1e6) for a, b in zip(t_s, t_s[1:], strict=False)]
    assert steps_us == [295, 1, 704, 999_296] and unwrap.n_backwards == 0


def test_th_only_on_change_and_again_after_start(host_program):
    lines = run(
        host_program,
        f"IN {START}",
        "TH 0 2500 4000",
        "TH 0 2500 4000",
        "TH 1 2500 4000",
        "TH 0 2501 4000",
        f"IN {STOP}",
        f"IN {START}",
        "TH 0 2501 4000",
    )
    th = [bp.decode_record(ln) for ln in lines if ln.startswith(b"$OIO,TH,")]
    assert [(r.idx, r.t_centi_c) for r in th] == [(0, 2500), (1, 2500), (0, 2501), (0, 2501)]


def _sht_frame(raw_t: int, raw_rh: int, corrupt: bool = False) -> str:
    def crc8(data: bytes) -> int:
        crc = 0xFF
        for b in data:
            crc ^= b
            for _ in range(8):
                crc = ((crc << 1) ^ 0x31) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        return crc

    t, rh = raw_t.to_bytes(2, "big"), raw_rh.to_bytes(2, "big")
    frame = t + bytes((crc8(t) ^ (1 if corrupt else 0),)) + rh + bytes((crc8(rh),))
    return " ".join(f"{b:02x}" for b in frame)


@pytest.mark.parametrize("raw", [0, 1, 0x6666, 0x8000, 0xBEEF, 65535])
def test_sht3x_conversion_matches_the_datasheet_formula(host_program, raw):
    lines = run(host_program, f"IN {START}", f"SHT 2 {_sht_frame(raw, raw)}")
    rec = bp.decode_record(lines[1])
    assert rec.idx == 2
    assert rec.t_centi_c == round(100 * (-45 + 175 * raw / 65535))
    assert rec.rh_centi_pct == round(100 * 100 * raw / 65535)


def test_sht3x_crc_check(host_program):
    assert _sht_frame(0xBEEF, 0)[:8] == "be ef 92"  # the datasheet's CRC example
    lines = run(host_program, f"IN {START}", f"SHT 0 {_sht_frame(0xBEEF, 100, corrupt=True)}")
    rec = bp.decode_record(lines[1])
    assert isinstance(rec, bp.ErrRecord) and (rec.code, rec.text) == (2, "SHT_CRC")


def test_adc_and_ads1115_arithmetic(host_program):
    lines = run(
        host_program,
        f"IN {START}",
        "ADC 0 12 3300 4095 0 2048 1241",  # RP2040: 12-bit ADC, 3.3 V reference
        "ADS 1 4 1500 -16384 2048000 1000000",  # -1.024 V across 1 Mohm
        "ADS 1 4 2500 3 256000 10000000",
    )  # 3 counts at +-0.256 V across 10 Mohm
    mox, ec1, ec2 = (bp.decode_record(ln) for ln in lines[1:])
    assert mox.vc_mv == 3300
    assert mox.vrl_mv == (0, round(2048 * 3300 / 4095), round(1241 * 3300 / 4095))
    assert (ec1.step_id, ec1.t_since_step_us, ec1.current_na) == (4, 1500, -1024)
    assert ec2.current_na == round(round(3 * 256000 / 32768) * 1000 / 10_000_000)


def test_text_fields_are_sanitised(host_program):
    lines = run(host_program, "ERR 9 bad,text*$")
    rec = bp.decode_record(lines[0])
    assert rec.text == "bad_text__"
